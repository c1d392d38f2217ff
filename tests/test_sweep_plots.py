"""pbem plot DIR on a sweep folder (issue 21): the paper's Figs 4-7a from results.csv.

Quick tests on hand-written sweep folders (sweep.json and results.csv written by pbem.sim.sweep
itself, from synthetic numbers; no simulation): the seed statistics, power-law fits and Fig. 7a's
threshold boundary on data of a known law, the files written and the figures skipped, bad
input. One slow test plots a real sweep folder (tests/test_sweep.py's minimal sweep, run).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from pbem.cli import main
from pbem.output import sweeps as W
from pbem.sim import sweep as S
from test_sweep import MINIMAL, write_sweep

PNG = b"\x89PNG\r\n\x1a\n"
AREA = 10.0 * 10.0  # BASE's box is 20 x 10 x 10: the inlet's L_y L_z (a^2)


def make_folder(tmp: Path, text: str, numbers, status=None) -> Path:
    """Write a sweep folder as pbem sweep does (sweep.json, sweep.toml, runs/*/scene.toml,
    results.csv, summary.csv) for the SWEEP.toml text, with numbers(values, seed) -> dict of
    the results' columns for each run (status(run) -> its status, default ok); return DIR."""
    p = write_sweep(tmp, text)
    sw = S.load_sweep(p)
    out = tmp / "out"
    S.prepare(sw, out)
    res = {}
    for r in sw.runs:
        st = status(r) if status else "ok"
        if st == "pending":
            continue
        vals = {k: sw.value(r, k) for k in sw.keys}
        res[r.name] = ({"status": "ok", **numbers(vals, r.seed), "wall_time_s": 1.0} if st == "ok"
                       else {"status": st})
    S.write_tables(sw, out, res)
    return out


def read_csv(p: Path) -> list[dict]:
    with open(p, newline="") as f:
        return list(csv.DictReader(f))


# ------------------------------------------------------------------------- the numbers
def test_seed_stats_on_a_hand_made_table():
    """Mean and sample s.d. over the rows of each label; NaN (a missing E) left out; one value:
    no s.d.; no value: no mean."""
    lab = np.array(["a", "a", "b", "b", "b", "c", "d"], dtype=object)
    x = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 2.0, 2.0])
    y = np.array([1.0, 3.0, 2.0, 4.0, np.nan, 5.0, np.nan])
    keys, mean, sd, n = W.seed_stats([lab, x], y)
    assert keys == [("a", 1.0), ("b", 1.0), ("c", 2.0), ("d", 2.0)]
    assert list(n) == [2, 2, 1, 0]
    assert mean[:3].tolist() == [2.0, 3.0, 5.0] and math.isnan(mean[3])
    assert sd[0] == pytest.approx(math.sqrt(2.0)) and sd[1] == pytest.approx(math.sqrt(2.0))
    assert math.isnan(sd[2]) and math.isnan(sd[3])


def test_power_law_exact_recovery():
    """y = 5 x^-1 exactly: p = -1, prefactor 5, s.e. 0; two points: no s.e.; one x: no fit."""
    x = np.array([10.0, 30.0, 100.0, 300.0, 1000.0])
    f = W.power_law(x, 5.0 / x)
    assert f["p"] == pytest.approx(-1.0, abs=1e-12) and f["prefactor"] == pytest.approx(5.0, rel=1e-12)
    assert f["p_se"] < 1e-12 and f["n"] == 5
    f = W.power_law(x[:2], 2.0 * x[:2] ** 0.5)
    assert f["p"] == pytest.approx(0.5, abs=1e-12) and f["p_se"] is None
    assert W.power_law([3.0, 3.0], [1.0, 2.0]) is None
    f = W.power_law([1.0, 2.0, 4.0, 8.0], [1.0, 2.2, 3.9, 8.3])  # scattered: s.e. > 0
    assert 0.9 < f["p"] < 1.1 and 0 < f["p_se"] < 0.1


def test_crossing_interpolates_in_log_influx_and_says_why_not():
    q = np.array([1.0, 10.0, 100.0])
    qb, i, j = W.crossing(q, np.array([5.0, 15.0, 25.0]))
    assert (i, j) == (1, 2) and qb == pytest.approx(10 ** 1.5)  # halfway between 15 and 25
    qb, i, j = W.crossing(q, np.array([5.0, 20.0, 10.0]))  # the first at/above: exactly 20
    assert (i, j) == (0, 1) and qb == 10.0
    assert "up to the largest influx" in W.crossing(q, np.array([1.0, 2.0, 3.0]))
    assert "already at the smallest influx" in W.crossing(q, np.array([20.0, 30.0, 40.0]))


SWEEP_PHASE = """\
scene = "base.toml"
seeds = [1, 2]
[vary]
"adhesion.c" = {c}
"cells.influx_rate" = {rates}
"""


def lst_law(a: float, s: float, delta: float = 0.0):
    """Return numbers(values, seed): l_st = 20 (q / (a c^-1))^s with q the influx density
    (cells.influx_rate / the inlet area), x (1 +- delta) for seeds 1, 2."""
    def numbers(v, seed):
        q = v["cells.influx_rate"] / AREA
        l = 20.0 * (q * v["adhesion.c"] / a) ** s * (1.0 + (delta if seed == 1 else -delta))
        return {"l_st_mean": l, "N_mean": 10.0 + l, "E": None, "mu_s": None}
    return numbers


def test_threshold_boundary_and_fit_on_a_known_law(tmp_path):
    """l_st* = 20 (q / (A c*^-1))^0.5 over a (c*, influx) grid, two seeds +-5 %: the boundary
    influx ~ c*^-1 is found with p = -1 within 1e-2 and the prefactor A within 5 % (the
    interpolation linear in l_st* against log q underestimates each point, by up to 6 % on
    this half-decade grid, A by 2-4 %); the c* whose
    threshold is beyond the influx range is skipped and said."""
    a = 0.37
    cs = [0.01, 1.5, 4.0, 10.0, 25.0, 70.0, 200.0, 600.0]
    rates = [float(f"{AREA * 10 ** e:.6g}") for e in np.arange(-5.0, 0.01, 0.5)]
    out = make_folder(tmp_path, SWEEP_PHASE.format(c=cs, rates=rates), lst_law(a, 0.5, 0.05))
    ph = W.phase(W.read_results(out), W.read_base(out))
    assert ph["inlet_area"] == AREA and ph["runs"] == len(cs) * len(rates) * 2
    assert [p["c"] for p in ph["boundary"]] == cs[1:]
    assert ph["skipped"] == [{"c": 0.01, "why": "l_st* < 20 up to the largest influx (1)",
                              "boundary_above": pytest.approx(1.0)}]
    lo, hi = ph["inverse_law"]["A"]  # the law itself passes every bracket and bound
    assert lo < a <= hi and hi / lo < 10 ** 0.5 + 1e-9
    assert ph["p"] == pytest.approx(-1.0, abs=1e-2) and 0 < ph["p_se"] < 1e-2
    assert ph["prefactor"] == pytest.approx(a, rel=0.05)
    for b in ph["boundary"]:  # each between its two bracketing runs
        assert b["below"][0] < b["influx"] <= b["above"][0] and b["below"][1] < 20 <= b["above"][1]
        assert b["influx"] == pytest.approx(a / b["c"], rel=0.1)  # half-decade steps: <= 6 %
    assert all(p["seeds"] == 2 and p["l_st_sd"] > 0 for p in ph["points"])


def test_threshold_boundary_exact_on_grid_points(tmp_path):
    """The same law with each threshold influx A / c* on the grid (one seed): the boundary points
    are those grid points and the fit recovers p = -1 and A exactly."""
    a = 1.0
    cs = [10.0, 100.0, 1000.0, 10000.0]
    rates = [AREA * 10.0 ** e for e in (-5, -4, -3, -2, -1, 0)]
    text = SWEEP_PHASE.format(c=cs, rates=rates).replace("[1, 2]", "[1]")

    def numbers(v, seed):  # 20 exactly at q = A / c: q c / A is 10^e 10^-e, not exactly 1
        q = v["cells.influx_rate"] / AREA
        e = round(math.log10(q * v["adhesion.c"] / a))
        return {"l_st_mean": 20.0 * 10.0 ** (0.5 * e), "N_mean": 1.0, "E": None, "mu_s": None}

    out = make_folder(tmp_path, text, numbers)
    ph = W.phase(W.read_results(out), W.read_base(out))
    assert [b["influx"] for b in ph["boundary"]] == pytest.approx([a / c for c in cs], rel=1e-12)
    assert ph["p"] == pytest.approx(-1.0, abs=1e-12) and ph["prefactor"] == pytest.approx(a, rel=1e-10)
    assert ph["p_se"] < 1e-10 and ph["skipped"] == [] and ph["fit_points"] == 4


def test_two_boundary_points_bound_the_exponent_by_their_brackets():
    """Fig. 7a at influx 2's grid: c* 100 between influx 4 and 8, c* 1000 between 1 and 2. Two
    points give no standard error, but the brackets allow only p in [log10(1/8), log10(2/4)]
    = [-0.903, -0.301]: -1 is excluded ('does not hold'); with brackets [1, 8] and [0.5, 2]
    p may be -1 ('not resolved'). Influx given as densities (any common factor cancels)."""
    from pbem.output import statements as S

    def ph(b100, b1000):
        pts = [{"c": 100.0, "influx": 5.0, "below": [b100[0], 18.0], "above": [b100[1], 50.0]},
               {"c": 1000.0, "influx": 1.2, "below": [b1000[0], 10.0], "above": [b1000[1], 45.0]}]
        f = W.power_law([100.0, 1000.0], [5.0, 1.2])
        return {"boundary": pts, "p": f["p"], "p_se": f["p_se"], "p_range": W.bracket_range(pts),
                "fixed": {}}

    a = ph((4.0, 8.0), (1.0, 2.0))
    assert a["p_range"] == pytest.approx([math.log10(1 / 8), math.log10(2 / 4)], abs=1e-12)
    v = S.threshold_verdict(a)
    assert v.verdict == "does not hold" and "[-0.903, -0.301], which excludes -1" in v.detail
    b = ph((1.0, 8.0), (0.5, 2.0))
    assert b["p_range"][0] < -1.0 < b["p_range"][1]
    assert S.threshold_verdict(b).verdict == "not resolved"
    assert W.bracket_range(a["boundary"][:1]) is None


def test_a_column_all_below_the_threshold_bounds_the_boundary():
    """Fig. 7a's grid at t* 800: c* 100 crosses between influx 4 and 8, c* 1000 between 1 and
    2, and at c* 10 000 no run reaches 20 up to influx 4. influx = A/c* must then have A in
    [100*4, 100*8] and [1000*1, 1000*2] -- already disjoint: no law -- and A > 10 000*4 for the
    third column. With c* 100's bracket [4, 16] the two points allow A in [1000, 1600], but the
    column at 10 000 needs A > 40 000: 'does not hold' from the bound alone, with the fit's
    p_range including -1; without that column it is 'not resolved'."""
    from pbem.output import statements as S

    def ph(b100, with_column):
        pts = [{"c": 100.0, "influx": 6.0, "below": [b100[0], 18.0], "above": [b100[1], 50.0]},
               {"c": 1000.0, "influx": 1.4, "below": [1.0, 10.0], "above": [2.0, 45.0]}]
        c = np.array([100.0] * 4 + [1000.0] * 4 + ([1e4] * 3 if with_column else []))
        q = np.array([1.0, 2.0, b100[0], b100[1], 0.5, 1.0, 2.0, 4.0] + ([1.0, 2.0, 4.0] if with_column else []))
        l = np.array([1.0, 2.0, 18.0, 50.0, 0.3, 10.0, 45.0, 47.0] + ([0.0, 4.2, 3.4] if with_column else []))
        got, skipped = W.threshold_boundary(c, q, l)
        assert [g["c"] for g in got] == [100.0, 1000.0]
        assert [g["below"][0] for g in got] == [b100[0], 1.0]
        f = W.power_law([100.0, 1000.0], [g["influx"] for g in got])
        return {"boundary": got, "p": f["p"], "p_se": f["p_se"], "p_range": W.bracket_range(got),
                "inverse_law": W.inverse_law(got, skipped), "fixed": {}, "skipped": skipped}

    a = ph((4.0, 8.0), True)
    assert a["skipped"] == [{"c": 1e4, "why": "l_st* < 20 up to the largest influx (4)", "boundary_above": 4.0}]
    assert a["inverse_law"] == {"A": [40000.0, 800.0], "from": [1e4, 100.0]}
    v = S.threshold_verdict(a)
    assert v.verdict == "does not hold" and "needs A > 4e+04 (at c* 10000) and A <= 800 (at c* 100), 50× apart" in v.detail
    b = ph((4.0, 16.0), True)
    assert b["p_range"][0] < -1.0 < b["p_range"][1] and b["inverse_law"]["A"] == [40000.0, 1600.0]
    assert S.threshold_verdict(b).verdict == "does not hold"
    c = ph((4.0, 16.0), False)
    assert c["inverse_law"]["A"] == [1000.0, 1600.0] and c["skipped"] == []
    v = S.threshold_verdict(c)
    assert v.verdict == "not resolved" and "A in (1e+03, 1.6e+03]" in v.detail, v.detail


# ------------------------------------------------------------------------- the command
SWEEP_KC = """\
scene = "base.toml"
seeds = [1, 2]
[vary]
"adhesion.k" = [10.0, 100.0, 1000.0]
"adhesion.c" = [10.0, 100.0, 1000.0]
"""


def kc_numbers(v, seed):
    """l_st grows with k at large c; E = 0.3 k^0.98, mu_s = 0.5 c (Fig. 6's laws), +-2 % by seed."""
    k, c = v["adhesion.k"], v["adhesion.c"]
    s = 1.02 if seed == 1 else 0.98
    return {"l_st_mean": s * (5.0 + 0.01 * k * c / 100.0), "N_mean": s * (40.0 + k / 10.0),
            "E": s * 0.3 * k ** 0.98, "mu_s": s * 0.5 * c, "dissociations": 1, "breakoffs": 0}


def kc_status(r):
    if r.name == "k=1000,c=1000,seed=2":
        return "failed: blow-up in the step from t = 3: a cell's speed"
    return "pending" if r.name == "k=10,c=10,seed=2" else "ok"


def test_plot_kc_sweep_writes_figs_5_and_6_and_skips_the_rest(tmp_path, capsys):
    """A k* x c* grid, two seeds, one failed and one pending run: Figs 5 (a-d) and 6 (a, b)
    written, Figs 4 and 7a skipped with their reason, the left-out runs counted; exit 0."""
    out = make_folder(tmp_path, SWEEP_KC, kc_numbers, kc_status)
    assert main(["plot", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    print("\n".join(err))
    assert err[0] == (f"pbem: plot: 16 of 18 runs of {out / 'results.csv'} are ok; left out: "
                      "1 pending, 1 failed")
    wrote = [ln for ln in err if ln.startswith("pbem: wrote ")]
    skipped = [ln for ln in err if ln.startswith("pbem: skipped ")]
    assert len(err) == 1 + len(wrote) + len(skipped)
    assert [ln.split()[2] for ln in wrote] == [str(out / f"{s}.png") for s in
                                              ("fig5_k", "fig5_c", "fig6a_E", "fig6b_mu_s")] + [
        str(out / "statements.md")]
    assert skipped == ["pbem: skipped Fig. 4a,c (fig4_r_ad.png): adhesion.r_ad is not varied in this sweep",
                       "pbem: skipped Fig. 4b,d (fig4_r_det.png): adhesion.r_det is not varied in this sweep",
                       "pbem: skipped Fig. 7a (fig7a_phase.png, phase.json): cells.influx_rate is not "
                       "varied in this sweep"]
    assert "a line per adhesion.c" in wrote[0] and "at adhesion.k = 10" in wrote[1]
    for s in ("fig5_k", "fig5_c", "fig6a_E", "fig6b_mu_s"):
        assert (out / f"{s}.png").read_bytes()[:8] == PNG
    assert not list(out.glob("fig4*")) and not (out / "phase.json").exists()
    assert not list(out.glob(".*tmp*"))


def test_plans_hold_the_other_keys_and_fit_the_power_laws(tmp_path):
    """Fig. 6a: a line per c* with E's slope 0.98 fitted, log-log; Fig. 5b held at the base k*
    (BASE's k = 10); the seed means and s.d. are summary.csv's; the failed run's case has one
    seed (no s.d.)."""
    out = make_folder(tmp_path, SWEEP_KC, kc_numbers, kc_status)
    t, base = W.read_results(out), W.read_base(out)
    assert t.keys == ["adhesion.k", "adhesion.c"] and t.total == 18 and len(t.seed) == 16
    assert t.left_out == {"pending": 1, "failed": 1}
    e = W.plan(t, base, W.FIGURES[4])
    assert e.stem == "fig6a_E" and not e.skip and e.logx and e.logy and e.fixed == {}
    (panel,) = e.panels
    assert [ln.value for ln in panel.lines] == ["10.0", "100.0", "1000.0"]
    for ln in panel.lines:
        assert ln.fit["p"] == pytest.approx(0.98, abs=0.02) and ln.x.tolist() == [10.0, 100.0, 1000.0]
    last = panel.lines[-1]
    assert last.n.tolist() == [2, 2, 1] and math.isnan(last.sd[-1])
    assert last.mean[-1] == pytest.approx(1.02 * 0.3 * 1000 ** 0.98, rel=1e-12)  # seed 1 alone
    b = W.plan(t, base, W.FIGURES[3])  # l_st, N against c at the base k = 10
    assert b.fixed == {"adhesion.k": "10.0"} and b.logx and not b.logy
    summ = {(float(s["adhesion.k"]), float(s["adhesion.c"])): s for s in read_csv(out / "summary.csv")}
    for panel in b.panels:
        (ln,) = panel.lines
        for x, m, sd, n in zip(ln.x, ln.mean, ln.sd, ln.n):
            row = summ[(10.0, x)]
            assert int(row["ok"]) == n and m == pytest.approx(float(row[panel.column]), rel=1e-14)
            if n > 1:
                assert sd == pytest.approx(float(row[panel.column + "_sd"]), rel=1e-12)
    assert b.panels[0].lines[0].n.tolist() == [1, 2, 2]  # k=10, c=10: seed 2 pending


SWEEP_FAMILIES = """\
scene = "base.toml"
seeds = [1, 2]
[vary]
"adhesion.c" = [5.0, 50.0, 500.0]
"cells.influx_rate" = [0.4, 4.0, 40.0, 400.0]
[[case]]
"adhesion.r_ad" = 2.5
[[case]]
"adhesion.r_ad" = 3.5
"""


def fam_numbers(v, seed):
    q = v["cells.influx_rate"] / AREA
    l = 20.0 * (q * v["adhesion.c"] / 2.3) ** 0.4 * v["adhesion.r_ad"] / 3.0
    return {"l_st_mean": l + (0.5 if seed == 1 else -0.5), "N_mean": 3 * l, "E": None,
            "mu_s": 0.5 * v["adhesion.c"] * (1.01 if seed == 1 else 0.99)}


def test_plot_families_writes_figs_4a_5b_6b_7a(tmp_path, capsys):
    """A c* x influx grid and two r_ad* cases: Fig. 4a,c (r_ad* at the base c*, influx), 5b,d
    and 6b (against c* at the base influx, r_ad*), 7a with phase.json; the k* figures and 4b,d
    skipped. The boundary is in phase.json with its method."""
    out = make_folder(tmp_path, SWEEP_FAMILIES, fam_numbers)
    assert main(["plot", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    print("\n".join(err))
    wrote = [ln.split()[2] for ln in err if ln.startswith("pbem: wrote ")]
    assert wrote == [str(out / f"{s}.png") for s in ("fig4_r_ad", "fig5_c", "fig6b_mu_s", "fig7a_phase")] + [
        str(out / "statements.md")]
    assert sum(ln.startswith("pbem: skipped ") for ln in err) == 3 and len(err) == 8
    assert any("fig4_r_det.png): adhesion.r_det is not varied" in ln for ln in err)
    assert any("fig5_k.png): adhesion.k is not varied" in ln for ln in err)
    assert "at adhesion.c = 50, cells.influx_rate = 4; 6 runs" in err[0]
    for s in wrote[:-1]:
        assert Path(s).read_bytes()[:8] == PNG
    ph = json.loads((out / "phase.json").read_text())
    assert ph["fixed"] == {"adhesion.r_ad": "3"} and ph["threshold"] == 20.0
    assert ph["inlet_area"] == AREA and len(ph["points"]) == 12 and ph["runs"] == 24
    assert set(ph) >= {"boundary", "skipped", "p", "p_se", "prefactor", "method"}
    assert "interpolated linearly in l_st* against log(influx density)" in ph["method"]
    # l = 20 (q c / 2.3)^0.4 (+-0.5 by seed: the mean is the law): q* = 2.3 / c
    assert [b["c"] for b in ph["boundary"]] == [5.0, 50.0, 500.0]
    assert ph["p"] == pytest.approx(-1.0, abs=0.05)
    assert "fig7a_phase.png and" in err[-2] and f"p = {ph['p']:.3f} ± " in err[-2]


def test_bad_sweep_input_is_one_line_exit_2(tmp_path, capsys):
    """Missing, empty, header-only results.csv, no ok run, --snapshots on a sweep, a folder of
    neither kind: one line each, exit 2, no traceback, nothing written."""
    out = make_folder(tmp_path, SWEEP_KC, kc_numbers)
    rc = out / "results.csv"
    text = rc.read_text()
    pending = "\n".join(ln.replace(",ok,", ",pending,") for ln in text.splitlines()) + "\n"
    cases = [  # results.csv's text (None: no file), extra arguments, the message
        (None, [], "results.csv not found"),
        ("", [], "results.csv is empty"),
        (text.splitlines()[0] + "\n", [], "has no runs (a header only)"),
        (pending, [], "no run with status ok yet (18 pending)"),
        ("a,b\n1,2\n", [], "not a pbem sweep table (no column 'run')"),
        (text, ["--snapshots", "10"], "--snapshots: only for a cell run's folder"),
    ]
    for content, extra, what in cases:
        rc.unlink(missing_ok=True)
        if content is not None:
            rc.write_text(content)
        assert main(["plot", str(out), *extra]) == 2, what
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err and what in err, (what, err)
        assert err.startswith("pbem: error: ")
    (tmp_path / "empty").mkdir()
    assert main(["plot", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "run.h5 not found" in err and "nor of a sweep" in err
    assert not list(out.glob("*.png")) and not (out / "phase.json").exists()


# ------------------------------------------------------------------------- a real sweep (slow)
@pytest.mark.slow
def test_plot_a_real_sweep_folder(tmp_path, capsys):
    """tests/test_sweep.py's minimal sweep (r_ad* in {2.5, 3.5} x seeds {1, 2}, 4 box runs on a
    2-worker local cluster), then pbem plot DIR: Fig. 4a,c from its results.csv, the rest skipped."""
    p = write_sweep(tmp_path)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "2"]) == 0
    capsys.readouterr()
    assert main(["plot", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    print("\n".join(err))
    assert err[0].startswith(f"pbem: wrote {out / 'fig4_r_ad.png'} (Fig. 4a,c: l_st_mean, N_mean "
                             "against adhesion.r_ad; 4 runs)")
    assert len(err) == 8 and sum(ln.startswith("pbem: skipped ") for ln in err) == 6
    assert err[-1].startswith(f"pbem: wrote {out / 'statements.md'} (the paper's statements")
    assert (out / "fig4_r_ad.png").read_bytes()[:8] == PNG
    t = W.read_results(out)
    (panel, _) = W.plan(t, W.read_base(out), W.FIGURES[0]).panels
    summ = read_csv(out / "summary.csv")
    assert panel.lines[0].mean.tolist() == pytest.approx([float(s["l_st_mean"]) for s in summ], rel=1e-14)
    assert MINIMAL in (out / "sweep.toml").read_text()


def test_seed_bars_own_sd_where_seeds_else_the_given_one():
    """A point with several seeds keeps its own s.d.; a single-seed point gets the s.d. given by
    --scatter, or no bar (NaN) without one; the two never overlap."""
    from pbem.output.matplotlib import seed_bars

    n, sd = np.array([1, 3, 1, 2]), np.array([0.0, 1.5, 0.0, 0.25])
    own, lent = seed_bars(n, sd, 6.0)
    assert np.array_equal(own, [np.nan, 1.5, np.nan, 0.25], equal_nan=True)
    assert np.array_equal(lent, [6.0, np.nan, 6.0, np.nan], equal_nan=True)
    own2, lent2 = seed_bars(n, sd)
    assert np.array_equal(own2, own, equal_nan=True) and np.isnan(lent2).all()

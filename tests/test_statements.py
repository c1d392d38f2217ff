"""The paper's statements checked against a sweep's table (pbem.output.statements, issue 21).

Hand-written sweep folders with synthetic numbers of a known law and a known seed scatter
(as tests/test_sweep_plots.py makes them): a trend several standard errors beyond the scatter
holds, the reverse does not, one within it is not resolved, one seed without a given scatter
says so; proportionality and independence from the fitted exponent and the spread across
lines; `pbem plot DIR` writes DIR/statements.md; bad --scatter is one line and status 2.
"""

from __future__ import annotations

import math

import pytest

from pbem.cli import main
from pbem.output import statements as S
from pbem.output import sweeps as W
from test_sweep_plots import SWEEP_KC, make_folder

SWEEP_RAD = """\
scene = "base.toml"
seeds = [1, 2]
[vary]
"adhesion.r_ad" = [2.75, 3.0, 3.25, 3.5, 3.75, 4.0]
"""


def by(verdicts, sid, column):
    return [v for v in verdicts if v.id == sid and v.column == column]


M = 1.05  # the seeds' scatter: l_st + 1 and N times M or 1 / M
S_LN = math.log(M) * 2 ** 0.5  # the pooled s.d. of ln(l_st + 1) and ln N it gives


def seeded(y, seed, off=0.0):
    """Return the value y (the law) of one seed: (y + off) M^(+-1) - off."""
    return (y + off) * (M if seed == 1 else 1.0 / M) - off


def z_of(ya, yb, s=S_LN, n=2):
    """Return ln((yb + 1) / (ya + 1)) in standard errors of a difference of two n-seed means."""
    return math.log((yb + 1.0) / (ya + 1.0)) / (s * math.sqrt(2.0 / n))


def rad_numbers(v, seed):
    """l_st = 40 min(r_ad, 3.5) (levels off above 3.5), N = 1000 - 100 r_ad; seeds x M^(+-1)."""
    r = v["adhesion.r_ad"]
    return {"l_st_mean": seeded(40.0 * min(r, 3.5), seed, 1.0), "N_mean": seeded(1000.0 - 100.0 * r, seed),
            "E": None, "mu_s": None}


def test_trends_beyond_the_scatter(tmp_path):
    """Seeds x1.05^(+-1) about the law: pooled s.d. of ln(l_st + 1) ln 1.05 sqrt 2 = 0.069; l_st
    rises 110 -> 140 (ln 0.239, 3.5 s.e.): holds; N falls 725 -> 600: the statement that it
    grows does not hold; the plateau above 3.5 holds."""
    out = make_folder(tmp_path, SWEEP_RAD, rad_numbers)
    t = W.read_results(out)
    assert S.pooled_sd(t, "l_st_mean") == pytest.approx(S_LN)
    vs = S.check(t, W.read_base(out))
    (g,) = by(vs, "4-r_ad", "l_st_mean")
    assert g.verdict == "holds" and g.x == [2.75, 3.0, 3.25, 3.5, 3.75, 4.0]
    assert g.mean[0] == pytest.approx(111.0 * (M + 1 / M) / 2 - 1.0) and g.n == [2] * 6
    assert f"{z_of(110.0, 140.0):+.1f} s.e." in g.detail and "+3.5 s.e." in g.detail, g.detail
    assert "of ln(l_st_mean + 1) (pooled" in g.detail, g.detail
    assert by(vs, "4-r_ad", "N_mean")[0].verdict == "does not hold"
    assert by(vs, "4-plateau", "l_st_mean")[0].verdict == "holds"


def test_one_seed_needs_a_given_scatter(tmp_path):
    """One seed: no scatter in the table, verdict 'no scatter'; with a relative scatter given,
    the rise ln(141 / 111) = 0.239 is 0.239 / (0.05 sqrt 2) = 3.4 s.e. (holds) at s = 5 % and
    1.7 s.e. (not resolved) at 10 %."""
    out = make_folder(tmp_path, SWEEP_RAD.replace("[1, 2]", "[1]"), rad_numbers)
    t, base = W.read_results(out), W.read_base(out)
    assert by(S.check(t, base), "4-r_ad", "l_st_mean")[0].verdict == "no scatter"
    (g,) = by(S.check(t, base, {"l_st_mean": 0.05}), "4-r_ad", "l_st_mean")
    assert g.verdict == "holds" and "+3.4 s.e." in g.detail and "given" in g.detail, g.detail
    (g,) = by(S.check(t, base, {"l_st_mean": 0.10}), "4-r_ad", "l_st_mean")
    assert g.verdict == "not resolved" and "+1.7 s.e." in g.detail, g.detail


def test_l_st_is_compared_on_a_shifted_log_scale(tmp_path):
    """l_st's scatter is a fraction of l_st + 1a: near 0 a rise 0.5 -> 2 (ln(3 / 1.5) = 0.69) is
    10 s.e. at the pooled 0.069 and 'almost invariant with k*' does not hold, though one absolute
    s.d. pooled with the c* 1000 points (~2 at l_st ~ 40) would have called it nothing; the
    same rise by a factor 1.02 of l_st + 1 holds. A zero l_st is a valid point (ln 1)."""
    def numbers(low):
        def f(v, seed):
            k, c = v["adhesion.k"], v["adhesion.c"]
            y = {10.0: 0.0, 100.0: low if k == 1000.0 else 0.5, 1000.0: 40.0}[c]
            return {"l_st_mean": seeded(y, seed, 1.0), "N_mean": 40.0, "E": None, "mu_s": None}
        return f

    for low, want in ((2.0, "does not hold"), (0.53, "holds")):
        (tmp_path / str(low)).mkdir()
        out = make_folder(tmp_path / str(low), SWEEP_KC, numbers(low))
        t = W.read_results(out)
        assert S.pooled_sd(t, "l_st_mean") == pytest.approx(S_LN)
        (v,) = [v for v in by(S.check(t, W.read_base(out)), "5-k-low-c", "l_st_mean")
                if v.held.endswith("= 100")]
        assert v.verdict == want, v.detail
        assert f"{z_of(0.5, low):.1f} s.e." in v.detail and "in (value + 1)" in v.detail, v.detail
        (v,) = [v for v in by(S.check(t, W.read_base(out)), "5-k-low-c", "l_st_mean")
                if v.held.endswith("= 10")]
        assert v.verdict == "holds", v.detail  # all zero: ln 1 everywhere, no change


def test_monotone_fails_on_a_dip_beyond_the_scatter(tmp_path):
    """r_det: l_st 10 r_det with a dip to 70 at r_det 12 (seeds x1.05^(+-1) of l_st + 1): grows
    overall but the step 91 -> 71 in l_st + 1 (ln -0.248, -3.6 s.e.) is not monotonic growth."""
    text = SWEEP_RAD.replace('"adhesion.r_ad" = [2.75, 3.0, 3.25, 3.5, 3.75, 4.0]',
                             '"adhesion.r_det" = [6.0, 9.0, 12.0, 15.0, 18.0]')

    def numbers(v, seed):
        r = v["adhesion.r_det"]
        return {"l_st_mean": seeded(10.0 * r - (50.0 if r == 12.0 else 0.0), seed, 1.0),
                "N_mean": seeded(5.0 * r, seed), "E": None, "mu_s": None}

    out = make_folder(tmp_path, text, numbers)
    vs = S.check(W.read_results(out), W.read_base(out))
    (g,) = by(vs, "4-r_det", "l_st_mean")
    assert g.verdict == "does not hold" and "steps in ln(l_st_mean + 1)" in g.detail, g.detail
    assert by(vs, "4-r_det", "N_mean")[0].verdict == "holds"


def test_a_rise_then_a_fall_beyond_the_scatter_is_not_growth(tmp_path):
    """l_st = 10, 40, 40, 40, 40, 11 along r_ad (seeds x1.05^(+-1) of l_st + 1): the ends differ
    by ln(12 / 11) (1.3 s.e., not resolved alone), but it falls 41 -> 12 in l_st + 1 (17.8 s.e.)
    from 3 to 4: 'grows' does not hold; with the last point at 45 it grows and the fall is none."""
    def numbers(last):
        def f(v, seed):
            r = v["adhesion.r_ad"]
            y = {2.75: 10.0, 4.0: last}.get(r, 40.0)
            return {"l_st_mean": seeded(y, seed, 1.0), "N_mean": 100.0 * r, "E": None, "mu_s": None}
        return f

    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    out = make_folder(tmp_path / "a", SWEEP_RAD, numbers(11.0))
    (g,) = by(S.check(W.read_results(out), W.read_base(out)), "4-r_ad", "l_st_mean")
    assert g.verdict == "does not hold", g.detail
    assert f"{z_of(10.0, 11.0):+.1f} s.e." in g.detail and "+1.3 s.e." in g.detail, g.detail
    assert f"×{12 / 41:.3g} in (value + 1), {-z_of(40.0, 11.0):.1f} s.e.)" in g.detail, g.detail
    out = make_folder(tmp_path / "b", SWEEP_RAD, numbers(45.0))
    (g,) = by(S.check(W.read_results(out), W.read_base(out)), "4-r_ad", "l_st_mean")
    assert g.verdict == "holds" and "falls" not in g.detail, g.detail


def test_proportional_and_independent_on_figure_6_laws(tmp_path):
    """E = 0.3 k^0.98 (+-2 % by seed): p = 0.98 with a tiny s.e., so 'E ∝ k' does not hold at
    this precision; E does not depend on c (spread 0 across c): holds; mu_s = 0.5 c: ∝ c
    holds (p = 1 exactly), independent of k holds."""
    out = make_folder(tmp_path, SWEEP_KC, lambda v, s: {
        "l_st_mean": 5.0, "N_mean": 40.0, "E": (1.02 if s == 1 else 0.98) * 0.3 * v["adhesion.k"] ** 0.98,
        "mu_s": (1.02 if s == 1 else 0.98) * 0.5 * v["adhesion.c"]})
    vs = S.check(W.read_results(out), W.read_base(out))
    e = by(vs, "6-E-k", "E")
    assert len(e) == 3  # a line per c
    assert all(v.extra["fit"]["p"] == pytest.approx(0.98) for v in e)
    assert all(v.verdict == "does not hold" for v in e)  # 0.98 is many s.e. from 1 (exact data)
    assert all(v.verdict == "holds" for v in by(vs, "6-E-c", "E"))
    assert len(by(vs, "6-E-c", "E")) == 3  # at each k, across c
    assert all(v.verdict == "holds" for v in by(vs, "6-mu-c", "mu_s"))
    assert all(v.verdict == "holds" for v in by(vs, "6-mu-k", "mu_s"))


def test_E_and_mu_s_are_compared_on_a_log_scale(tmp_path):
    """E = k (1 + c/1000)^q and mu_s = c, one seed: at k 10 E goes 10.1 -> 20 across c (q = 1, a
    factor 1.98, ln 0.683) -- with a relative scatter of 0.2 that is 0.683 / (0.2 sqrt 2) =
    2.4 s.e., so 'E independent of c' does not hold, though an absolute s.d. measured at E ~ 1000
    would call it nothing; at q = 0.2 (a factor 1.15) it holds. Seeds x1.1 / x1.1^-1 give the
    pooled s.d. of ln E, ln 1.1 sqrt 2, whatever E's size."""
    def numbers(q, spread=1.0):
        def f(v, seed):
            k, c = v["adhesion.k"], v["adhesion.c"]
            m = spread if seed == 1 else 1.0 / spread
            return {"l_st_mean": 5.0, "N_mean": 40.0, "E": m * k * (1.0 + c / 1000.0) ** q,
                    "mu_s": m * c}
        return f

    one = SWEEP_KC.replace("[1, 2]", "[1]")
    for q, want, factor in ((1.0, "does not hold", "a factor 1.98 (ln 0.683), 2.4 s.e."),
                            (0.2, "holds", "a factor 1.15 (ln 0.137), 0.5 s.e.")):
        (tmp_path / str(q)).mkdir()
        out = make_folder(tmp_path / str(q), one, numbers(q))
        vs = by(S.check(W.read_results(out), W.read_base(out), {"E": 0.2, "mu_s": 0.2}), "6-E-c", "E")
        assert len(vs) == 3 and all(v.verdict == want for v in vs), [v.detail for v in vs]
        assert factor in vs[0].detail and "of ln E (given" in vs[0].detail, vs[0].detail
    (tmp_path / "s").mkdir()
    out = make_folder(tmp_path / "s", SWEEP_KC, numbers(1.0, 1.1))
    t = W.read_results(out)
    assert S.pooled_sd(t, "E") == pytest.approx(math.log(1.1) * 2 ** 0.5)
    assert S.pooled_sd(t, "mu_s") == pytest.approx(math.log(1.1) * 2 ** 0.5)
    (v,) = [v for v in by(S.check(t, W.read_base(out)), "6-E-c", "E") if v.held.endswith("x = 10")]
    assert v.verdict == "does not hold" and "of ln E (pooled" in v.detail, v.detail


def test_N_is_compared_on_a_log_scale(tmp_path):
    """N = N0(c) (1.3 at k 1000), N0 20 / 100 / 2000 at c 10 / 100 / 1000, seeds x1.05 and
    /1.05: the pooled s.d. of ln N is ln 1.05 sqrt 2 = 0.069 at every level, so at c 10 the
    rise 20 -> 26 (ln 0.262) is 3.8 s.e. and 'almost invariant with k*' does not hold. One
    absolute s.d., pooled with the c* 1000 points (~140), would have called a rise of 6
    nothing. Without the rise (factor 1) it holds."""
    def numbers(rise):
        def f(v, seed):
            k, c = v["adhesion.k"], v["adhesion.c"]
            m = 1.05 if seed == 1 else 1.0 / 1.05
            n0 = {10.0: 20.0, 100.0: 100.0, 1000.0: 2000.0}[c]
            return {"l_st_mean": 5.0, "N_mean": m * n0 * (rise if k == 1000.0 else 1.0),
                    "E": None, "mu_s": None}
        return f

    for rise, want in ((1.3, "does not hold"), (1.0, "holds")):
        (tmp_path / str(rise)).mkdir()
        out = make_folder(tmp_path / str(rise), SWEEP_KC, numbers(rise))
        t = W.read_results(out)
        assert S.pooled_sd(t, "N_mean") == pytest.approx(math.log(1.05) * 2 ** 0.5)
        (v,) = [v for v in by(S.check(t, W.read_base(out)), "5-k-low-c", "N_mean")
                if v.held.endswith("= 10")]
        assert v.verdict == want, v.detail
        assert "of ln N_mean (pooled" in v.detail, v.detail
        if rise > 1:
            assert "a factor 1.3 (ln 0.262), 3.8 s.e." in v.detail, v.detail


def test_plot_writes_the_statements_and_refuses_bad_scatter(tmp_path, capsys):
    out = make_folder(tmp_path, SWEEP_RAD, rad_numbers)
    assert main(["plot", str(out)]) == 0
    text = (out / "statements.md").read_text()
    assert "| l̄_st and N̄ grow with r_ad* | l_st_mean |" in text and "**holds**" in text
    before = text
    for arg, word in (("l_st=3", "COLUMN=SD"), ("N_mean=-1%", "positive"), ("N_mean=x%", "number"),
                      ("E=24", "relative"), ("N_mean=40", "relative"), ("l_st_mean=10", "l_st_mean + 1"),
                      ("mu_s=-5%", "positive")):
        capsys.readouterr()
        assert main(["plot", str(out), "--scatter", arg]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--scatter" in err[0] and word in err[0]
    assert (out / "statements.md").read_text() == before  # nothing rewritten

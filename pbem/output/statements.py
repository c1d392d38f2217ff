"""The paper's statements about its sweeps (§3.2-3.3, Figs 4-7), checked against a sweep's table.

Each statement names an x key, a column and what the paper says the column does along x
(grows, grows at every step, levels off above a value, stays the same, is proportional to x,
does not depend on another key), and the other keys' values it holds at. check(t, base)
returns one verdict per statement that the table can speak to: the seed means along x, the
change with its size in units of the seed scatter, and one of
  "holds", "does not hold", "not resolved" (the change is within twice the scatter),
or "no scatter" when no point of the table has two seeds (the signs are then given alone).
The scatter is the pooled sample s.d. of the column over every point of the table with two or
more seeds, else one given (pbem plot --scatter); a mean of n seeds carries s / sqrt(n).
Every column's seed scatter grows with its level (LOG_OFFSET), so it is relative: the s.d. of
ln(value + offset), the offset 0 for N̄, E* and mu_s* and the cell radius a for l̄_st, which is 0
at some points; a change along a line is ln of the ratio of (value + offset), a spread
ln((max + offset) / (min + offset)) (a given scatter is then a fraction, `--scatter N_mean=7%`).
Plain numpy on pbem.output.sweeps' Table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pbem.output import sweeps as W

Z = 2.0  # a change is beyond the scatter when it exceeds Z standard errors
COLUMNS = ("l_st_mean", "N_mean", "E", "mu_s")  # the results.csv columns the statements are about
# every column is compared on a log scale, ln(value + offset): values over decades whose seed
# scatter grows with the value, so one absolute s.d. measured at one point would say nothing at
# a point ten times smaller. N: the s.d. over seeds is 1.2 at N ~ 19 and 102 at N ~ 800, 0.6-13 %
# throughout (docs/sweeps.md, "The scatter of N"). l_st (in a) is 0 at some points, and its s.d.
# over seeds is 0.05-3a where l_st < 3a and 2-23a above 15a: a fit of ln s.d. against
# ln(l_st + l0) over Figs 4 and 5 has slope 0.9-1.0 at l0 = 1-2a (tools/scatter_scale), so its
# scatter is about a fraction of l_st + a, a the cell radius (docs/sweeps.md, "The scatter of l_st")
LOG_OFFSET = {"l_st_mean": 1.0, "N_mean": 0.0, "E": 0.0, "mu_s": 0.0}


def scale_label(col: str) -> str:
    """Return what a column's scatter and changes are in: 'ln N_mean', 'ln(l_st_mean + 1)'."""
    off = LOG_OFFSET[col]
    return f"ln({col} + {off:g})" if off else f"ln {col}"

# (id, the paper's words, x key, columns, kind, held {key: value or (op, value)}, argument);
# a held key is also the key of one line per value (">= 0": every value, a line each)
# kind: grows | monotone | plateau (argument: x above which it levels off) | invariant |
# proportional | independent (argument: the key it does not depend on)
STATEMENTS = (
    ("4-r_ad", "l̄_st and N̄ grow with r_ad*", W.R_AD, ("l_st_mean", "N_mean"), "grows", {}, None),
    ("4-plateau", "l̄_st plateaus for r_ad* > 3.5", W.R_AD, ("l_st_mean",), "plateau", {}, 3.5),
    ("4-r_det", "l̄_st and N̄ grow monotonically with r_det*", W.R_DET, ("l_st_mean", "N_mean"),
     "monotone", {}, None),
    ("5-k-low-c", "with c* ≤ 500, l̄_st and N̄ are almost invariant with k*", W.K,
     ("l_st_mean", "N_mean"), "invariant", {W.C: ("<=", 500.0)}, None),
    ("5-k-c1000", "with c* = 1000, l̄_st grows with k*", W.K, ("l_st_mean",), "grows",
     {W.C: ("==", 1000.0)}, None),
    ("5-c", "l̄_st and N̄ grow with c*", W.C, ("l_st_mean", "N_mean"), "grows", {}, None),
    ("6-E-k", "E* ∝ k*", W.K, ("E",), "proportional", {W.C: (">=", 0.0)}, None),
    ("6-E-c", "E* is independent of c*", W.K, ("E",), "independent", {}, W.C),
    ("6-mu-c", "μ_s* ∝ c*", W.C, ("mu_s",), "proportional", {W.K: (">=", 0.0)}, None),
    ("6-mu-k", "μ_s* is independent of k*", W.C, ("mu_s",), "independent", {}, W.K),
)


@dataclass
class Verdict:
    """One statement on one column of one line of runs (m points along x)."""

    id: str
    words: str
    column: str
    held: str                  # the other keys' values, as W.describe
    x: list[float]
    mean: list[float]
    n: list[int]
    verdict: str               # holds | does not hold | not resolved | no scatter | ...
    detail: str                # the numbers behind it, one sentence
    extra: dict = field(default_factory=dict)


def pooled_sd(t: W.Table, column: str) -> float:
    """Return the pooled sample s.d. of column over the table's points with >= 2 seeds (NaN if
    none) of ln(column + offset), LOG_OFFSET (values with column + offset <= 0 left out)."""
    labels = [t.values[k] for k in t.keys]
    y = np.asarray(t.numbers[column], float) + LOG_OFFSET[column]
    with np.errstate(invalid="ignore", divide="ignore"):
        y = np.where(y > 0, np.log(np.where(y > 0, y, 1.0)), np.nan)
    _, _, sd, n = W.seed_stats(labels, y)
    return pool(sd, n)


def pool(sd: np.ndarray, n: np.ndarray) -> float:
    """Return the pooled sample s.d. of points with s.d. sd (m,) over n (m,) seeds: sqrt(sum (n - 1)
    sd^2 / sum (n - 1)) over the points with n > 1 (NaN if none)."""
    sd, n = np.asarray(sd, float), np.asarray(n)
    ok = (n > 1) & np.isfinite(sd)
    if not ok.any():
        return float("nan")
    return float(math.sqrt(float(((n[ok] - 1) * sd[ok] ** 2).sum()) / float((n[ok] - 1).sum())))


def _se(s: float, n1: int, n2: int) -> float:
    return s * math.sqrt(1.0 / n1 + 1.0 / n2)


def _ratio(d: float, se: float) -> float:
    """Return d / se; with no scatter at all (se = 0) any change is beyond it (NaN: no se)."""
    if not np.isfinite(se):
        return float("nan")
    if se > 0:
        return d / se
    return math.copysign(math.inf, d) if d else 0.0


def _judge(z: float, sign_ok: bool, s: float) -> str:
    if not np.isfinite(s):
        return "no scatter"
    if z >= Z and sign_ok:
        return "holds"
    if z <= -Z:
        return "does not hold"
    return "not resolved"


def _diff(ya: float, yb: float, off: float) -> float:
    """Return the change from ya to yb on the log scale: ln((yb + off) / (ya + off)), off the
    column's LOG_OFFSET."""
    return float(math.log((yb + off) / (ya + off)))


def _times(ya: float, yb: float, off: float) -> str:
    """Return the ratio from ya to yb as text, of (y + off) when off > 0."""
    r = f"×{(yb + off) / (ya + off):.3g}"
    return f"{r} in (value + {off:g})" if off else r


def _change(x, y, n, s, col, off) -> tuple[float, float, str]:
    d = _diff(y[0], y[-1], off)
    se = _se(s, int(n[0]), int(n[-1])) if np.isfinite(s) else float("nan")
    z = _ratio(d, se)
    zs = f", {z:+.1f} s.e." if np.isfinite(z) else ""
    return d, z, (f"{col} {y[0]:.4g} → {y[-1]:.4g} from {x[0]:g} to {x[-1]:g}: "
                  f"{_times(y[0], y[-1], off)} (ln {d:+.3g}){zs}")


def _steps(x, y, n, s, off, col) -> tuple[int, int, str]:
    """Return (steps down beyond the scatter, steps down at all, the steps as text)."""
    down_sig = down = 0
    parts = []
    for i in range(len(x) - 1):
        d = _diff(y[i], y[i + 1], off)
        se = _se(s, int(n[i]), int(n[i + 1])) if np.isfinite(s) else float("nan")
        if d < 0:
            down += 1
            if np.isfinite(se) and d < -Z * se:
                down_sig += 1
        parts.append(f"{d:+.3g}")
    return down_sig, down, f"steps in {scale_label(col)} " + ", ".join(parts)


def _fall(x, y, n, s, off) -> tuple[float, float, str]:
    """Return the largest fall from an earlier point to a later one (>= 0, in ln), its size in
    standard errors (NaN without scatter) and the two points as text."""
    best, z_best, txt = 0.0, float("nan"), ""
    for i in range(len(x) - 1):
        for j in range(i + 1, len(x)):
            d = -_diff(y[i], y[j], off)
            if d > best:
                se = _se(s, int(n[i]), int(n[j])) if np.isfinite(s) else float("nan")
                best, z_best = d, _ratio(d, se)
                zs = f", {z_best:.1f} s.e." if np.isfinite(z_best) else ""
                size = _times(y[i], y[j], off)
                txt = f"it falls from {y[i]:.4g} at {x[i]:g} to {y[j]:.4g} at {x[j]:g} ({size}{zs})"
    return best, z_best, txt


def _one(sid, words, kind, arg, col, held, x, y, n, s, extra_lines=None) -> Verdict:
    """Return the verdict of one statement on one line (x ascending, y seed means, n seeds)."""
    base = dict(id=sid, words=words, column=col, held=held, x=[float(v) for v in x],
                mean=[float(v) for v in y], n=[int(v) for v in n])
    scat = f"; seed scatter s = {s:.3g}" if np.isfinite(s) else "; one seed per point: no scatter"
    off = LOG_OFFSET[col]  # changes are ln of a ratio of col + off, against s of ln(col + off)
    if kind != "proportional" and not (y + off > 0).all():  # power_law keeps its own rule
        return Verdict(**base, verdict="not enough points", detail=f"a non-positive {col}" + scat)
    if kind in ("grows", "monotone"):
        d, z, txt = _change(x, y, n, s, col, off)
        down_sig, down, steps = _steps(x, y, n, s, off, col)
        if not np.isfinite(s):
            v = "no scatter"
            txt += f"; {steps} ({down} down)"
        elif kind == "monotone":
            # a step down beyond the scatter breaks monotonic growth, whatever the overall change
            v = "does not hold" if down_sig else _judge(z, True, s)
            txt += f"; {steps}, {down_sig} down beyond the scatter"
        else:
            # a rise and then a fall beyond the scatter is not growth, though its ends may be
            # within the scatter of each other
            v = _judge(z, True, s)
            fall, zf, ftxt = _fall(x, y, n, s, off)
            if zf >= Z:
                txt += f"; but {ftxt}"
                if v != "holds":
                    v = "does not hold"
        return Verdict(**base, verdict=v, detail=txt + scat)
    if kind == "plateau":
        lo, hi = x <= arg, x >= arg
        if lo.sum() < 2 or hi.sum() < 2:
            return Verdict(**base, verdict="not enough points",
                           detail=f"needs two x values on each side of {arg:g}" + scat)
        d1, z1, t1 = _change(x[lo], y[lo], n[lo], s, col, off)
        d2, z2, t2 = _change(x[hi], y[hi], n[hi], s, col, off)
        if not np.isfinite(s):
            v = "no scatter"
        else:
            v = "holds" if z1 >= Z and abs(z2) < Z else ("not resolved" if abs(z1) < Z else "does not hold")
        return Verdict(**base, verdict=v, detail=f"below: {t1}; above: {t2}" + scat)
    if kind == "invariant":
        r = _diff(y.min(), y.max(), off)
        se = _se(s, int(n[y.argmax()]), int(n[y.argmin()])) if np.isfinite(s) else float("nan")
        z = _ratio(r, se)
        v = "no scatter" if not np.isfinite(s) else ("holds" if z < Z else "does not hold")
        zs = f", {z:.1f} s.e." if np.isfinite(z) else ""
        spread = f"a factor {_times(y.min(), y.max(), off)[1:]} (ln {r:.3g})"
        return Verdict(**base, verdict=v,
                       detail=f"{col} from {y.min():.4g} to {y.max():.4g} over {x[0]:g}–{x[-1]:g}: "
                              f"{spread}{zs}" + scat)
    if kind == "proportional":
        f = W.power_law(x, y)
        if f is None:
            return Verdict(**base, verdict="not enough points", detail="fewer than 2 positive points")
        if f["p_se"] is None:
            v = "no scatter"
            det = f"{col} ∝ x^p with p = {f['p']:.3f} (2 points, no standard error)"
        else:
            zz = (f["p"] - 1.0) / f["p_se"] if f["p_se"] > 0 else (0.0 if f["p"] == 1.0 else math.inf)
            v = "holds" if abs(zz) < Z else "does not hold"
            det = f"{col} ∝ x^p with p = {f['p']:.3f} ± {f['p_se']:.2g} ({zz:+.1f} s.e. from 1)"
        return Verdict(**base, verdict=v, detail=det, extra={"fit": f})
    raise ValueError(f"unknown statement kind {kind!r}")


def _matches(values: np.ndarray, cond) -> np.ndarray:
    num = W.numeric(values)
    op, v = cond if isinstance(cond, tuple) else ("==", float(cond))
    return {"<=": num <= v + 1e-12, ">=": num >= v - 1e-12, "==": np.isclose(num, v)}[op]


def check(t: W.Table, base: dict, scatter: dict | None = None) -> list[Verdict]:
    """Return the verdicts of STATEMENTS that the table speaks to (x varied with >= 2 values).

    scatter: {column: s.d. of one run's value} to use where the table has no point with two
    seeds (pbem plot --scatter; the table's own pooled s.d. wins when it has one); for
    a column the s.d. of ln(value + offset), i.e. a fraction of value + offset (LOG_OFFSET)."""
    out: list[Verdict] = []
    for sid, words, xk, cols, kind, cond, arg in STATEMENTS:
        if xk not in t.keys or not W.varies(t, xk):
            continue
        line_key = arg if kind == "independent" else next(iter(cond), None)
        free = (xk,) + ((line_key,) if line_key in t.keys else ())
        mask, fixed = W.held(t, free, base)
        for k, c in cond.items():
            if k in t.keys:
                mask &= _matches(t.values[k], c)
        held = W.describe(fixed)
        for col in cols:
            if col not in t.numbers or not np.isfinite(t.numbers[col][mask]).any():
                continue
            s, src = pooled_sd(t, col), "pooled over the table's points with two or more seeds"
            if not np.isfinite(s) and scatter and col in scatter:
                s, src = float(scatter[col]), "given: pbem plot --scatter"
            lk = line_key if line_key in t.keys else None
            lines, _ = W.lines_of(t, mask, xk, col, lk)
            if kind == "independent":
                new = _independent(sid, words, col, held, lines, arg, s)
            else:
                new = []
                for ln in lines:
                    if len(ln.x) < 2:
                        continue
                    h = held + (f", {lk} = {W.show(ln.value)}" if lk else "")
                    new.append(_one(sid, words, kind, arg, col, h.lstrip(", "), ln.x, ln.mean, ln.n, s))
            if np.isfinite(s):
                for v in new:
                    v.detail = v.detail.replace(f"seed scatter s = {s:.3g}",
                                                f"seed scatter s = {s:.3g} of {scale_label(col)} ({src})")
            out.extend(new)
    return out


def _independent(sid, words, col, held, lines, other, s) -> list[Verdict]:
    """At each x shared by >= 2 lines (values of `other`): the spread of the means across them."""
    if len(lines) < 2:
        return []
    xs = sorted(set.intersection(*[set(ln.x.tolist()) for ln in lines]))
    out = []
    for xv in xs:
        ys = np.array([ln.mean[list(ln.x).index(xv)] for ln in lines])
        ns = np.array([ln.n[list(ln.x).index(xv)] for ln in lines])
        vals = np.array([float(W.numeric(np.array([ln.value], dtype=object))[0]) for ln in lines])
        o = np.argsort(vals)
        v = _one(sid, words, "invariant", None, col, f"{held}, x = {xv:g}".lstrip(", "),
                 vals[o], ys[o], ns[o], s)
        v.detail = v.detail.replace(" over ", f" across {other} = ")
        out.append(v)
    return out


def threshold_verdict(ph: dict) -> Verdict | None:
    """Return the verdict on Fig. 7a's 'the threshold boundary ∝ c*^-1' from sweeps.phase (None
    without a fit or a bound on it). No law influx = A / c* through every boundary point's
    bracket and past every skipped column's bound (ph["inverse_law"]) is a 'does not hold'
    that needs no scatter: the grid itself excludes it."""
    if "skip" in ph:
        return None
    p, se = ph.get("p"), ph.get("p_se")
    inv = ph.get("inverse_law")
    excluded = inv is not None and inv["A"][0] >= inv["A"][1]
    if p is None and not excluded:
        return None
    cs = [b["c"] for b in ph["boundary"]]
    qs = [b["influx"] for b in ph["boundary"]]
    rng = ph.get("p_range")
    if p is None:
        v, det = "does not hold", f"{len(cs)} boundary point(s), no fit"
    elif se is None:
        v, det = "no scatter", f"influx ∝ c*^p with p = {p:.3f} (2 boundary points, no standard error)"
        if rng is not None:
            # the brackets bound p: -1 outside them is excluded by the grid itself
            v = "does not hold" if not rng[0] <= -1.0 <= rng[1] else "not resolved"
            det += (f"; the brackets allow p in [{rng[0]:.3f}, {rng[1]:.3f}], "
                    f"{'which excludes' if v == 'does not hold' else 'which includes'} -1")
    else:
        z = (p + 1.0) / se if se > 0 else (0.0 if p == -1.0 else math.inf)
        v = "holds" if abs(z) < Z else "does not hold"
        det = f"influx ∝ c*^p with p = {p:.3f} ± {se:.2g} ({z:+.1f} s.e. from -1)"
        if rng is not None:
            det += f"; the brackets allow p in [{rng[0]:.3f}, {rng[1]:.3f}]"
    if inv is not None:
        (lo, hi), (c_lo, c_hi) = inv["A"], inv["from"]
        if excluded:
            v = "does not hold"
            det += (f"; no influx = A/c* fits the grid: it needs A > {lo:.3g} (at c* {c_lo:g}) "
                    f"and A <= {hi:.3g} (at c* {c_hi:g}), {lo / hi:.3g}× apart")
        else:
            det += f"; influx = A/c* fits every bracket and bound for A in ({lo:.3g}, {hi:.3g}]"
    return Verdict("7a", "the threshold boundary ∝ c*^-1", "l_st_mean", W.describe(
        {k: v for k, v in ph.get("fixed", {}).items()}), cs, qs, [0] * len(cs), v, det)


def markdown(verdicts: list[Verdict], date: str = "") -> str:
    """Return the verdicts as the Markdown table of DIR/statements.md."""
    rows = ["# The paper's statements against this sweep (`pbem plot DIR`)", "",
            f"{date}{' — ' if date else ''}a change is beyond the scatter when it exceeds {Z:g} "
            "standard errors of the seed means (pbem/output/statements.py).", "",
            "| statement | column | held at | seed means along x | verdict | the numbers |",
            "|---|---|---|---|---|---|"]
    for v in verdicts:
        pts = ", ".join(f"{x:g}: {m:.4g}" + (f" (n={k})" if k > 1 else "")
                        for x, m, k in zip(v.x, v.mean, v.n))
        rows.append(f"| {v.words} | {v.column} | {v.held or '—'} | {pts} | **{v.verdict}** | {v.detail} |")
    return "\n".join(rows) + "\n"

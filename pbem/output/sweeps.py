"""The numbers behind `pbem plot DIR` on a sweep folder (the paper's Figs 4-7a).

results.csv as arrays (the ok runs), seed means and sample s.d., the runs one figure shows
(every other varied key held at one value), power-law fits and Fig. 7a's l_st* = 20
threshold boundary. Plain numpy on the tables `pbem sweep` writes (pbem.sim.sweep.write_tables);
no matplotlib, no simulation: pbem.output.matplotlib draws what these functions return.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pbem.errors import InputError

THRESHOLD = 20.0  # a: Fig. 7a's criterion, a streamer has grown when l_st_mean >= 20a
R_AD, R_DET, K, C = "adhesion.r_ad", "adhesion.r_det", "adhesion.k", "adhesion.c"
INFLUX, BOX = "cells.influx_rate", "domain.box"

# Figs 4-6: (file stem, paper figure, x key, one line per key (None: one line), the columns
# (one panel each), their panel letters, log x ("auto": when positive over >= a decade),
# log y, a power-law fit per line)
FIGURES = (
    ("fig4_r_ad", "Fig. 4a,c", R_AD, None, ("l_st_mean", "N_mean"), "ac", False, False, False),
    ("fig4_r_det", "Fig. 4b,d", R_DET, None, ("l_st_mean", "N_mean"), "bd", False, False, False),
    ("fig5_k", "Fig. 5a,c", K, C, ("l_st_mean", "N_mean"), "ac", "auto", False, False),
    ("fig5_c", "Fig. 5b,d", C, None, ("l_st_mean", "N_mean"), "bd", True, False, False),
    ("fig6a_E", "Fig. 6a", K, C, ("E",), "a", "auto", "auto", True),
    ("fig6b_mu_s", "Fig. 6b", C, K, ("mu_s",), "b", "auto", "auto", True),
)
PHASE_FIGURE = ("fig7a_phase", "Fig. 7a")  # file stem, paper figure
PHASE_METHOD = (
    "per c*: the seed-mean l_st* of the runs at each influx density (ascending); the boundary "
    "is where l_st* first reaches the threshold, interpolated linearly in l_st* against "
    "log(influx density) between the last run below it and the first at/above it; a c* whose "
    "runs are all below or all at/above is skipped, and bounds the boundary (above its largest "
    "influx, or at or below its smallest); fit: least squares of log(influx) = "
    "log(prefactor) + p log(c*) over the boundary points, p_se the slope's standard error "
    "(n - 2 degrees of freedom; none with 2 points); p_range: p's extremes over the fits "
    "through every choice of the boundary points' bracket ends; inverse_law: the prefactors A of "
    "influx = A / c* that pass every bracket and every bound (A[0] >= A[1]: none)")


@dataclass
class Table:
    """The ok runs of a sweep's results.csv (n rows) and what was left out."""

    keys: list[str]                 # the varied keys: results.csv's columns between run and seed
    values: dict[str, np.ndarray]   # key -> (n,) str: each run's value, canonical (see canon)
    seed: np.ndarray                # (n,) int
    numbers: dict[str, np.ndarray]  # column -> (n,) float, NaN where empty
    runs: np.ndarray                # (n,) str: the runs' folder names
    total: int                      # rows in results.csv
    left_out: dict[str, int] = field(default_factory=dict)  # 'failed' / 'pending' / ... -> rows


@dataclass
class Line:
    """One line of a figure: the seed means of a column against the x key, x ascending (m points)."""

    value: str | None  # the value of the key this line is one of (None: the figure has one line)
    x: np.ndarray      # (m,) float: the x key's values
    mean: np.ndarray   # (m,) float: mean over the seeds (column units)
    sd: np.ndarray     # (m,) float: sample s.d. over the seeds, NaN with a single seed
    n: np.ndarray      # (m,) int: seeds averaged
    fit: dict | None = None  # power_law(x, mean) when the figure fits one


@dataclass
class Panel:
    """One panel: a column (l_st_mean, N_mean, E, mu_s) and its lines."""

    column: str
    letter: str
    lines: list[Line]


@dataclass
class Plan:
    """One of Figs 4-6 as drawn from one table: what to draw, or why not (skip)."""

    stem: str                   # the PNG's name without .png
    figure: str                 # "Fig. 4a,c"
    x: str                      # the x key
    line: str | None            # one line per value of this key
    fixed: dict[str, str] = field(default_factory=dict)  # the other varied keys' held values
    panels: list[Panel] = field(default_factory=list)
    logx: bool = False
    logy: bool = False
    runs: int = 0               # ok runs drawn (the most of any panel)
    dropped: int = 0            # lines of a single point left out (in a panel)
    skip: str = ""              # why the figure is not drawn ("" when it is)


# ----------------------------------------------------------------------------- reading
def is_sweep_dir(d: str | Path) -> bool:
    """Return True when DIR holds a sweep's sweep.json or results.csv."""
    d = Path(d)
    return (d / "sweep.json").is_file() or (d / "results.csv").is_file()


def canon(v: Any) -> str:
    """Return one spelling of a value for comparisons: 3, '3' and '3.0' give '3.0'; [20, 10, 10]
    and '20x10x10' give '20.0x10.0x10.0'; anything else its text."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "x".join(canon(x) for x in v)
    s = str(v).strip()
    try:
        return repr(float(s))
    except ValueError:
        pass
    parts = s.split("x")
    if len(parts) > 1:
        try:
            return "x".join(repr(float(p)) for p in parts)
        except ValueError:
            pass
    return s


def show(v: str) -> str:
    """Return a canonical value as written in titles and messages: '12.0' -> '12', '1e-05'."""
    try:
        return f"{float(v):g}"
    except ValueError:
        return "x".join(f"{float(p):g}" for p in v.split("x")) if _is_vector(v) else v


def _is_vector(v: str) -> bool:
    try:
        return len([float(p) for p in v.split("x")]) > 1
    except ValueError:
        return False


def numeric(values: np.ndarray) -> np.ndarray:
    """Return values (n,) str as floats (n,), NaN where a value is not a number."""
    out = np.full(len(values), np.nan)
    for i, v in enumerate(values):
        try:
            out[i] = float(v)
        except ValueError:
            pass
    return out


def _status(s: str) -> str:
    return "failed" if s.startswith("failed") else (s or "empty")


def read_results(d: str | Path) -> Table:
    """Read DIR/results.csv into a Table of its ok runs (InputError, one line, when it is missing,
    empty, not a sweep's table, or has no ok run)."""
    p = Path(d) / "results.csv"
    if not p.is_file():
        raise InputError("DIR", f"{p} not found (pbem sweep writes it when it starts the runs)")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError("DIR", f"{p} cannot be read ({type(e).__name__})") from None
    rows = [r for r in csv.reader(io.StringIO(text)) if r]
    if not rows:
        raise InputError("DIR", f"{p} is empty")
    header, body = rows[0], rows[1:]
    for c in ("run", "seed", "status"):
        if c not in header:
            raise InputError("DIR", f"{p} is not a pbem sweep table (no column {c!r})")
    if not body:
        raise InputError("DIR", f"{p} has no runs (a header only)")
    for i, r in enumerate(body):
        if len(r) != len(header):
            raise InputError("DIR", f"{p} line {i + 2}: {len(r)} cells, the header has {len(header)}")
    col = {c: np.array([r[j] for r in body], dtype=object) for j, c in enumerate(header)}
    status = col["status"]
    ok = status == "ok"
    left: dict[str, int] = {}
    for s in status[~ok]:
        left[_status(s)] = left.get(_status(s), 0) + 1
    if not ok.any():
        raise InputError("DIR", f"{p} has no run with status ok yet (" + ", ".join(
            f"{n} {s}" for s, n in left.items()) + ")")
    keys = header[header.index("run") + 1:header.index("seed")]
    try:
        seed = np.array([int(s) for s in col["seed"][ok]], dtype=np.int64)
    except ValueError:
        raise InputError("DIR", f"{p}: a seed that is not a whole number") from None
    nums = {c: numeric(col[c][ok]) for c in header[header.index("seed") + 1:]
            if c not in ("status",)}
    return Table(keys=keys, values={k: np.array([canon(v) for v in col[k][ok]], dtype=object)
                                    for k in keys},
                 seed=seed, numbers=nums, runs=col["run"][ok].astype(str), total=len(body),
                 left_out=left)


def read_base(d: str | Path) -> dict:
    """Return the base scene's TOML dict from DIR/sweep.json ({} when there is none to read)."""
    p = Path(d) / "sweep.json"
    try:
        return json.loads(json.loads(p.read_text())["base"])
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def base_value(base: dict, key: str) -> str | None:
    """Return a key's value (canonical) as the base scene writes it, None when it does not."""
    sec, k = key.split(".", 1)
    tab = base.get(sec)
    return canon(tab[k]) if isinstance(tab, dict) and k in tab else None


# ----------------------------------------------------------------------------- selecting
def varies(t: Table, key: str) -> bool:
    """Return True when key is a varied key with two or more values among the ok runs."""
    return key in t.keys and len(set(t.values[key])) > 1


def reference(t: Table, key: str, base: dict) -> str:
    """Return the value (canonical) a figure holds a varied key at: the base scene's when an ok
    run has it, else the value of the most ok runs (ties: the first in results.csv)."""
    vals = list(t.values[key])
    b = base_value(base, key)
    if b is not None and b in vals:
        return b
    counts = {v: vals.count(v) for v in dict.fromkeys(vals)}
    return max(counts, key=lambda v: counts[v])  # max keeps the first of equal counts


def held(t: Table, free: tuple[str, ...], base: dict) -> tuple[np.ndarray, dict[str, str]]:
    """Return the mask (n,) of the ok runs with every varied key but `free` at its reference
    value, and those values {key: canonical value} (the keys of a single value included)."""
    mask = np.ones(len(t.seed), bool)
    fixed = {}
    for k in t.keys:
        if k in free:
            continue
        fixed[k] = reference(t, k, base)
        mask &= t.values[k] == fixed[k]
    return mask, fixed


def seed_stats(labels: list[np.ndarray], y: np.ndarray) -> tuple[list[tuple], np.ndarray,
                                                                    np.ndarray, np.ndarray]:
    """Return the distinct label tuples (m, first-seen order) of the label columns [(n,), ...] and
    y's (n,) mean, sample s.d. (ddof 1; NaN below 2 values) and count (m,) over each one's rows,
    NaN values of y left out (mean NaN with none)."""
    y = np.asarray(y, float)
    groups: dict[tuple, list[int]] = {}
    for i, lab in enumerate(zip(*labels) if labels else [()] * len(y)):
        groups.setdefault(tuple(lab), []).append(i)
    keys = list(groups)
    mean, sd, n = np.full(len(keys), np.nan), np.full(len(keys), np.nan), np.zeros(len(keys), np.int64)
    for g, k in enumerate(keys):
        v = y[groups[k]]
        v = v[np.isfinite(v)]
        n[g] = len(v)
        if len(v):
            mean[g] = v.mean()
        if len(v) > 1:
            sd[g] = v.std(ddof=1)
    return keys, mean, sd, n


def lines_of(t: Table, mask: np.ndarray, x_key: str, column: str,
             line_key: str | None = None) -> tuple[list[Line], int]:
    """Return the Lines (by ascending line value) of column's seed means against x_key over the
    masked runs, one per value of line_key, points without data left out, and the number of
    lines of a single point left out (only when line_key is given)."""
    x = numeric(t.values[x_key])[mask]
    lv = t.values[line_key][mask] if line_key else np.full(mask.sum(), "", dtype=object)
    keys, mean, sd, n = seed_stats([lv, x], t.numbers[column][mask])
    out, dropped = [], 0
    for v in sorted(set(k[0] for k in keys), key=_order):
        idx = [i for i, k in enumerate(keys) if k[0] == v and n[i] > 0]
        idx.sort(key=lambda i: keys[i][1])
        if not idx:
            continue
        if line_key and len(idx) < 2:
            dropped += 1
            continue
        out.append(Line(v if line_key else None, np.array([keys[i][1] for i in idx]),
                        mean[idx], sd[idx], n[idx]))
    return out, dropped


def _order(v: str):
    f = numeric(np.array([v], dtype=object))[0]
    return (0, f, "") if np.isfinite(f) else (1, 0.0, v)


def log_sensible(values: np.ndarray) -> bool:
    """Return True when values (any shape) are all > 0 and span at least a factor 10."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return bool(len(v) and v.min() > 0 and v.max() >= 10.0 * v.min())


# ----------------------------------------------------------------------------- fits
def power_law(x: np.ndarray, y: np.ndarray) -> dict | None:
    """Fit y = prefactor x^p by least squares of log y on log x over the points with x, y > 0
    (m,): {p, p_se, prefactor, n}; p_se None with 2 points; None with fewer than 2 distinct x."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    m = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    lx, ly = np.log(x[m]), np.log(y[m])
    n = int(m.sum())
    if n < 2 or np.ptp(lx) == 0:
        return None
    xm, ym = lx.mean(), ly.mean()
    sxx = float(((lx - xm) ** 2).sum())
    p = float(((lx - xm) * (ly - ym)).sum() / sxx)
    b = ym - p * xm
    res = ly - (b + p * lx)
    se = math.sqrt(float(res @ res) / (n - 2) / sxx) if n > 2 else None
    return {"p": p, "p_se": se, "prefactor": math.exp(b), "n": n}


def crossing(q: np.ndarray, l: np.ndarray, threshold: float = THRESHOLD) -> tuple[float, int, int] | str:
    """Return (q*, i, j): where l (m,), the seed-mean l_st* (a) at influx densities q (m,) ascending,
    first reaches threshold, linear in l against log q between the last run below it (i) and
    the first at/above it (j = i + 1); or a sentence saying why there is no crossing."""
    q, l = np.asarray(q, float), np.asarray(l, float)
    above = l >= threshold
    if not above.any():
        return f"l_st* < {threshold:g} up to the largest influx ({q[-1]:.3g})"
    j = int(np.argmax(above))
    if j == 0:
        return f"l_st* >= {threshold:g} already at the smallest influx ({q[0]:.3g})"
    i = j - 1
    if l[j] == threshold:  # on the run itself (exp(log q) would be q to rounding)
        return float(q[j]), i, j
    f = (threshold - l[i]) / (l[j] - l[i])
    return float(math.exp(math.log(q[i]) + f * (math.log(q[j]) - math.log(q[i])))), i, j


def threshold_boundary(c: np.ndarray, q: np.ndarray, l: np.ndarray,
                       threshold: float = THRESHOLD) -> tuple[list[dict], list[dict]]:
    """Return Fig. 7a's boundary from seed-mean points (m,) of damping c*, influx density q and
    l_st* (a): per c with a crossing {c, influx, below: [q, l], above: [q, l]}, and the c values
    without one [{c, why, boundary_above: q_max} (all below) or {c, why, boundary_at_or_below:
    q_min} (all at/above)], both by ascending c (see crossing; NaN l_st left out)."""
    c, q, l = (np.asarray(a, float) for a in (c, q, l))
    points, skipped = [], []
    for cv in np.unique(c[np.isfinite(c)]):
        m = (c == cv) & np.isfinite(l) & np.isfinite(q) & (q > 0)
        o = np.argsort(q[m])
        qs, ls = q[m][o], l[m][o]
        if len(qs) == 0:
            skipped.append({"c": float(cv), "why": "no runs with l_st*"})
            continue
        r = crossing(qs, ls, threshold)
        if isinstance(r, str):
            # what the column still says: the boundary lies above its largest influx (all
            # below) or at or below its smallest (all at/above)
            bound = ({"boundary_above": float(qs[-1])} if (ls < threshold).all()
                     else {"boundary_at_or_below": float(qs[0])})
            skipped.append({"c": float(cv), "why": r, **bound})
            continue
        qb, i, j = r
        points.append({"c": float(cv), "influx": qb, "below": [float(qs[i]), float(ls[i])],
                       "above": [float(qs[j]), float(ls[j])]})
    return points, skipped


def grid(c: np.ndarray, q: np.ndarray, l: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the distinct c (nc,) and q (nq,) ascending and l on that grid (nq, nc), NaN where
    no point is, from points (m,) with one value per (c, q)."""
    cu, qu = np.unique(c), np.unique(q)
    z = np.full((len(qu), len(cu)), np.nan)
    z[np.searchsorted(qu, q), np.searchsorted(cu, c)] = l
    return cu, qu, z


# ----------------------------------------------------------------------------- the figures
def plan(t: Table, base: dict, spec: tuple) -> Plan:
    """Return what one of FIGURES draws from the table (or why it is skipped)."""
    stem, figure, x, line, columns, letters, logx, logy, fit = spec
    pl = Plan(stem, figure, x, line)
    if x not in t.keys:
        pl.skip = f"{x} is not varied in this sweep"
        return pl
    if not varies(t, x):
        pl.skip = f"{x} takes one value ({show(t.values[x][0])}) in the ok runs"
        return pl
    mask, pl.fixed = held(t, (x, line) if line else (x,), base)
    xs = numeric(t.values[x])
    if not np.isfinite(xs[mask]).all():
        pl.skip = f"{x} has values that are not numbers"
        return pl
    at = f" at {describe(pl.fixed)}" if pl.fixed else ""
    if len(set(xs[mask])) < 2:
        pl.skip = f"{x} takes one value{at}"
        return pl
    line = line if line in t.keys else None
    pl.line = line
    for col, letter in zip(columns, letters):
        ls, dropped = lines_of(t, mask, x, col, line)
        pl.dropped = max(pl.dropped, dropped)  # the same lines in each panel
        if fit:
            for ln in ls:
                ln.fit = power_law(ln.x, ln.mean)
        if ls:
            pl.panels.append(Panel(col, letter, ls))
    if not pl.panels:
        what = " and ".join(columns)
        pl.skip = (f"no {line} value has two {x} values with {what}{at}" if line and pl.dropped
                   else f"no {what} values in the ok runs{at}")
        return pl
    pl.runs = max(int(sum(ln.n.sum() for ln in p.lines)) for p in pl.panels)
    allx = np.concatenate([ln.x for p in pl.panels for ln in p.lines])
    ally = np.concatenate([ln.mean for p in pl.panels for ln in p.lines])
    pl.logx = log_sensible(allx) if logx == "auto" else bool(logx) and allx.min() > 0
    pl.logy = log_sensible(ally) if logy == "auto" else bool(logy) and np.nanmin(ally) > 0
    return pl


def describe(fixed: dict[str, str]) -> str:
    """Return 'adhesion.r_det = 12, adhesion.k = 100' for held values."""
    return ", ".join(f"{k} = {show(v)}" for k, v in fixed.items())


def inlet_area(box: str | None) -> float | None:
    """Return the inlet cross-section L_y L_z (a^2) of a box value '20.0x10.0x10.0' (None if none)."""
    if not box or not _is_vector(box):
        return None
    v = [float(p) for p in box.split("x")]
    return v[1] * v[2] if len(v) == 3 else None


def bracket_range(points: list[dict]) -> list[float] | None:
    """Return [p_min, p_max]: the fitted exponent's extremes when each boundary point may lie
    anywhere in its bracket (the influx of the run below and above the threshold), i.e. over
    the fits through every choice of bracket ends (2^m; None with fewer than 2 points or m > 12).
    Without seed scatter this bounds p where a standard error cannot (2 points)."""
    m = len(points)
    if m < 2 or m > 12 or len({p["c"] for p in points}) < 2:
        return None
    c = [p["c"] for p in points]
    ends = [(p["below"][0], p["above"][0]) for p in points]
    ps = []
    for pick in itertools.product((0, 1), repeat=m):
        f = power_law(c, [e[k] for e, k in zip(ends, pick)])
        if f is not None:
            ps.append(f["p"])
    return [min(ps), max(ps)] if ps else None


def inverse_law(points: list[dict], skipped: list[dict]) -> dict | None:
    """Return the prefactors A of the law influx = A / c* that the grid allows: {A: [lo, hi],
    from: [c of lo, c of hi]} with A c*^-1 inside every boundary point's bracket and beyond
    every skipped column's bound (lo >= hi: no such law); None without a boundary point."""
    if not points:
        return None
    lo, hi, c_lo, c_hi = -math.inf, math.inf, None, None
    for p in points:
        if p["c"] * p["below"][0] > lo:
            lo, c_lo = p["c"] * p["below"][0], p["c"]
        if p["c"] * p["above"][0] < hi:
            hi, c_hi = p["c"] * p["above"][0], p["c"]
    for sk in skipped:
        if "boundary_above" in sk and sk["c"] * sk["boundary_above"] > lo:
            lo, c_lo = sk["c"] * sk["boundary_above"], sk["c"]
        if "boundary_at_or_below" in sk and sk["c"] * sk["boundary_at_or_below"] < hi:
            hi, c_hi = sk["c"] * sk["boundary_at_or_below"], sk["c"]
    return {"A": [lo, hi], "from": [c_lo, c_hi]}


def phase(t: Table, base: dict, threshold: float = THRESHOLD) -> dict:
    """Return Fig. 7a's numbers (phase.json): the seed-mean l_st* over (c*, influx density =
    cells.influx_rate / (L_y L_z), cells per a^2 per a/U), the boundary, the fit; {"skip": why}
    when c* or the influx does not vary."""
    for k in (C, INFLUX):
        if k not in t.keys:
            return {"skip": f"{k} is not varied in this sweep"}
        if not varies(t, k):
            return {"skip": f"{k} takes one value ({show(t.values[k][0])}) in the ok runs"}
    mask, fixed = held(t, (C, INFLUX), base)
    box = fixed.get(BOX) or base_value(base, BOX)
    area = inlet_area(box)
    if area is None:
        return {"skip": "the box (domain.box) is unknown: DIR/sweep.json is missing or its base "
                        "scene has no box"}
    c, rate = numeric(t.values[C])[mask], numeric(t.values[INFLUX])[mask]
    keys, mean, sd, n = seed_stats([c, rate], t.numbers["l_st_mean"][mask])
    ok = n > 0
    cs = np.array([k[0] for k in keys])[ok]
    qs = np.array([k[1] for k in keys])[ok] / area
    mean, sd, n = mean[ok], sd[ok], n[ok]
    if not len(cs):
        return {"skip": "no l_st_mean values in the ok runs" + (f" at {describe(fixed)}" if fixed else "")}
    points, skipped = threshold_boundary(cs, qs, mean, threshold)
    fit = power_law([p["c"] for p in points], [p["influx"] for p in points])
    p_range = bracket_range(points)
    return {
        "figure": PHASE_FIGURE[1], "threshold": threshold, "fixed": {k: show(v) for k, v in fixed.items()},
        "box": show(box), "inlet_area": area,
        "influx_density": "cells.influx_rate / (L_y L_z): cells per a^2 per a/U",
        "runs": int(mask.sum()),
        "points": [{"c": float(a), "influx": float(b), "l_st_mean": float(m),
                    "l_st_sd": None if not np.isfinite(s) else float(s), "seeds": int(k)}
                   for a, b, m, s, k in zip(cs, qs, mean, sd, n)],
        "boundary": points, "skipped": skipped,
        "p": fit["p"] if fit else None, "p_se": fit["p_se"] if fit else None,
        "prefactor": fit["prefactor"] if fit else None, "fit_points": fit["n"] if fit else len(points),
        "p_range": p_range, "inverse_law": inverse_law(points, skipped),
        "method": PHASE_METHOD,
    }

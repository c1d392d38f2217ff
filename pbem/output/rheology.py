"""The streamer's rheology from its cells and bonds (paper, Appendix A.2; Figs 6 and 9).

Downstream of the bodies' downstream face x0 a grid of cubes of side CUBE (2.5a) is laid
from x0 (in x) and from 0 (in y and z, wrapped into the box). A *streamer cube* holds at
least one wall-connected cell. In each (eqs A1-A2):

    sigma = -sum_i F_x^i / A                 A = CUBE^2, F^i the net bond force on cell i
    eps   = (1/n) sum_i eps_cell^i           eps_cell: the mean over the cell's bonds of eps^j

A bond is a Maxwell element, a spring k in series with a dashpot c (cells.model): its length
is |r| = r0 + dX1 + dX2 with the spring's extension dX1 = T/k and the dashpot's dX2, and
T = k dX1 = c d(dX2)/dt. eps^j and its rate have two readings each (STRAIN_READINGS,
RATE_READINGS; the defaults are the paper's words):

    spring   eps^j = (dX1 / r0) |r . e_x| / |r|              (default)
    bond     eps^j = ((|r| - r0) / r0) |r . e_x| / |r|       (the dashpot's creep included)
    dashpot  rate^j = (d dX2/dt / r0) |r . e_x| / |r| = (T / c) / r0 |r . e_x| / |r|  (default)
    velocity rate^j = d(bond eps^j)/dt from the two cells' velocities

sigma, eps and the rates are averaged over the streamer cubes at each output time, and E is
the slope of the least-squares line of sigma against eps over a window of times; mu_s the
slope of sigma against the strain rate. Units: sigma in mu U / a, so E* = E a / (mu U) and
mu_s* = mu_s / mu directly. Plain numpy on arrays; no PETSc, no files.
"""

from __future__ import annotations

import numpy as np

from pbem.cells import model as C
from pbem.cells.model import WALL

CUBE = 2.5  # a: the grid's side dx = dy = dz (Appendix A.2)

# The readings of eps^j and of its rate: name -> (the series column, what it is). The one
# definition: the series, pbem rheology's --strain / --rate and rheology.json all use these.
STRAIN_READINGS = {
    "spring": ("strain_spring",
               "the spring's strain (dX1 / r0) |r . e_x| / |r|, dX1 = T / k the spring's "
               "extension (cells.model.tension): the paper's eps^j with |r^j| \"the length of "
               "the j-th spring\" and eps_cell \"the average strain of spring elements\" "
               "(Appendix A.2). A bond is a spring in series with a dashpot, so the spring's "
               "length is |r| less the dashpot's extension: the dashpot's creep is not this "
               "strain, and E = sigma / eps is the springs' stiffness seen through the streamer "
               "(the paper's E* 'almost proportional' to k*, c* without 'significant "
               "influence'). The default"),
    "bond": ("strain",
             "the whole bond's strain ((|r| - r0) / r0) |r . e_x| / |r|: the spring's and the "
             "dashpot's extensions together, so a creeping streamer's strain grows while its "
             "stress does not (pbem's reading before the spring's)"),
}
RATE_READINGS = {
    "dashpot": ("strain_rate_dashpot",
                "the dashpot's strain rate (d dX2/dt / r0) |r . e_x| / |r| = (T / c) / r0 "
                "|r . e_x| / |r| (cells.model.dashpot_rate): in the Maxwell element the same "
                "tension drives the spring's strain and the dashpot's rate, so mu_s = sigma / rate "
                "is the dashpots' viscosity seen through the streamer (the paper's mu_s* "
                "proportional to c* and independent of k*), the counterpart of the spring's "
                "strain. Per bond it is k/c times the spring's strain, so with that strain "
                "mu_s / E = c / k exactly and the two fits share R^2: mu_s is E rescaled, not a "
                "second measurement. The default"),
    "velocity": ("strain_rate",
                 "d eps^j/dt of the whole bond's strain from its two cells' velocities over the "
                 "last step (bond_strain_rate): the spring's and the dashpot's rates together"),
}
DEFAULT_STRAIN, DEFAULT_RATE = "spring", "dashpot"
# every rheology column of the series (sim.series.rheology_row), in the row's order
COLUMNS = ("stress", "strain", "strain_spring", "strain_rate", "strain_rate_dashpot",
           "streamer_cubes")

# the paper leaves these open (issue 20); each is ours, and rheology.json carries them
READINGS = {
    "stress_sign": "sigma = -sum F_x / A: the net bond force on a streamer cube's cells points "
                   "upstream (it balances their drag), so a streamer held in tension by the flow "
                   "has sigma > 0",
    "cells_counted": "wall-connected cells with x >= x0, not the wall cells (their bond force "
                     "is taken by the wall)",
    "strain_projection": "|r . e_x| / |r|: a bond stretched along the flow counts whatever its "
                         "orientation",
    "natural_length": "r0 = the bond's rest length, the distance at formation",
}
# how the slope is taken (the paper: "the slope of the least-squares linear approximation at
# the plotted points"; whether through the origin it does not say)
FITS = {
    "origin": "least squares through the origin, sigma = E eps: the law of an elastic streamer "
              "has no offset, and within a window the rows' mean strain spans only 8-38 %, so "
              "a line with an intercept is set by the cloud's shape (docs/rheology.md). The "
              "default",
    "line": "least-squares line with an intercept; E and mu_s are its slopes",
}
DEFAULT_FIT = "origin"
ROWS_USED = ("both fits over the same rows (a row without sigma, eps or the rate, NaN before a "
             "column existed, is left out of both)")
# the strain rate of files written without the chosen rate (velocity) anywhere
RATE_FROM_ROWS = ("d(mean eps)/dt by second-order differences between output rows (np.gradient), "
                  "over the rows with streamer cubes: this file has no strain_rate column")

# the paper's conversion (a = 1 um, mu = 1 mPa s, U = 4.5 mm/s)
A_M, MU_PA_S, U_M_S = 1e-6, 1e-3, 4.5e-3


def projection(d: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Return |r_hat . e_x| (m,) of bonds with vectors d (m, 3) and lengths r (m,) in a."""
    return np.abs(np.asarray(d, float)[:, 0]) / np.maximum(np.asarray(r, float), 1e-300)


def bond_strain(d: np.ndarray, r: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """Return the whole bond's strain (m,): ((r - r0)/r0) |d_x|/r; d (m, 3), r and r0 (m,) in a."""
    return (np.asarray(r, float) - rest) / rest * projection(d, r)


def spring_strain(d: np.ndarray, r: np.ndarray, rest: np.ndarray, f: np.ndarray, k: float) -> np.ndarray:
    """Return the spring's strain (m,): (f/k)/r0 |d_x|/r; d (m, 3), r, r0 (m,) in a, f (m,) mu a U."""
    # f / k is the spring's extension dX1: f from cells.model.tension, inverted, not a second law
    return np.asarray(f, float) / k / rest * projection(d, r)


def dashpot_strain_rate(d: np.ndarray, r: np.ndarray, rest: np.ndarray, f: np.ndarray,
                        c: float) -> np.ndarray:
    """Return the dashpot's strain rate (m,) U/a: (f/c)/r0 |d_x|/r; d (m, 3), r, r0, tension f (m,)."""
    # dX2/dt from the bond law's other half, cells.model.dashpot_rate
    return C.dashpot_rate(np.asarray(f, float), float(c)) / rest * projection(d, r)


def bond_strain_rate(d: np.ndarray, r: np.ndarray, rest: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Return d eps^j/dt (m,) of bonds with vectors d (m, 3), lengths r and r0 (m,) and their
    cells' relative velocity dv = v_b - v_a (m, 3): the time derivative of bond_strain."""
    d, dv = np.asarray(d, float), np.asarray(dv, float)
    r = np.maximum(np.asarray(r, float), 1e-300)
    rest = np.asarray(rest, float)
    rdot = (d * dv).sum(axis=1) / r                       # d|r|/dt
    ax = projection(d, r)                                 # |r . e_x| / |r|
    axdot = np.sign(d[:, 0]) * dv[:, 0] / r - ax * rdot / r
    return rdot / rest * ax + (r - rest) / rest * axdot


def bond_values(d, r, rest, f, k: float, c: float, dv=None) -> dict[str, np.ndarray]:
    """Return each bond's strains and strain rates (m,) by series column (COLUMNS): d (m, 3), r,
    r0, tension f (m,); with the cells' relative velocities dv (m, 3) also the velocity rate."""
    out = {"strain": bond_strain(d, r, rest), "strain_spring": spring_strain(d, r, rest, f, k),
           "strain_rate_dashpot": dashpot_strain_rate(d, r, rest, f, c)}
    if dv is not None:
        out["strain_rate"] = bond_strain_rate(d, r, rest, dv)
    return out


def cell_strain(n: int, rows: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """Return each cell's mean (n,) of a bond value eps (m,) over bonds rows (m, 2); NaN without bonds."""
    rows = np.asarray(rows, np.int64).reshape(-1, 2)
    s = np.bincount(rows[:, 0], eps, n) + np.bincount(rows[:, 1], eps, n)
    c = np.bincount(rows[:, 0], minlength=n) + np.bincount(rows[:, 1], minlength=n)
    out = np.full(n, np.nan)
    has = c > 0
    out[has] = s[has] / c[has]
    return out


def cube_keys(pos: np.ndarray, x0: float, box, dx: float = CUBE) -> np.ndarray:
    """Return the integer cube (ix, iy, iz) (n, 3) of each position: x from x0, y and z from 0, wrapped."""
    p = np.asarray(pos, float).reshape(-1, 3)
    yz = p[:, 1:].copy()
    if box is not None:
        yz = np.mod(yz, np.asarray(box[1:], float))
    return np.column_stack([np.floor((p[:, 0] - x0) / dx), np.floor(yz / dx)]).astype(np.int64)


def streamer_cubes(pos, force_x, cell_values: dict, member, x0: float, box, dx: float = CUBE):
    """Return (sigma (k,) mu U / a, {name: the cubes' means (k,)}, cells (k,)) of the streamer cubes.

    member (n,): the cells that count (READINGS["cells_counted"]); force_x (n,) the x component
    of each cell's net bond force; cell_values {name: (n,)}, each cell's mean of a bond value
    (cell_strain). A cube's value is the mean over its counted cells with bonds.
    """
    pos = np.asarray(pos, float).reshape(-1, 3)
    i = np.flatnonzero(np.asarray(member, bool) & (pos[:, 0] >= x0))
    if len(i) == 0:
        return np.zeros(0), {n: np.zeros(0) for n in cell_values}, np.zeros(0, np.int64)
    _, inv = np.unique(cube_keys(pos[i], x0, box, dx), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    k = int(inv.max()) + 1
    sigma = -np.bincount(inv, np.asarray(force_x, float)[i], k) / (dx * dx)

    def mean(v):
        e = np.asarray(v, float)[i]
        ok = np.isfinite(e)
        return np.bincount(inv[ok], e[ok], k) / np.maximum(np.bincount(inv[ok], minlength=k), 1)

    return sigma, {n: mean(v) for n, v in cell_values.items()}, np.bincount(inv, minlength=k)


def state_rheology(pos, states, connected, rows, rest, f, force_x, k: float, c: float, x0: float,
                   box, velocity=None, dx: float = CUBE) -> dict:
    """Return one state's means over the streamer cubes by series column (COLUMNS; strain_rate
    only with velocity): pos (n, 3), states (n,), connected (n,) bool, bond rows (m, 2) with
    natural lengths rest and tensions f (m,), force_x (n,), the cells' velocities (n, 3).

    Zeros when there is no streamer cube: run.h5 holds no NaN, and the count tells.
    """
    pos = np.asarray(pos, float).reshape(-1, 3)
    rows = np.asarray(rows, np.int64).reshape(-1, 2)
    d, r = C.bond_geometry(pos, rows, box)  # minimum image in y and z, as the bonds
    dv = None
    if velocity is not None:
        v = np.asarray(velocity, float).reshape(-1, 3)
        dv = v[rows[:, 1]] - v[rows[:, 0]]
    per_bond = bond_values(d, r, np.asarray(rest, float), f, k, c, dv)
    per_cell = {n: cell_strain(len(pos), rows, v) for n, v in per_bond.items()}
    member = np.asarray(connected, bool) & (np.asarray(states) != WALL)
    sigma, cubes, _ = streamer_cubes(pos, force_x, per_cell, member, x0, box, dx)
    out = {"stress": float(sigma.mean()) if len(sigma) else 0.0}
    out.update({n: float(v.mean()) if len(sigma) else 0.0 for n, v in cubes.items()})
    out["streamer_cubes"] = len(sigma)
    return {n: out[n] for n in COLUMNS if n in out}


def snapshot_rheology(snap, k: float, c: float, x0: float, box) -> tuple[dict, bool]:
    """Return (state_rheology of a run file's Snapshot, r0 stored?).

    Snapshots store each bond's rest length r0 ("rest") and dashpot extension since issue 20;
    older ones only its length and tension, from which only r0 plus the dashpot's extension
    (length - tension / k) follows: then every value divides by r0 + dX2 instead of r0, the
    bond's strain is the spring's, and the last value says so (False). strain_rate needs the
    cells' velocities (stored since the series had that column) and r0.
    """
    eb, ec = snap.extra_bonds, snap.extra_cells
    has_rest = "rest" in eb
    rest = eb["rest"] if has_rest else eb["length"] - eb["tension"] / k
    vel = ec.get("velocity") if has_rest else None
    return state_rheology(snap.positions, snap.states, ec["connected"] > 0, snap.bond_index, rest,
                          eb["tension"], ec["force"][:, 0], k, c, x0, box, velocity=vel), has_rest


def serial_factor(res: np.ndarray) -> tuple[float, float]:
    """Return (rho, f): the lag-1 autocorrelation rho of residuals (n,) in time order, clipped to
    [0, 0.99], and the factor f = sqrt((1 + rho) / (1 - rho)) by which an AR(1) series' standard
    error of a mean (or slope) exceeds the independent rows' (n / f^2 effective points)."""
    r = np.asarray(res, float) - np.mean(res)
    den = float(r @ r)
    rho = float(r[1:] @ r[:-1]) / den if den > 0 and len(r) > 2 else 0.0
    rho = min(max(rho, 0.0), 0.99)
    return rho, float(np.sqrt((1 + rho) / (1 - rho)))


def fit_line(x, y) -> dict:
    """Return the least-squares line y = slope x + intercept of points in time order: slope,
    intercept, their standard errors (serial_factor times the independent rows' ones: output
    rows 1 t* apart are correlated; slope_se_iid without it), R^2 and the number of points (n >= 3)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    n = len(x)
    if n < 3:
        raise ValueError(f"a line through {n} point(s): need at least 3")
    X = np.column_stack([x, np.ones(n)])
    beta, *_ = np.linalg.lstsq(X, y, rcond=None)
    res = y - X @ beta
    ss_res, ss_tot = float(res @ res), float(((y - y.mean()) ** 2).sum())
    s2 = ss_res / (n - 2)
    cov = s2 * np.linalg.pinv(X.T @ X)
    rho, f = serial_factor(res)
    se = float(np.sqrt(max(cov[0, 0], 0.0)))
    return {"slope": float(beta[0]), "intercept": float(beta[1]),
            "slope_se": f * se, "slope_se_iid": se, "lag1": rho,
            "intercept_se": f * float(np.sqrt(max(cov[1, 1], 0.0))),
            "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan"), "n": n}


def fit_origin(x, y) -> dict:
    """Return the least-squares line y = slope x through the origin of points in time order: slope,
    its standard error (serial_factor times the independent rows' one, slope_se_iid),
    R^2 (1 - SS_res / SS_tot about the mean, as fit_line's: negative when the mean fits better)
    and the number of points (n >= 3); intercept 0."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    n = len(x)
    if n < 3:
        raise ValueError(f"a line through {n} point(s): need at least 3")
    sxx = float(x @ x)
    if not sxx > 0:
        raise ValueError("every point at x = 0: no slope through the origin")
    slope = float(x @ y) / sxx
    res = y - slope * x
    ss_res, ss_tot = float(res @ res), float(((y - y.mean()) ** 2).sum())
    rho, f = serial_factor(res)
    se = float(np.sqrt(ss_res / (n - 1) / sxx))
    return {"slope": slope, "intercept": 0.0, "slope_se": f * se, "slope_se_iid": se,
            "lag1": rho, "intercept_se": 0.0,
            "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan"), "n": n}


def rheology(t, sigma, eps, cubes, window=None, rate=None, strain_reading: str = DEFAULT_STRAIN,
             rate_reading: str = DEFAULT_RATE, min_cubes: int = 1, fit: str = DEFAULT_FIT) -> dict:
    """Return E*, mu_s* and their fits from the rows' mean sigma, eps and rate (arrays over output
    rows at times t*; eps and rate of the named readings, STRAIN_READINGS and RATE_READINGS).

    rate None: d eps/dt between rows (RATE_FROM_ROWS). Rows with fewer than min_cubes (>= 1)
    streamer cubes, or a NaN, are left out; window (t0, t1) selects the rows. Raises ValueError
    naming what is missing when fewer than 3 rows remain.
    """
    if strain_reading not in STRAIN_READINGS or rate_reading not in RATE_READINGS or fit not in FITS:
        raise ValueError(f"unknown reading {strain_reading!r} / {rate_reading!r} / {fit!r}")
    min_cubes = max(int(min_cubes), 1)
    t, sigma, eps = (np.asarray(v, float) for v in (t, sigma, eps))
    given = rate is not None
    rate = np.asarray(rate, float) if given else np.zeros_like(t)
    # a restarted older file has NaN in the rows before a column existed
    ok = (np.asarray(cubes) >= min_cubes) & np.isfinite(sigma) & np.isfinite(eps) & np.isfinite(rate)
    if window is not None:
        ok &= (t >= window[0] - 1e-9) & (t <= window[1] + 1e-9)
    if ok.sum() < 3:
        which = "streamer cubes" if min_cubes == 1 else f"at least {min_cubes} streamer cubes"
        raise ValueError(f"{int(ok.sum())} output row(s) with {which}"
                         f"{' in the window' if window is not None else ''}: need at least 3")
    t, sigma, eps, rate = t[ok], sigma[ok], eps[ok], rate[ok]
    if not given:
        rate = np.gradient(eps, t, edge_order=2)
    how = {"origin": fit_origin, "line": fit_line}
    fe, fm = how[fit](eps, sigma), how[fit](rate, sigma)
    other = "line" if fit == "origin" else "origin"
    try:  # the other reading beside it, for comparison
        oe, om = how[other](eps, sigma), how[other](rate, sigma)
        beside = {"fit": other, "E": oe["slope"], "E_se": oe["slope_se"], "r2": oe["r2"],
                  "mu_s": om["slope"], "mu_s_se": om["slope_se"]}
    except ValueError as e:
        beside = {"fit": other, "error": str(e)}
    readings = dict(READINGS)
    readings["fit"] = f"{fit}: {FITS[fit]}; {ROWS_USED}"
    readings["strain"] = f"{strain_reading}: {STRAIN_READINGS[strain_reading][1]}"
    readings["strain_rate"] = (f"{rate_reading}: {RATE_READINGS[rate_reading][1]}" if given
                               else f"{rate_reading}: {RATE_FROM_ROWS}")
    readings["min_cubes"] = (f"{min_cubes}: rows with fewer streamer cubes are left out (a row of "
                             f"one or two cubes is a few cells, not a streamer's mean)")
    E, mu = fe["slope"], fm["slope"]
    return {
        "E": E, "E_se": fe["slope_se"], "mu_s": mu, "mu_s_se": fm["slope_se"],
        "fit": fit, "fit_strain": fe, "fit_strain_rate": fm,
        "other_fit": beside,
        "points": int(ok.sum()),
        "window": [float(t[0]), float(t[-1])],
        "relaxation_time": mu / E if E != 0 else float("nan"),
        "SI": {"E_Pa": E * MU_PA_S * U_M_S / A_M, "mu_s_Pa_s": mu * MU_PA_S,
               "relaxation_time_s": (mu / E) * A_M / U_M_S if E != 0 else float("nan"),
               "conversion": "a = 1 um, mu = 1 mPa s, U = 4.5 mm/s (the paper's)"},
        "units": "E* = E a / (mu U), mu_s* = mu_s / mu, relaxation time in a / U",
        "strain_reading": strain_reading, "rate_reading": rate_reading,
        "rate_from_rows": not given, "min_cubes": min_cubes,
        "readings": readings, "cube": CUBE,
        "data": {"t": t.tolist(), "sigma": sigma.tolist(), "eps": eps.tolist(),
                 "eps_rate": rate.tolist()},
    }

"""The streamer's rheology from its cells and bonds (paper, Appendix A.2; Figs 6 and 9).

Downstream of the bodies' downstream face x0 a grid of cubes of side CUBE (2.5a) is laid
from x0 (in x) and from 0 (in y and z, wrapped into the box). A *streamer cube* holds at
least one wall-connected cell. In each (eqs A1-A2):

    sigma = -sum_i F_x^i / A                 A = CUBE^2, F^i the net bond force on cell i
    eps   = (1/n) sum_i eps_cell^i           eps_cell: the mean over the cell's bonds of
    eps^j = ((|r^j| - r0^j) / r0^j) |r^j . e_x| / |r^j|,   r0 the bond's natural length.

sigma and eps are averaged over the streamer cubes at each output time, and E is the slope
of the least-squares line of sigma against eps over a window of times; mu_s the slope of
sigma against the strain rate (READINGS says which rate, and the other open readings).
Units: sigma in mu U / a, so E* = E a / (mu U) and mu_s* = mu_s / mu directly.
Plain numpy on arrays; no PETSc, no files.
"""

from __future__ import annotations

import numpy as np

from pbem.cells.model import WALL

CUBE = 2.5  # a: the grid's side dx = dy = dz (Appendix A.2)

# the paper leaves these open (issue 20); each is ours, and rheology.json carries them
READINGS = {
    "stress_sign": "sigma = -sum F_x / A: the net bond force on a streamer cube's cells points "
                   "upstream (it balances their drag), so a streamer held in tension by the flow "
                   "has sigma > 0",
    "cells_counted": "wall-connected cells with x >= x0, not the wall cells (their bond force "
                     "is taken by the wall)",
    "strain_projection": "|r . e_x| / |r|: a bond stretched along the flow counts whatever its "
                         "orientation",
    "natural_length": "r0 = the bond's rest length, the distance at formation (the dashpot's "
                      "extension is part of the strain)",
    "fit": "least-squares line with an intercept; E and mu_s are its slopes",
    "strain_rate": "each bond's d eps^j/dt from its two cells' velocities over the last step "
                   "(bond_strain_rate), averaged as eps is (the series column strain_rate)",
}
# the strain rate of files written before the series had its strain_rate column
RATE_FROM_ROWS = ("d(mean eps)/dt by second-order differences between output rows (np.gradient), "
                  "over the rows with streamer cubes: this file has no strain_rate column")

# the paper's conversion (a = 1 um, mu = 1 mPa s, U = 4.5 mm/s)
A_M, MU_PA_S, U_M_S = 1e-6, 1e-3, 4.5e-3


def bond_strain(d: np.ndarray, r: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """Return eps^j (m,): ((r - r0)/r0) |d_x|/r of bonds with vectors d (m, 3), lengths r and r0 (m,)."""
    r = np.asarray(r, float)
    return (r - rest) / rest * np.abs(np.asarray(d, float)[:, 0]) / np.maximum(r, 1e-300)


def bond_strain_rate(d: np.ndarray, r: np.ndarray, rest: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Return d eps^j/dt (m,) of bonds with vectors d (m, 3), lengths r and r0 (m,) and their
    cells' relative velocity dv = v_b - v_a (m, 3): the time derivative of bond_strain."""
    d, dv = np.asarray(d, float), np.asarray(dv, float)
    r = np.maximum(np.asarray(r, float), 1e-300)
    rest = np.asarray(rest, float)
    rdot = (d * dv).sum(axis=1) / r                       # d|r|/dt
    ax = np.abs(d[:, 0]) / r                              # |r . e_x| / |r|
    axdot = np.sign(d[:, 0]) * dv[:, 0] / r - ax * rdot / r
    return rdot / rest * ax + (r - rest) / rest * axdot


def cell_strain(n: int, rows: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """Return each cell's mean bond strain (n,), NaN for a cell without bonds; rows (m, 2)."""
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


def streamer_cubes(pos, force_x, eps_cell, member, x0: float, box, dx: float = CUBE,
                   rate_cell=None):
    """Return (sigma (k,), eps (k,), cells (k,)) of the streamer cubes, mu U / a and 1, and with
    rate_cell (n,) given also the cubes' strain rates (k,) (1 per unit time) last.

    member (n,): the cells that count (READINGS["cells_counted"]); force_x (n,) the x component
    of each cell's net bond force; eps_cell (n,) from cell_strain, rate_cell the same of
    bond_strain_rate. A cube's eps is the mean over its counted cells with bonds.
    """
    pos = np.asarray(pos, float).reshape(-1, 3)
    i = np.flatnonzero(np.asarray(member, bool) & (pos[:, 0] >= x0))
    if len(i) == 0:
        empty = (np.zeros(0), np.zeros(0), np.zeros(0, np.int64))
        return empty if rate_cell is None else (*empty, np.zeros(0))
    _, inv = np.unique(cube_keys(pos[i], x0, box, dx), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    k = int(inv.max()) + 1
    sigma = -np.bincount(inv, np.asarray(force_x, float)[i], k) / (dx * dx)

    def mean(v):
        e = np.asarray(v, float)[i]
        ok = np.isfinite(e)
        return np.bincount(inv[ok], e[ok], k) / np.maximum(np.bincount(inv[ok], minlength=k), 1)

    out = (sigma, mean(eps_cell), np.bincount(inv, minlength=k))
    return out if rate_cell is None else (*out, mean(rate_cell))


def state_stress_strain(pos, states, connected, rows, rest, force_x, x0: float, box,
                        dx: float = CUBE, velocity=None) -> tuple:
    """Return (mean sigma, mean eps, streamer cubes) of one state: pos (n, 3), states (n,),
    connected (n,) bool, bond rows (m, 2) with natural lengths rest (m,), force_x (n,); with
    the cells' velocities (n, 3) also the mean strain rate, last.

    Zeros when there is no streamer cube: run.h5 holds no NaN, and the count tells.
    """
    pos = np.asarray(pos, float).reshape(-1, 3)
    rows = np.asarray(rows, np.int64).reshape(-1, 2)
    d = pos[rows[:, 1]] - pos[rows[:, 0]]
    if box is not None:  # minimum image in y and z, as the bonds (x is not wrapped)
        L = np.asarray(box[1:], float)
        d[:, 1:] -= L * np.round(d[:, 1:] / L)
    r = np.sqrt((d * d).sum(axis=1))
    rest = np.asarray(rest, float)
    eps_c = cell_strain(len(pos), rows, bond_strain(d, r, rest))
    rate_c = None
    if velocity is not None:
        v = np.asarray(velocity, float).reshape(-1, 3)
        rate_c = cell_strain(len(pos), rows,
                             bond_strain_rate(d, r, rest, v[rows[:, 1]] - v[rows[:, 0]]))
    member = np.asarray(connected, bool) & (np.asarray(states) != WALL)
    got = streamer_cubes(pos, force_x, eps_c, member, x0, box, dx, rate_c)
    s, e = got[0], got[1]
    if len(s) == 0:
        return (0.0, 0.0, 0) if velocity is None else (0.0, 0.0, 0, 0.0)
    out = (float(s.mean()), float(e.mean()), len(s))
    return out if velocity is None else (*out, float(got[3].mean()))


def fit_line(x, y) -> dict:
    """Return the least-squares line y = slope x + intercept: slope, intercept, their standard
    errors, R^2 and the number of points (n >= 3)."""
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
    return {"slope": float(beta[0]), "intercept": float(beta[1]),
            "slope_se": float(np.sqrt(max(cov[0, 0], 0.0))),
            "intercept_se": float(np.sqrt(max(cov[1, 1], 0.0))),
            "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan"), "n": n}


def rheology(t, sigma, eps, cubes, window=None, rate=None) -> dict:
    """Return E*, mu_s* and their fits from the mean sigma and eps (arrays over output rows, t*).

    rate: the rows' mean strain rates (the series' strain_rate); None: d eps/dt between rows
    (RATE_FROM_ROWS). Rows without streamer cubes (cubes == 0) are left out; window (t0, t1)
    selects the rows. Raises ValueError naming what is missing when fewer than 3 rows remain.
    """
    t, sigma, eps = (np.asarray(v, float) for v in (t, sigma, eps))
    given = rate is not None
    rate = np.asarray(rate, float) if given else np.zeros_like(t)
    # a restarted older file has NaN in the rows before its strain_rate column existed
    ok = (np.asarray(cubes) > 0) & np.isfinite(sigma) & np.isfinite(eps) & np.isfinite(rate)
    if window is not None:
        ok &= (t >= window[0] - 1e-9) & (t <= window[1] + 1e-9)
    if ok.sum() < 3:
        raise ValueError(f"{int(ok.sum())} output row(s) with streamer cubes"
                         f"{' in the window' if window is not None else ''}: need at least 3")
    t, sigma, eps, rate = t[ok], sigma[ok], eps[ok], rate[ok]
    if not given:
        rate = np.gradient(eps, t, edge_order=2)
    fe, fm = fit_line(eps, sigma), fit_line(rate, sigma)
    readings = dict(READINGS)
    if not given:
        readings["strain_rate"] = RATE_FROM_ROWS
    E, mu = fe["slope"], fm["slope"]
    return {
        "E": E, "E_se": fe["slope_se"], "mu_s": mu, "mu_s_se": fm["slope_se"],
        "fit_strain": fe, "fit_strain_rate": fm, "points": int(ok.sum()),
        "window": [float(t[0]), float(t[-1])],
        "relaxation_time": mu / E if E != 0 else float("nan"),
        "SI": {"E_Pa": E * MU_PA_S * U_M_S / A_M, "mu_s_Pa_s": mu * MU_PA_S,
               "relaxation_time_s": (mu / E) * A_M / U_M_S if E != 0 else float("nan"),
               "conversion": "a = 1 um, mu = 1 mPa s, U = 4.5 mm/s (the paper's)"},
        "units": "E* = E a / (mu U), mu_s* = mu_s / mu, relaxation time in a / U",
        "readings": readings, "cube": CUBE,
        "data": {"t": t.tolist(), "sigma": sigma.tolist(), "eps": eps.tolist(),
                 "eps_rate": rate.tolist()},
    }


def snapshot_stress_strain(snap, k: float, x0: float, box) -> tuple[float, float, int, bool]:
    """Return (mean sigma, mean eps, streamer cubes, r0 stored?) of a run file's Snapshot.

    Snapshots store each bond's rest length r0 ("rest") since issue 20; older ones only its
    length and tension, from which only r0 plus the dashpot's extension (length - tension / k)
    follows: then the strain is the spring's alone, and the last value says so.
    """
    eb, ec = snap.extra_bonds, snap.extra_cells
    has_rest = "rest" in eb
    rest = eb["rest"] if has_rest else eb["length"] - eb["tension"] / k
    return (*state_stress_strain(snap.positions, snap.states, ec["connected"] > 0, snap.bond_index,
                                 rest, ec["force"][:, 0], x0, box), has_rest)

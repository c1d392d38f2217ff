"""Cells and Maxwell bonds: state arrays and the pure functions of §2.3 (eqs 2.8-2.10).

Units: lengths a, time a/U, force mu a U; k* = k/(mu U), c* = c/(mu a).

A bond joins two cells by a spring k in series with a dashpot c. With r the centre
distance, L0 the distance at formation and x2 the dashpot extension (0 at formation),
the spring extension is r - L0 - x2, so

    f = k (r - L0 - x2)          (tension, > 0 pulls the two cells together)
    dx2/dt = f / c               (eq. 2.9: k dX1 = c dX2/dt).

Cells sit in a box periodic in y and z (and in x for the flow only): bond vectors use the
minimum image in y and z; x is not wrapped because cells enter at x = 0 and leave at
x >= Lx (docs/dynamics.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import math

import numpy as np
from numba import njit, prange

from pbem.cells.periodic import separation, separation_yz
from pbem.numba_cache import drop_stale  # noqa: E402

drop_stale(__file__, "periodic.py")  # bond_terms_along compiles periodic.separation_yz into this cache

FREE, BONDED, WALL = 0, 1, 2
STATE_NAMES = ("free", "bonded", "wall")


@dataclass
class CellSet:
    """All cells of a run; rows ordered by id (ids only grow, so they stay sorted)."""

    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))        # (n,)
    pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))             # (n, 3), a
    state: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))       # (n,)
    next_id: int = 0

    @property
    def n(self) -> int:
        return len(self.ids)

    def add(self, pos: np.ndarray, state: int | np.ndarray) -> np.ndarray:
        """Append cells at pos (k, 3) with state(s); return their new ids (k,)."""
        pos = np.asarray(pos, float).reshape(-1, 3)
        k = len(pos)
        new = np.arange(self.next_id, self.next_id + k, dtype=np.int64)
        self.next_id += k
        self.ids = np.concatenate([self.ids, new])
        self.pos = np.concatenate([self.pos, pos])
        self.state = np.concatenate([self.state, np.broadcast_to(np.asarray(state, np.int8), (k,))])
        return new

    def keep(self, mask: np.ndarray) -> None:
        """Drop the rows where mask (n,) is False."""
        self.ids, self.pos, self.state = self.ids[mask], self.pos[mask], self.state[mask]

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """Return the rows of ids (any shape); every id must be present."""
        return np.searchsorted(self.ids, ids)


@dataclass
class BondSet:
    """Maxwell bonds between pairs of cell ids (i < j)."""

    pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))  # (m, 2) ids
    rest: np.ndarray = field(default_factory=lambda: np.zeros(0))                  # (m,) L0, a
    damper: np.ndarray = field(default_factory=lambda: np.zeros(0))                # (m,) x2, a

    @property
    def m(self) -> int:
        return len(self.pairs)

    def keep(self, mask: np.ndarray) -> None:
        """Drop the bonds where mask (m,) is False."""
        self.pairs, self.rest, self.damper = self.pairs[mask], self.rest[mask], self.damper[mask]

    def add(self, pairs: np.ndarray, rest: np.ndarray) -> None:
        """Append bonds (k, 2) ids with natural lengths rest (k,) and zero dashpot extension."""
        self.pairs = np.concatenate([self.pairs, np.asarray(pairs, np.int64).reshape(-1, 2)])
        self.rest = np.concatenate([self.rest, np.asarray(rest, float)])
        self.damper = np.concatenate([self.damper, np.zeros(len(rest))])


def bond_geometry(pos: np.ndarray, rows: np.ndarray, box) -> tuple[np.ndarray, np.ndarray]:
    """Return (d (m, 3) from cell i to cell j, r (m,)) for bond rows (m, 2) of pos (n, 3)."""
    d = separation(pos[rows[:, 0]], pos[rows[:, 1]], box)
    return d, np.sqrt(np.einsum("ij,ij->i", d, d))


@njit(cache=True)
def tension(r, rest, damper, k):
    """Return the Maxwell tension f = k (r - L0 - x2), force units mu a U: scalars, or arrays (m,).

    The one definition of the spring: the numpy path calls it on arrays, the compiled bond
    kernels (bond_terms_along) on scalars; dashpot_rate is the other half of the law.
    """
    return k * (r - rest - damper)


@njit(cache=True)
def dashpot_rate(f, c):
    """Return the dashpot's rate dx2/dt = f / c (eq. 2.9), a per unit time: scalars, or arrays (m,).

    With tension, the whole bond law: the numpy path and the compiled sub-steps both call it.
    """
    return f / c


def net_forces(n: int, rows: np.ndarray, d: np.ndarray, r: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Return F (n, 3): sum over bonds of the tension along the bond (eq. 2.10)."""
    if len(f) == 0:
        return np.zeros((n, 3))
    # r > 0 always: a bond forms at r >= L0 > 0 only between distinct cells; guard anyway
    return bond_sums(n, rows, (f / np.maximum(r, 1e-300))[:, None] * d)


def bond_sums(n: int, rows: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Return F (n, 3): each bond's force t (m, 3) on its first cell, and -t on its second, summed."""
    F = np.zeros((n, 3))
    # bincount, not np.add.at: ~10x faster, and this runs twice per bond sub-step
    for c in range(3):
        F[:, c] = (np.bincount(rows[:, 0], weights=t[:, c], minlength=n)
                   - np.bincount(rows[:, 1], weights=t[:, c], minlength=n))
    return F


def bond_forces(pos: np.ndarray, rows: np.ndarray, rest: np.ndarray, damper: np.ndarray,
                k: float, box) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (net bond force F (n, 3), tension f (m,), length r (m,)) of bonds rows (m, 2) at pos (n, 3)."""
    d, r = bond_geometry(pos, rows, box)
    f = tension(r, rest, damper, k)
    return net_forces(len(pos), rows, d, r, f), f, r


def contact_tension(r, dist, k):
    """Return the steric contact's tension min(k (r - d_c), 0) (m,): a push apart closer than d_c.

    The spring law (tension) with rest length d_c that only pushes: [cells] contact = k,
    contact_distance = d_c (docs/dynamics.md, "Contact").
    """
    return np.minimum(tension(r, dist, 0.0, k), 0.0)


def contact_forces(pos: np.ndarray, rows: np.ndarray, dist: float, k: float, box) -> np.ndarray:
    """Return the net contact force (n, 3) of the cell row pairs rows (p, 2) at pos (n, 3)."""
    d, r = bond_geometry(pos, rows, box)
    return net_forces(len(pos), rows, d, r, contact_tension(r, dist, k))


def cell_tree(pos: np.ndarray, reach: float, box):
    """Return (cKDTree of pos (n, 3) with y, z periodic, its coordinates (n, 3)) for searches up to reach."""
    from scipy.spatial import cKDTree

    if box is None:
        return cKDTree(pos), pos
    # x is not periodic for cells: a period far beyond any separation disables its wrap
    lx = 4.0 * (box[0] + np.ptp(pos[:, 0]) + reach)
    q = np.column_stack([np.mod(pos[:, 0] - pos[:, 0].min(), lx),
                         np.mod(pos[:, 1], box[1]), np.mod(pos[:, 2], box[2])])
    # cKDTree needs coordinates strictly below the period
    q[:, 1] = np.where(q[:, 1] >= box[1], 0.0, q[:, 1])
    q[:, 2] = np.where(q[:, 2] >= box[2], 0.0, q[:, 2])
    return cKDTree(q, boxsize=[lx, box[1], box[2]]), q


def candidate_pairs(pos: np.ndarray, r_max: float, box) -> np.ndarray:
    """Return all row pairs (p, 2), p[:, 0] < p[:, 1], closer than r_max (y, z periodic)."""
    if len(pos) < 2:
        return np.zeros((0, 2), np.int64)
    tree, _ = cell_tree(pos, r_max, box)
    p = tree.query_pairs(r_max, output_type="ndarray").astype(np.int64)
    if len(p) == 0:
        return np.zeros((0, 2), np.int64)
    p.sort(axis=1)
    return p[np.lexsort((p[:, 1], p[:, 0]))]  # deterministic order


def may_bond(si: np.ndarray, sj: np.ndarray, pairs: str = "eps",
             ci: np.ndarray | None = None, cj: np.ndarray | None = None) -> np.ndarray:
    """Return which pairs of states (k,), (k,) may form a bond under [adhesion] pairs.

    "eps": at least one of the two is wall-adherent or bonded (they produce EPS), so two
    bonded cells that come close bond too; "free-eps": one is free and the other produces
    EPS, so a cell bonds only when it is captured; "wall-path": at least one of the two is
    joined to a wall (ci, cj (k,): wall cells and the cells with a bond path to one,
    recruiters), so a piece that broke off no longer recruits. Wall-wall pairs never bond
    (both fixed).
    """
    if pairs == "free-eps":
        return (si == FREE) != (sj == FREE)
    if pairs == "wall-path":
        return (ci | cj) & ~((si == WALL) & (sj == WALL))
    return ((si != FREE) | (sj != FREE)) & ~((si == WALL) & (sj == WALL))


def recruiters(cells: CellSet, bonds: BondSet, pairs: str = "wall-path") -> np.ndarray:
    """Return may_bond's mask (n,) of the cells joined to a wall (wall cells and wall_connected
    ones) under "wall-path"; all False under the other rules, which do not read it."""
    if pairs != "wall-path":
        return np.zeros(cells.n, bool)
    return (cells.state == WALL) | wall_connected(cells, bonds)


def pair_keys(ids: np.ndarray, next_id: int) -> np.ndarray:
    """Return one int64 key (k,) per id pair (k, 2), distinct for ids up to next_id."""
    n = np.int64(next_id + 1)
    return ids[:, 0] * n + ids[:, 1]


def drop_pairs(ids: np.ndarray, other: np.ndarray, next_id: int) -> np.ndarray:
    """Return the rows of the id pairs ids (k, 2) that are not in other (m, 2), order kept."""
    if len(ids) == 0 or len(other) == 0:
        return ids
    return ids[~np.isin(pair_keys(ids, next_id), pair_keys(other, next_id))]


def new_bonds(cells: CellSet, bonds: BondSet, r_ad: float, box,
              pairs: str = "eps", disp: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return (ids (k, 2), rest (k,)) of the bonds that form now (§2.3): pairs within r_ad
    that are not bonded yet and may bond (may_bond).

    disp: each cell's displacement (n, 3) over the step just taken (time.swept_bonds). Then a
    pair whose straight paths over the step came within r_ad bonds too (swept_pairs). The
    rest length is the distance now for every new bond, so that a bond forms unstressed:
    rest r_ad for a pair that crossed within the step would be the continuous law's, but
    its kick at the next step doubles the sub-steps of a streamer run (docs/journal.md).
    """
    p = candidate_pairs(cells.pos, r_ad, box)
    if disp is not None:
        # under every rule of may_bond a pair that bonds has an end that is not free
        p = np.unique(np.concatenate([p, swept_pairs(cells.pos, disp, r_ad, box,
                                                     among=cells.state != FREE)]), axis=0)
    if len(p) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    c = recruiters(cells, bonds, pairs)
    p = p[may_bond(cells.state[p[:, 0]], cells.state[p[:, 1]], pairs, c[p[:, 0]], c[p[:, 1]])]
    ids = cells.ids[p]  # rows are id-sorted, so ids[:, 0] < ids[:, 1]
    if bonds.m and len(ids):
        new = ~np.isin(pair_keys(ids, cells.next_id), pair_keys(bonds.pairs, cells.next_id))
        ids, p = ids[new], p[new]
    _, r = bond_geometry(cells.pos, p, box)
    return ids, r


def closest_approach(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """Return the least length (k,) of d0 + s (d1 - d0) over s in [0, 1], for vectors d0, d1 (k, 3)."""
    e = d1 - d0
    ee = np.einsum("ij,ij->i", e, e)
    s = np.clip(-np.einsum("ij,ij->i", d0, e) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
    c = d0 + s[:, None] * e
    return np.sqrt(np.einsum("ij,ij->i", c, c))


def swept_pairs(pos: np.ndarray, disp: np.ndarray, r_ad: float, box,
                slow: float = 0.25, among: np.ndarray | None = None) -> np.ndarray:
    """Return the row pairs (p, 2) beyond r_ad now whose straight paths over the step came within it.

    pos (n, 3) are the step's end positions and disp (n, 3) each cell's displacement over it,
    so a pair's separation went linearly from d1 - (disp_j - disp_i) to d1. The candidates
    are found about the paths' midpoints m: a pair's least distance is at least |m_j - m_i|
    - (h_i + h_j), h the half displacements; cells with h <= slow (a) among themselves within
    r_ad + 2 slow, each faster cell against all within r_ad + h_i + max h. among (n,) bool:
    only the pairs with at least one end in it are wanted (others may be returned too); the
    second search then starts from those cells when they are fewer than the fast ones.
    """
    n = len(pos)
    if n < 2:
        return np.zeros((0, 2), np.int64)
    h = 0.5 * np.sqrt(np.einsum("ij,ij->i", disp, disp))
    mid = pos - 0.5 * disp
    p = [candidate_pairs(mid, r_ad + 2.0 * slow, box)]
    seek = np.flatnonzero(h > slow)  # the cells the second search starts from: the fast ones
    if among is not None and len(seek) and among.sum() < len(seek):
        # or those in among: a wanted pair with a fast end has an end there, within
        # r_ad + h_i + max h of the other
        seek = np.flatnonzero(among)
    if len(seek):
        tree, q = cell_tree(mid, r_ad + 4.0 * float(h.max()), box)
        hits = tree.query_ball_point(q[seek], r_ad + h[seek] + float(h.max()))
        i = np.repeat(seek, [len(x) for x in hits])
        j = np.concatenate([np.asarray(x, np.int64) for x in hits]) if len(i) else np.zeros(0, np.int64)
        f = np.column_stack([np.minimum(i, j), np.maximum(i, j)])
        p.append(f[f[:, 0] != f[:, 1]])
    p = np.unique(np.concatenate(p).astype(np.int64), axis=0)
    if len(p) == 0:
        return np.zeros((0, 2), np.int64)
    d1, r1 = bond_geometry(pos, p, box)
    d0 = d1 - (disp[p[:, 1]] - disp[p[:, 0]])
    return p[(r1 > r_ad) & (closest_approach(d0, d1) < r_ad)]


def update_states(cells: CellSet, bonds: BondSet) -> None:
    """Make free cells with a bond bonded, and bonded cells without one free (wall stays wall)."""
    has = np.zeros(cells.n, bool)
    if bonds.m:
        has[cells.rows(bonds.pairs.reshape(-1))] = True
    mobile = cells.state != WALL
    cells.state[mobile & has] = BONDED
    cells.state[mobile & ~has] = FREE


def wall_connected(cells: CellSet, bonds: BondSet) -> np.ndarray:
    """Return a mask (n,) of the non-wall cells joined to a wall cell through bonds."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = cells.n
    out = np.zeros(n, bool)
    if n == 0 or bonds.m == 0:
        return out
    rows = cells.rows(bonds.pairs)
    g = coo_matrix((np.ones(len(rows)), (rows[:, 0], rows[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    wall_labels = np.unique(lab[cells.state == WALL])
    out = np.isin(lab, wall_labels) & (cells.state != WALL)
    return out


# ---------------------------------------------------------------------------- compiled bonds
def incidence(rows: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (ptr (n+1,), ends (2m,)): cell i's bond ends are ends[ptr[i]:ptr[i+1]], in bond order.

    An end e is bond e // 2, cell i being its first cell when e is even.
    """
    flat = np.ascontiguousarray(rows, np.int64).reshape(-1)
    ends = np.argsort(flat, kind="stable").astype(np.int64)
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(flat, minlength=n), out=ptr[1:])
    return ptr, ends


@njit(cache=True, inline="always")
def _bond_term(dx, dy, dz, e0, e1, e2, rest, s, k):
    """Return (tension f, its force on the bond's first cell (3 scalars)) of a bond from that cell
    to the other, d = (dx, dy, dz): along d at |d|, or, given a unit vector e != 0, along e at the
    length d . e (linear in d: no transverse stiffness)."""
    if e0 == 0.0 and e1 == 0.0 and e2 == 0.0:
        r = math.sqrt(dx * dx + dy * dy + dz * dz)
        fb = tension(r, rest, s, k)
        t = fb / max(r, 1e-300)
        return fb, t * dx, t * dy, t * dz
    fb = tension(dx * e0 + dy * e1 + dz * e2, rest, s, k)
    return fb, fb * e0, fb * e1, fb * e2


@njit(cache=True, parallel=True)
def bond_terms_along(x, s, rows, rest, k, Ly, Lz, E0, T, f):
    """Fill f (m,) with the tensions and T (m, 3) with each bond's force on its first cell; a bond
    with a unit vector E0[b] (m, 3) acts along it at the length d . E0[b] (time.compression_explicit's
    local part), one with E0[b] = 0 along d at |d|."""
    for b in prange(rows.shape[0]):
        dx, dy, dz = separation_yz(x, rows[b, 0], rows[b, 1], Ly, Lz)
        f[b], T[b, 0], T[b, 1], T[b, 2] = _bond_term(dx, dy, dz, E0[b, 0], E0[b, 1], E0[b, 2],
                                                     rest[b], s[b], k)


@njit(cache=True, inline="always")
def gather(T, ptr, ends, i, F):
    """Set F[i] to the net bond force on cell i: its bonds' terms in bond order (as a serial sum)."""
    F[i, 0] = F[i, 1] = F[i, 2] = 0.0
    for e in ends[ptr[i]:ptr[i + 1]]:
        b = e >> 1
        if e & 1:
            F[i, 0] -= T[b, 0]
            F[i, 1] -= T[b, 1]
            F[i, 2] -= T[b, 2]
        else:
            F[i, 0] += T[b, 0]
            F[i, 1] += T[b, 1]
            F[i, 2] += T[b, 2]

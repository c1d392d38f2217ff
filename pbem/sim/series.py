"""What a run records: the series row (Fig. 3: l_st, N, counts) and a snapshot's extra fields."""

from __future__ import annotations

import numpy as np

from pbem.cells import model as C
from pbem.cells.state import RunState
from pbem.output.metrics import reference_face


def series_row(st: RunState, dyn) -> dict:
    """Return the series row of run.h5 at the state's step; dyn: the run's cells.dynamics.Dynamics.

    l_st is measured from the bodies' downstream face (from the wall cells' largest x
    without bodies) to the farthest wall-connected cell; n_strands, streamer_length_2nd and
    n_adherent_longest describe the wall-connected strands (strands).
    """
    cells = st.cells
    conn = np.isin(cells.ids, st.connected)
    face = reference_face(dyn.bodies.x_face, cells.pos, cells.state, C.WALL)
    lst = float(max(0.0, cells.pos[conn, 0].max() - face)) if conn.any() else 0.0
    ls, ns = strands(cells.ids, cells.pos, cells.state, st.bonds.pairs, conn, face)
    it = dyn.integrator
    return {"t": dyn.scene.time.at(st.step), "streamer_length": lst,
            "n_adherent": int(conn.sum()),
            # the wall-connected strands: how many, the second-longest's l_st (0 without one),
            # the cells of the longest (the one that sets l_st)
            "n_strands": len(ls), "streamer_length_2nd": float(ls[1]) if len(ls) > 1 else 0.0,
            "n_adherent_longest": int(ns[0]) if len(ns) else 0,
            "n_cells": cells.n, "n_bonds": st.bonds.m,
            "n_detachments": st.n_detachments, "n_shed": st.n_shed,
            "n_wall": int((cells.state == C.WALL).sum()),
            "n_bonded": int((cells.state == C.BONDED).sum()), "n_left": st.n_left,
            "max_speed": it.last_max_speed, "substeps": it.last_substeps,
            # Appendix A.2 (output.rheology): means over the streamer cubes downstream of face,
            # both readings of the strain and of its rate (output.rheology.COLUMNS)
            **rheology_row(st, dyn.scene, face, it.velocity_of(cells.ids))}


def strands(ids: np.ndarray, pos: np.ndarray, state: np.ndarray, pairs: np.ndarray,
            conn: np.ndarray, face: float) -> tuple[np.ndarray, np.ndarray]:
    """Return (l_st (s,) a, cells (s,)) of each wall-connected strand, longest first (ties: more cells first).

    ids (n,), pos (n, 3), state (n,), pairs (m, 2) ids, conn (n,) mask of the wall-connected
    non-wall cells. A strand is a connected piece of the bond graph (wall cells included) with
    at least one wall-connected cell; its l_st is max(0, its cells' largest x - face), its cells
    are its non-wall cells.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(ids)
    conn = np.asarray(conn, bool)
    if not conn.any():
        return np.zeros(0), np.zeros(0, np.int64)
    order = np.argsort(ids, kind="stable")
    r = order[np.searchsorted(ids[order], np.asarray(pairs, np.int64).reshape(-1, 2))]
    g = coo_matrix((np.ones(len(r)), (r[:, 0], r[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    labs, inv = np.unique(lab[conn], return_inverse=True)
    x = np.full(len(labs), -np.inf)
    np.maximum.at(x, inv, np.asarray(pos, float)[conn, 0])
    cells = np.bincount(inv, minlength=len(labs))
    length = np.maximum(0.0, x - face)
    k = np.lexsort((-cells, -length))
    return length[k], cells[k]


def rheology_row(st: RunState, scene, face: float, velocity: np.ndarray) -> dict:
    """Return the state's rheology columns (output.rheology.COLUMNS: mean sigma in mu U / a, the
    bond's and the spring's mean strain, the velocity and the dashpot strain rates in U / a,
    streamer cubes) with the cells' velocities (n, 3)."""
    from pbem.output.rheology import state_rheology

    cells, bonds = st.cells, st.bonds
    rows = cells.rows(bonds.pairs)
    ad = scene.adhesion
    # the tensions from the bond law itself (cells.model.tension), as the dynamics has them
    F, f, _ = C.bond_forces(cells.pos, rows, bonds.rest, bonds.damper, ad.k, scene.box)
    conn = np.isin(cells.ids, st.connected)
    return state_rheology(cells.pos, cells.state, conn, rows, bonds.rest, f, F[:, 0], ad.k, ad.c,
                          face, scene.box, velocity=velocity)


def snapshot_fields(st: RunState, ad, box, velocity: np.ndarray) -> tuple[dict, dict]:
    """Return per-cell (force (n, 3), connected (n,), velocity (n, 3): the mean over the last step,
    0 for a cell that entered after it) and per-bond (tension, length, rest length r0 at
    formation, dashpot extension (m,)) fields."""
    cells, bonds = st.cells, st.bonds
    rows = cells.rows(bonds.pairs)
    F, f, r = C.bond_forces(cells.pos, rows, bonds.rest, bonds.damper, ad.k, box)
    conn = np.isin(cells.ids, st.connected).astype(np.int8)
    return ({"force": F, "connected": conn, "velocity": velocity},
            {"tension": f, "length": r, "rest": bonds.rest, "dashpot": bonds.damper})


def crowding(st: RunState, radius: float, box) -> tuple[int, float]:
    """Return (most bonds on a non-wall cell, closest centre distance of two cells within 2 radius, else inf)."""
    cells = st.cells
    q = 0
    if st.bonds.m:
        cnt = np.bincount(cells.rows(st.bonds.pairs).reshape(-1), minlength=cells.n)
        cnt[cells.state == C.WALL] = 0
        q = int(cnt.max())
    p = C.candidate_pairs(cells.pos, 2.0 * radius, box)
    d = C.bond_geometry(cells.pos, p, box)[1] if len(p) else np.zeros(0)
    return q, float(d.min()) if len(d) else float("inf")


class Extremes:
    """The largest cell speed over every step, and at output rows the most bonds on a cell and the
    closest pair of cells, with their times (summary.json: dynamics.extremes)."""

    def __init__(self):
        self.v, self.t_v = 0.0, None
        self.q, self.t_q = 0, None
        self.d, self.t_d = float("inf"), None

    def step(self, t: float, v: float) -> None:
        if v > self.v:
            self.v, self.t_v = v, t

    def row(self, t: float, st: RunState, radius: float, box) -> None:
        q, d = crowding(st, radius, box)
        if q > self.q:
            self.q, self.t_q = q, t
        if d < self.d:
            self.d, self.t_d = d, t

    def summary(self) -> dict:
        return {"max_speed": self.v, "max_speed_t": self.t_v, "max_bonds_on_cell": self.q,
                "max_bonds_t": self.t_q,
                "min_pair_distance": self.d if np.isfinite(self.d) else None,
                "min_pair_t": self.t_d}


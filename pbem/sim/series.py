"""What a run records: the series row (Fig. 3: l_st, N, counts) and a snapshot's extra fields."""

from __future__ import annotations

import numpy as np

from pbem.cells import model as C
from pbem.cells.state import RunState
from pbem.output.metrics import reference_face


def series_row(st: RunState, dyn) -> dict:
    """Return the series row of run.h5 at the state's step; dyn: the run's cells.dynamics.Dynamics.

    l_st is measured from the bodies' downstream face (from the wall cells' largest x
    without bodies) to the farthest wall-connected cell.
    """
    cells = st.cells
    conn = np.isin(cells.ids, st.connected)
    face = reference_face(dyn.bodies.x_face, cells.pos, cells.state, C.WALL)
    lst = float(max(0.0, cells.pos[conn, 0].max() - face)) if conn.any() else 0.0
    it = dyn.integrator
    sig, eps, cubes, rate = rheology_row(st, dyn.scene, face, it.velocity_of(cells.ids))
    return {"t": dyn.scene.time.at(st.step), "streamer_length": lst,
            "n_adherent": int(conn.sum()), "n_cells": cells.n, "n_bonds": st.bonds.m,
            "n_detachments": st.n_detachments, "n_shed": st.n_shed,
            "n_wall": int((cells.state == C.WALL).sum()),
            "n_bonded": int((cells.state == C.BONDED).sum()), "n_left": st.n_left,
            "max_speed": it.last_max_speed, "substeps": it.last_substeps,
            # Appendix A.2 (output.rheology): means over the streamer cubes downstream of face
            "stress": sig, "strain": eps, "strain_rate": rate, "streamer_cubes": cubes}


def rheology_row(st: RunState, scene, face: float, velocity: np.ndarray) -> tuple:
    """Return (mean sigma (mu U / a), mean eps, streamer cubes, mean strain rate) of the state
    with the cells' velocities (n, 3) (output.rheology)."""
    from pbem.output.rheology import state_stress_strain

    cells, bonds = st.cells, st.bonds
    rows = cells.rows(bonds.pairs)
    F, _, _ = C.bond_forces(cells.pos, rows, bonds.rest, bonds.damper, scene.adhesion.k, scene.box)
    conn = np.isin(cells.ids, st.connected)
    return state_stress_strain(cells.pos, cells.state, conn, rows, bonds.rest, F[:, 0], face,
                               scene.box, velocity=velocity)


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


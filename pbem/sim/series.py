"""What a run records: the series row (Fig. 3: l_st, N, counts) and a snapshot's extra fields."""

from __future__ import annotations

import numpy as np

from pbem.cells import model as C
from pbem.cells.state import RunState


def series_row(st: RunState, dyn) -> dict:
    """Return the series row of run.h5 at the state's step; dyn: the run's cells.dynamics.Dynamics.

    l_st is measured from the bodies' downstream face (from the wall cells' largest x
    without bodies) to the farthest wall-connected cell.
    """
    cells = st.cells
    conn = np.isin(cells.ids, st.connected)
    face = dyn.bodies.x_face
    if face is None:
        wall = cells.state == C.WALL
        face = float(cells.pos[wall, 0].max()) if wall.any() else 0.0
    lst = float(max(0.0, cells.pos[conn, 0].max() - face)) if conn.any() else 0.0
    it = dyn.integrator
    return {"t": dyn.scene.time.at(st.step), "streamer_length": lst,
            "n_adherent": int(conn.sum()), "n_cells": cells.n, "n_bonds": st.bonds.m,
            "n_detachments": st.n_detachments, "n_shed": st.n_shed,
            "n_wall": int((cells.state == C.WALL).sum()),
            "n_bonded": int((cells.state == C.BONDED).sum()), "n_left": st.n_left,
            "max_speed": it.last_max_speed, "substeps": it.last_substeps}


def snapshot_fields(st: RunState, ad, box) -> tuple[dict, dict]:
    """Return per-cell (force (n, 3), connected (n,)) and per-bond (tension, length (m,)) fields."""
    cells, bonds = st.cells, st.bonds
    rows = cells.rows(bonds.pairs)
    F, f, r = C.bond_forces(cells.pos, rows, bonds.rest, bonds.damper, ad.k, box)
    conn = np.isin(cells.ids, st.connected).astype(np.int8)
    return {"force": F, "connected": conn}, {"tension": f, "length": r}

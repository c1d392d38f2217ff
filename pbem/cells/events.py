"""What happens to the cells between steps (and at located instants within one).

Bonds break beyond r_det and form within r_ad (§2.3), cells are kept out of the bodies,
wrap in y and z, leave through x = Lx and enter at x = 0 at the influx rate; in the
Appendix A.1 pre-run free cells stick to the walls instead of bonding. The wall-connected
set (for l_st, N and the shed count) is updated last, and the cells that lost their wall
connection in the step are recorded as break-offs (break_offs).
"""

from __future__ import annotations

import time
from collections import defaultdict

import numpy as np

from pbem.cells import model as C
from pbem.cells.state import RunState
from pbem.cells.walls import CellBodies, push_out, push_out_mesh
from pbem.scene import Scene


def bond_events(st: RunState, brk: np.ndarray, form: np.ndarray, ad, box) -> tuple[int, int]:
    """Break the bonds brk (m,) and all beyond r_det; form the pairs form (k, 2) ids and all within r_ad.

    Return (broken, formed). Used at the located instant of a bond event within a step
    (time.locate_events).
    """
    cells, bonds = st.cells, st.bonds
    broken = formed = 0
    if bonds.m:
        _, r = C.bond_geometry(cells.pos, cells.rows(bonds.pairs), box)
        gone = brk | (r > ad.r_det)
        bonds.keep(~gone)
        st.n_detachments += int(gone.sum())
        broken = int(gone.sum())
    C.update_states(cells, bonds)
    pairs, rest = C.new_bonds(cells, bonds, ad.r_ad, box, ad.pairs)
    if len(form):  # the located pairs, a rounding away from r_ad; still allowed to bond
        extra = C.drop_pairs(C.drop_pairs(form, pairs, cells.next_id), bonds.pairs,
                             cells.next_id)
        ri, rj = cells.rows(extra[:, 0]), cells.rows(extra[:, 1])
        c = C.recruiters(cells, bonds, ad.pairs)
        extra = extra[C.may_bond(cells.state[ri], cells.state[rj], ad.pairs, c[ri], c[rj])]
        if len(extra):
            _, r = C.bond_geometry(cells.pos, cells.rows(extra), box)
            pairs, rest = np.concatenate([pairs, extra]), np.concatenate([rest, r])
    if len(pairs):
        bonds.add(pairs, rest)
        formed = len(pairs)
    C.update_states(cells, bonds)
    return broken, formed


def break_offs(t: float, was_connected: np.ndarray, now_connected: np.ndarray, ids: np.ndarray,
               pos: np.ndarray, pairs: np.ndarray) -> list[dict]:
    """Return the pieces that lost their wall connection at time t: [{t, cells, bonds, x_min, x_max (a)}].

    was_connected (k,), now_connected (k',): ids of the wall-connected cells before and after
    the step's events; ids (n,), pos (n, 3) a, pairs (m, 2) ids: the cells and bonds after them.
    The lost cells still in the box are split into pieces by the bonds among themselves
    (connected components); a piece's bonds are those with both cells in it. Cells that left
    the box are not lost. Pieces are ordered by their smallest id.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    lost = np.setdiff1d(np.asarray(was_connected, np.int64), np.asarray(now_connected, np.int64))
    lost = lost[np.isin(lost, ids)]
    if len(lost) == 0:
        return []
    n = len(lost)  # lost is sorted: a lost cell's index in it is its node
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    inner = pairs[np.isin(pairs, lost).all(axis=1)]
    e = np.searchsorted(lost, inner)
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    k, lab = connected_components(g, directed=False)  # labels in order of first node
    order = np.argsort(ids, kind="stable")
    x = np.asarray(pos, float)[order[np.searchsorted(ids[order], lost)], 0]
    cells = np.bincount(lab, minlength=k)
    bonds = np.bincount(lab[e[:, 0]], minlength=k) if len(e) else np.zeros(k, np.int64)
    x_min = np.full(k, np.inf)
    x_max = np.full(k, -np.inf)
    np.minimum.at(x_min, lab, x)
    np.maximum.at(x_max, lab, x)
    return [{"t": float(t), "cells": int(cells[j]), "bonds": int(bonds[j]),
             "x_min": float(x_min[j]), "x_max": float(x_max[j])} for j in range(k)]


class Events:
    """The between-step events of a run (or of the Appendix A.1 pre-run, wall_adhesion=True)."""

    def __init__(self, scene: Scene, bodies: CellBodies, wall_adhesion: bool = False):
        self.scene = scene
        self.bodies = bodies
        self.box = scene.box
        self.ad = scene.adhesion
        self.radius = scene.cells.radius
        self.wall_adhesion = wall_adhesion
        self.timers: dict[str, float] = defaultdict(float)
        self.first_upstream = None  # (id, position) of the first cell that left through x = 0

    def apply(self, st: RunState, located: dict | None = None, disp: np.ndarray | None = None) -> dict:
        """Apply the between-step events at the state's time; return their counts.

        located: the counts of the bond events already applied within the step (Integrator.take_pending);
        disp: each cell's displacement (n, 3) over the step (time.swept_bonds: bonds also form
        for pairs whose paths came within r_ad, model.new_bonds).
        """
        t0 = time.perf_counter()
        cells, bonds, box = st.cells, st.bonds, self.box
        analytic, meshed = self.bodies.analytic, self.bodies.meshed
        ev = {"pushed": 0, "left": 0, "entered": 0, "stuck": 0, "broken": 0, "formed": 0,
              **(located or {})}
        mob = cells.state != C.WALL
        if analytic and mob.any():
            p, k = push_out(analytic, cells.pos[mob], box, self.radius)
            if disp is not None:
                disp[mob] += p - cells.pos[mob]
            cells.pos[mob] = p
            ev["pushed"] = k
            st.n_pushed += k
        if meshed is not None and mob.any():
            p, k = push_out_mesh(meshed, cells.pos[mob], box, self.radius)
            if disp is not None:
                disp[mob] += p - cells.pos[mob]
            cells.pos[mob] = p
            ev["pushed"] += k
            st.n_pushed += k
        if box is not None:
            for a in (1, 2):
                cells.pos[:, a] = np.mod(cells.pos[:, a], box[a])
            # a cell leaves the box through the outlet x = Lx, or back through the inlet x = 0
            # (thrown upstream by a cluster's flow; nothing upstream of the inlet is modelled)
            up = (cells.pos[:, 0] < 0.0) & (cells.state != C.WALL)
            gone = ((cells.pos[:, 0] >= box[0]) & (cells.state != C.WALL)) | up
            ev["upstream"] = int(up.sum())
            if up.any() and self.first_upstream is None:
                i = int(np.flatnonzero(up)[0])
                self.first_upstream = (int(cells.ids[i]), cells.pos[i].tolist())
            if gone.any():
                gone_ids = cells.ids[gone]
                cells.keep(~gone)
                if disp is not None:
                    disp = disp[~gone]
                if bonds.m:
                    bonds.keep(~np.isin(bonds.pairs, gone_ids).any(axis=1))
                ev["left"] = int(gone.sum())
                st.n_left += ev["left"]
        if self.wall_adhesion:
            ev["stuck"] = self.capture(cells, np.flatnonzero(cells.state == C.FREE))
        else:
            if bonds.m:
                _, r = C.bond_geometry(cells.pos, cells.rows(bonds.pairs), box)
                keep = r <= self.ad.r_det
                k = int((~keep).sum())  # the located ones are counted already (bond_events)
                ev["broken"] += k
                st.n_detachments += k
                bonds.keep(keep)
            C.update_states(cells, bonds)
            if self.ad.wall_capture:
                ev["captured"] = self.capture(cells, np.flatnonzero(cells.state != C.WALL))
            pairs, rest = C.new_bonds(cells, bonds, self.ad.r_ad, box, self.ad.pairs, disp)
            if len(pairs):
                bonds.add(pairs, rest)
                ev["formed"] += len(pairs)
            C.update_states(cells, bonds)
        ev["entered"] = self.influx(st)
        conn = C.wall_connected(cells, bonds)
        now = cells.ids[conn]
        was = st.connected
        if ev.get("captured"):  # a cell that became a wall cell is at the wall, not shed from it
            was = was[~np.isin(was, cells.ids[cells.state == C.WALL])]
        lost = np.setdiff1d(was, now, assume_unique=True)
        # a cell that left through the outlet while connected was not shed from the wall
        st.n_shed += int(np.isin(lost, cells.ids).sum())
        ev["breakoffs"] = (break_offs(self.scene.time.at(st.step), was, now, cells.ids,
                                      cells.pos, bonds.pairs) if len(lost) else [])
        st.connected = now
        self.timers["bonds_s"] += time.perf_counter() - t0
        return ev

    def capture(self, cells: C.CellSet, rows: np.ndarray) -> int:
        """Make the cells rows (k,) within r_ad_wall of a body wall cells; return how many.

        The A.1 pre-run's free cells, and with adhesion.wall_capture (Fig. 8a) every mobile
        cell during the run; a captured cell's bonds stay: it now holds them at the wall.
        """
        if not len(rows) or not self.bodies.any:
            return 0
        stick = rows[self.bodies.distance(cells.pos[rows], self.ad.r_ad_wall) <= self.ad.r_ad_wall]
        cells.state[stick] = C.WALL
        return len(stick)

    def influx(self, st: RunState) -> int:
        """Add the cells due by the state's time at x = 0, uniform in (y, z) outside bodies."""
        rate = self.scene.cells.influx_rate
        if rate <= 0 or self.box is None:
            return 0
        t = self.scene.time.at(st.step)
        k = 0
        while st.n_entered / rate <= t * (1 + 1e-12) + 1e-12:
            p = self._inlet_point(st.rng)
            st.cells.add(p[None, :], C.FREE)
            st.n_entered += 1
            k += 1
        return k

    def _inlet_point(self, rng: np.random.Generator) -> np.ndarray:
        box = self.box
        for _ in range(10000):
            y, z = rng.random(2) * np.array(box[1:])
            p = np.array([0.0, y, z])
            if self.bodies.distance(p[None, :], self.radius)[0] >= self.radius:
                return p
        raise RuntimeError("no room at the inlet x = 0: the bodies cover it")

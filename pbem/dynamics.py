"""Coupled cell-flow dynamics: the velocity of eq. 2.12 and second-order Runge-Kutta steps.

Per stage (docs/dynamics.md):
1. bond tensions and net forces F^i from the stage positions and dashpot extensions;
2. if any cell carries force: the cells' Stokeslets at the wall nodes, v_cell, and one solve
   of eq. 2.11 with the LU factors of the core (only the right-hand side changes); the wall
   traction is f = f0 + f_c with f0 the base traction, solved once;
3. the velocity of every mobile cell: v_inf + wall term + F^i / (6 pi mu a) + the periodic
   Stokeslets of the force-carrying cells (their own periodic images included).
Positions and dashpot extensions advance together (Heun's RK2, or Euler for tests); bonds
form and break, cells enter and leave between steps, with the topology frozen in a step.
"""

from __future__ import annotations

import json
import math
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from . import cells as C
from .scene import Scene
from .errors import InputError
from .walls import (body_table, downstream_face, mesh_bodies, mesh_distance, nearest_body,
                    nearest_wall, push_out, push_out_cell, push_out_mesh)

from .numba_cache import drop_stale  # noqa: E402

drop_stale(__file__, "walls.py")  # _local_heun compiles walls.push_out_cell into this cache

INV8PI = 1.0 / (8.0 * math.pi)
MAX_LEVEL = 6  # adaptive rk2: sub-steps down to dt / 2^6
MAX_WAIT = 64  # adaptive rk2: the most sub-steps to wait before trying a larger one again
CLUSTER_MARGIN = 0.6  # cluster_gain: > 1/2, the stiff-limit stability bound
MAX_SPLITS = 16  # time.locate_events: the most bond events located per (sub-)step


class CoupledFlow:
    """Velocity of eq. 2.12 at target points for given cell forces (solves eq. 2.11 as needed).

    solver: api.WallSolver or None (no bodies); wallflow: evaluator of -(1/8pi) int G f dS at
    points (wallflow.WallFlow); sums: a callable (n_src, n_tgt) -> point-sum object with
    evaluate(src, F, tgt, self_index) = sum J^E F (pointsums), for the cells' Stokeslets at
    cells; node_sums: the same for their Stokeslets at the wall nodes (default sums).
    """

    def __init__(self, scene: Scene, solver=None, wallflow=None, sums=None, blobs=None,
                 node_sums=None):
        self.flow = np.asarray(scene.flow, float)
        self.solver = solver
        self.wallflow = wallflow
        self.sums = sums
        # the cells' Stokeslets at the wall nodes (right-hand side of eq. 2.11): part of the
        # walls' response to the cells, summed at its tolerance (quadrature.response_sum_tol)
        self.node_sums = node_sums if node_sums is not None else sums
        self.blobs = blobs  # blobs.BlobCoupling or None (point coupling with the walls)
        self.nodes = solver.mesh.nodes if solver is not None else None
        self.timers: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)

    def velocity(self, tgt: np.ndarray, src: np.ndarray, F: np.ndarray,
                 self_index: np.ndarray | None = None) -> np.ndarray:
        """Return the fluid velocity (P, 3) at tgt (P, 3) with point forces F (M, 3) at src (M, 3).

        self_index (P,): row of src that target p is (its own Stokeslet is left out, its
        periodic images kept), or -1. The self-mobility F/(6 pi a) is the caller's.
        """
        P, M = len(tgt), len(src)
        u = np.tile(self.flow, (P, 1))
        if self.solver is not None:
            f = self.solver.traction0
            if M:
                t0 = time.perf_counter()
                vn = self.node_sums(M, len(self.nodes)).evaluate(src, F, self.nodes)
                tb = time.perf_counter()
                if self.blobs is not None:
                    vn += self.blobs.at_nodes(src, F)
                t1 = time.perf_counter()
                fc = self.solver.solve(INV8PI * vn)
                f = f + fc
                t2 = time.perf_counter()
                self.timers["cell_wall_s"] += tb - t0
                self.timers["cell_wall_nodes_s"] += tb - t0
                self.timers["cell_wall_blob_s"] += t1 - tb
                self.timers["wall_solve_s"] += t2 - t1
                self.counts["solves"] += 1
            if P:
                t0 = time.perf_counter()
                # the base flow from its prepared grid; the response to the cells, if any, by
                # the (looser) response sum
                wf = self.wallflow
                u += wf.velocity_with_base(tgt, fc) if M else wf.velocity_base(tgt)
                t1 = time.perf_counter()
                if M and self.blobs is not None:
                    # the response to the cells, blob-averaged at the force-carrying targets
                    # (the symmetric pairing with at_nodes; tracers take the point value)
                    car = np.flatnonzero(self_index >= 0) if self_index is not None else np.arange(0)
                    if len(car):
                        u[car] -= INV8PI * self.blobs.at_cells(tgt[car], fc)
                t2 = time.perf_counter()
                self.timers["cell_wall_s"] += t1 - t0
                last = wf.last  # the wall flow's own split: local correction, base, response
                self.timers["cell_wall_local_s"] += last.get("local_s", 0.0)
                self.timers["cell_wall_far_s"] += last.get("point_sum_s", 0.0)
                self.timers["cell_wall_blob_s"] += t2 - t1
        if M and P:
            t0 = time.perf_counter()
            u += INV8PI * self.sums(M, P).evaluate(src, F, tgt, self_index)
            self.timers["cell_cell_s"] += time.perf_counter() - t0
        self.counts["stages"] += 1
        return u


@dataclass
class RunState:
    """Everything a step depends on (a checkpoint stores exactly this)."""

    step: int
    cells: C.CellSet
    bonds: C.BondSet
    rng: np.random.Generator
    n_entered: int = 0          # influx cells so far; the k-th enters at t = k / influx_rate
    n_detachments: int = 0      # bonds broken beyond r_det, cumulative
    n_shed: int = 0             # cells that lost their connection to the wall, cumulative
    n_left: int = 0             # cells that left through x = Lx, cumulative
    n_pushed: int = 0           # cell centres moved out of a body, cumulative
    connected: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # ids
    # adaptive rk2 (Dynamics.advance): the next sub-step is dt / 2^level; streak counts the
    # sub-steps in a row at this level with a small indicator, and at streak >= wait the
    # sub-step doubles; grown = 1 from then until a sub-step of the new size is taken
    level: int = 0
    streak: int = 0
    wait: int = 1
    grown: int = 0

    def arrays(self) -> tuple[dict, dict]:
        """Return (arrays, attrs) for a checkpoint."""
        arrays = {"ids": self.cells.ids, "pos": self.cells.pos, "state": self.cells.state,
                  "pairs": self.bonds.pairs, "rest": self.bonds.rest,
                  "damper": self.bonds.damper, "connected": self.connected}
        attrs = {"step": self.step, "next_id": self.cells.next_id, "n_entered": self.n_entered,
                 "n_detachments": self.n_detachments, "n_shed": self.n_shed,
                 "n_left": self.n_left, "n_pushed": self.n_pushed, "level": self.level,
                 "streak": self.streak, "wait": self.wait, "grown": self.grown,
                 "rng_state": json.dumps(self.rng.bit_generator.state)}
        return arrays, attrs

    @classmethod
    def from_arrays(cls, arrays: dict, attrs: dict) -> "RunState":
        """Rebuild a state written by arrays() (bit for bit)."""
        rng = np.random.default_rng()
        rng.bit_generator.state = json.loads(attrs["rng_state"])
        cells = C.CellSet(np.asarray(arrays["ids"], np.int64), np.asarray(arrays["pos"], float),
                          np.asarray(arrays["state"], np.int8), int(attrs["next_id"]))
        bonds = C.BondSet(np.asarray(arrays["pairs"], np.int64).reshape(-1, 2),
                          np.asarray(arrays["rest"], float), np.asarray(arrays["damper"], float))
        return cls(int(attrs["step"]), cells, bonds, rng, int(attrs["n_entered"]),
                   int(attrs["n_detachments"]), int(attrs["n_shed"]), int(attrs["n_left"]),
                   int(attrs["n_pushed"]), np.asarray(arrays["connected"], np.int64),
                   # checkpoints from before adaptive rk2 start it afresh
                   *(int(attrs.get(k, d)) for k, d in (("level", 0), ("streak", 0),
                                                        ("wait", 1), ("grown", 0))))


class Dynamics:
    """Bond forces, the coupled velocity and one time step of the cells (eqs 2.8-2.12)."""

    def __init__(self, scene: Scene, flow: CoupledFlow, wall_adhesion: bool = False,
                 dt: float | None = None, warn=None):
        self.scene = scene
        self.flow = flow
        self.box = scene.box
        self.dt = dt or scene.time.dt
        self.warn = warn
        self.stiff_warned = False
        self.multirate = True  # False: plain Heun even when stiff (tests show why not)
        self.last_max_speed = 0.0  # largest cell speed over the last step dt, a U-units
        self.last_error = 0.0  # the last sub-step's error indicator, a (see _difference)
        self.last_substeps = 1  # sub-steps taken by the last step dt (adaptive rk2)
        self.tol_warned = False
        self.counts: dict[str, int] = defaultdict(int)  # steps (sub-steps taken), rejected, located
        self.pending = {"broken": 0, "formed": 0}  # bond events located within the last step
        self.last_event_time = None  # time of the last located bond event (time.locate_events)
        self.fast_warned = False
        self.ad = scene.adhesion
        self.radius = scene.cells.radius
        self.mobility = 1.0 / (6.0 * math.pi * self.radius)
        self.analytic = [b for b in scene.bodies if b.kind in ("pillar", "sphere")]
        # closed imported bodies: cells are kept off them between steps (walls.push_out_mesh)
        self.meshed = mesh_bodies(scene.bodies, getattr(getattr(flow, "solver", None), "mesh", None))
        # the same bodies for the compiled sub-steps: kinds, params, periodic lengths (0: none)
        self._walls = (*body_table(self.analytic),
                       np.array(scene.box if scene.box is not None else (0.0, 0.0, 0.0), float))
        self.push_margin = float(self.radius)  # _local_heun: test far cells after this move
        self.wall_adhesion = wall_adhesion  # Appendix A.1 pre-run: stick to walls, no bonds
        face = downstream_face(scene.bodies, scene.box)
        self.x_face = face
        self.timers: dict[str, float] = defaultdict(float)

    # ------------------------------------------------------------------ rates
    def forces(self, cells: C.CellSet, bonds: C.BondSet, pos: np.ndarray, damper: np.ndarray,
               rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (net bond force F (n, 3), tension f (m,)) at a stage."""
        t0 = time.perf_counter()
        d, r = C.bond_geometry(pos, rows, self.box)
        f = C.tension(r, bonds.rest, damper, self.ad.k)
        F = C.net_forces(cells.n, rows, d, r, f)
        self.timers["bonds_s"] += time.perf_counter() - t0
        return F, f

    def hydro(self, cells: C.CellSet, pos: np.ndarray, F: np.ndarray, mob: np.ndarray) -> np.ndarray:
        """Return the flow velocity (len(mob), 3) at the mobile rows: eq. 2.12 without F/(6 pi a)."""
        car = np.flatnonzero(cells.state == C.BONDED)
        where = np.full(cells.n, -1, np.int64)
        where[car] = np.arange(len(car))
        v = self.flow.velocity(pos[mob], pos[car], F[car], where[mob])
        if len(car) and len(mob):
            t0 = time.perf_counter()
            v += rpy_pair_correction(pos[mob], pos[car], F[car], where[mob], self.radius, self.box)
            self.flow.timers["cell_cell_s"] += time.perf_counter() - t0
        return v

    def rates(self, cells: C.CellSet, bonds: C.BondSet, pos: np.ndarray, damper: np.ndarray,
              rows: np.ndarray, mob: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (velocity (len(mob), 3) of the mobile rows, dashpot rates (m,)) at a stage."""
        F, f = self.forces(cells, bonds, pos, damper, rows)
        v = self.hydro(cells, pos, F, mob)
        v += self.mobility * F[mob]
        return v, f / self.ad.c

    def stiffness(self, st: RunState, gain: np.ndarray | None = None) -> tuple[int, float]:
        """Return (most bonds on a mobile cell q, the local part's relaxation rate lambda).

        lambda = max over mobile cells of g q k/(6 pi a), plus k/c; g is the cell's gain
        (cluster_gain; 1 without).
        """
        q = np.bincount(st.cells.rows(st.bonds.pairs).reshape(-1), minlength=st.cells.n)
        q[st.cells.state == C.WALL] = 0
        q_max = int(q.max()) if len(q) else 0
        gq = float((q * gain).max()) if gain is not None and len(q) else float(q_max)
        return q_max, gq * self.ad.k * self.mobility + self.ad.k / self.ad.c

    def cluster_gain(self, st: RunState) -> np.ndarray:
        """Return the gain g (n,) >= 1 of each cell's mobility in the multirate step's local part.

        The local part moves a bonded cell with g/(6 pi a) times its bond force, and the
        explicit part takes (g - 1)/(6 pi a) of it back, so the step is unchanged to second
        order. In the stiff limit a mode of the mobility M is then damped if M < 2 g/(6 pi a)
        (in the sense of quadratic forms), where with g = 1 only modes with less than twice
        the self-mobility are: a dense cluster moved by its own flow is not. g is Gershgorin's
        bound on RPY's M over the bonded cells within time.cluster_radius, times 0.6 for a
        margin over the 1/2: g_i = max(1, 0.6 (1 + sum_j |M_ij| 6 pi a)) (docs/dynamics.md,
        "Dense clusters in the multirate step"). time.cluster_radius = 0: g = 1.
        """
        g = np.ones(st.cells.n)
        rc = self.scene.time.cluster_radius
        car = np.flatnonzero(st.cells.state == C.BONDED)
        if rc <= 0 or len(car) < 2:
            return g
        t0 = time.perf_counter()
        Ly, Lz = (float(self.box[1]), float(self.box[2])) if self.box is not None else (0.0, 0.0)
        row = np.zeros(len(car))
        _rpy_row_bound(np.ascontiguousarray(st.cells.pos[car]), self.radius, rc, Ly, Lz, row)
        g[car] = np.maximum(1.0, CLUSTER_MARGIN * (1.0 + row))
        self.timers["bonds_s"] += time.perf_counter() - t0
        return g

    def substeps(self, st: RunState, h: float | None = None, gain: np.ndarray | None = None) -> int:
        """Return the number of bond sub-steps per step h (default dt) that keeps lambda h <= 1."""
        if st.bonds.m == 0 or self.scene.time.scheme != "rk2" or not self.multirate:
            return 1
        return max(1, int(math.ceil(self.stiffness(st, gain)[1] * (h or self.dt))))

    def advance(self, st: RunState) -> None:
        """Move positions and dashpots over one step dt with the topology frozen.

        With time.tol > 0 (rk2) the step is taken as 2^l equal sub-steps, l = st.level:
        - a sub-step whose error indicator (_difference: the second-order result against its
          first-order predictor, a) exceeds tol is taken again at half the size;
        - the sub-step doubles after st.wait sub-steps in a row with indicator below tol / 5
          (~0.8 tol at twice the size, the indicator being O(h^2)), at one that ends on the
          coarser grid;
        - st.wait doubles (to MAX_WAIT) each time a doubled sub-step fails at once and halves
          when it holds, so a step held back by stability, not accuracy, does not pay a
          rejected try every step.
        Dense clusters need this: there the flow of the other cells (explicit in the multirate
        step, _try) moves a cluster faster than its own drag does, and dt = 0.05 amplifies
        that mode (docs/dynamics.md, "Adaptive sub-steps"). tol = 0: one step dt.
        """
        tol = self.scene.time.tol
        self.last_max_speed, self.last_substeps = 0.0, 0  # over this step's sub-steps
        t = st.step * self.dt
        if tol <= 0 or self.scene.time.scheme != "rk2":
            x1, s1, err = self._try(st, self.dt)
            self._take(st, x1, s1, err, self.dt, t)
            return
        ticks, done = 1 << MAX_LEVEL, 0
        while done < ticks:
            lev = st.level
            h = self.dt / (1 << lev)
            x1, s1, err = self._try(st, h)
            if err > tol and lev < MAX_LEVEL:
                if st.grown:  # just doubled, and failed at once: wait longer next time
                    st.wait = min(2 * st.wait, MAX_WAIT)
                st.level, st.streak, st.grown = lev + 1, 0, 0
                self.counts["rejected"] += 1
                continue
            if err > tol and self.warn is not None and not self.tol_warned:
                self.tol_warned = True
                self.warn(f"warning: at t = {st.step * self.dt:g} the error indicator "
                          f"{err:.3g} a exceeds time.tol = {tol:g} even at dt / {1 << MAX_LEVEL}; "
                          f"taken anyway")
            self._take(st, x1, s1, err, h, t + done * (self.dt / ticks))
            done += ticks >> lev
            if st.grown:  # the doubled sub-step held
                st.wait, st.grown = max(1, st.wait // 2), 0
            st.streak = st.streak + 1 if 5.0 * err < tol else 0
            if lev > 0 and st.streak >= st.wait and done % (ticks >> (lev - 1)) == 0:
                st.level, st.streak, st.grown = lev - 1, 0, 1

    def _take(self, st: RunState, x1, s1, err: float, h: float, t: float) -> None:
        """Commit a tried (sub-)step h from time t; with time.locate_events split it at bond events.

        Without location a bond breaks, or forms, at the end of the first step past its
        threshold, so its time is known to within a step and the trajectory is first order
        after it. With it, the step is retaken to the first event (_first_event, the event's
        time to O(h^2)), the event is applied there (_bond_events) and the rest of the step
        is tried afresh; up to MAX_SPLITS times, after which events() handles the rest at the
        step's end. Each located event costs two more tries (4 flow evaluations).
        """
        if self.scene.time.locate_events and not self.wall_adhesion:
            for _ in range(MAX_SPLITS):
                ev = self._first_event(st, x1)
                if ev is None:
                    break
                theta, brk, form = ev
                hs = theta * h
                if hs > 1e-12 * h:
                    xs, ss, es = self._try(st, hs)
                    self._commit(st, xs, ss, es, hs)
                t, h = t + hs, h - hs
                self._bond_events(st, brk, form)
                self.counts["located"] += 1
                self.last_event_time = t
                x1, s1, err = self._try(st, h)
        self._commit(st, x1, s1, err, h)

    def _first_event(self, st: RunState, x1: np.ndarray):
        """Return (theta, bond mask (m,), pairs (k, 2) ids) of a tried step's first bond event, or None.

        theta in [0, 1) is the fraction of the step where a bond's length passes r_det or a
        pair that may bond comes within r_ad, interpolated linearly in the centre distance
        between the step's ends; the mask and the pairs are the events at that theta (ties
        to 1e-9 come together).
        """
        cells, bonds, box, ad = st.cells, st.bonds, self.box, self.ad
        th_b = np.full(bonds.m, np.inf)
        if bonds.m:
            rows = cells.rows(bonds.pairs)
            _, r0 = C.bond_geometry(cells.pos, rows, box)
            _, r1 = C.bond_geometry(x1, rows, box)
            cross = (r1 > ad.r_det) & (r0 <= ad.r_det)
            th_b[cross] = (ad.r_det - r0[cross]) / (r1[cross] - r0[cross])
        ids, d1 = C.new_bonds(C.CellSet(cells.ids, x1, cells.state, cells.next_id), bonds,
                              ad.r_ad, box, ad.pairs)
        th_f = np.zeros(len(ids))
        if len(ids):
            _, d0 = C.bond_geometry(cells.pos, cells.rows(ids), box)
            far = d0 > ad.r_ad  # the others are due now (a cell just became bonded)
            th_f[far] = (d0[far] - ad.r_ad) / (d0[far] - d1[far])
        theta = min(th_b.min(initial=np.inf), th_f.min(initial=np.inf))
        if not theta < 1.0:
            return None
        tie = theta * (1.0 + 1e-9) + 1e-15
        return theta, th_b <= tie, ids[th_f <= tie]

    def _bond_events(self, st: RunState, brk: np.ndarray, form: np.ndarray) -> None:
        """Break the bonds brk (m,) and all beyond r_det; form the pairs form (k, 2) ids and all within r_ad."""
        cells, bonds, box, ad = st.cells, st.bonds, self.box, self.ad
        if bonds.m:
            _, r = C.bond_geometry(cells.pos, cells.rows(bonds.pairs), box)
            gone = brk | (r > ad.r_det)
            bonds.keep(~gone)
            st.n_detachments += int(gone.sum())
            self.pending["broken"] += int(gone.sum())
        C.update_states(cells, bonds)
        pairs, rest = C.new_bonds(cells, bonds, ad.r_ad, box, ad.pairs)
        if len(form):  # the located pairs, a rounding away from r_ad; still allowed to bond
            extra = C.drop_pairs(C.drop_pairs(form, pairs, cells.next_id), bonds.pairs,
                                 cells.next_id)
            si, sj = cells.state[cells.rows(extra[:, 0])], cells.state[cells.rows(extra[:, 1])]
            extra = extra[C.may_bond(si, sj, ad.pairs)]
            if len(extra):
                _, r = C.bond_geometry(cells.pos, cells.rows(extra), box)
                pairs, rest = np.concatenate([pairs, extra]), np.concatenate([rest, r])
        if len(pairs):
            bonds.add(pairs, rest)
            self.pending["formed"] += len(pairs)
        C.update_states(cells, bonds)

    def _commit(self, st: RunState, x1, s1, err: float, h: float) -> None:
        """Take a tried (sub-)step: new positions and dashpots, its speed and indicator."""
        mob = np.flatnonzero(st.cells.state != C.WALL)
        self._speed(st.cells.pos, x1, mob, st, h)
        st.cells.pos, st.bonds.damper = x1, s1
        self.last_error = err
        self.last_substeps += 1
        self.counts["steps"] += 1

    def _try(self, st: RunState, h: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Return (positions (n, 3), dashpots (m,), error indicator, a) after a step h; st unchanged.

        rk2: Heun's method. When the bonds are stiff (lambda h > 1, lambda = q k/(6 pi a)
        + k/c for the cell with most bonds, q) the step is multirate instead: the flow
        velocity (walls, other cells; the expensive part) is evaluated twice per step as in
        Heun — at the start and at a predicted end — and, linear in time between the two,
        drives n = ceil(lambda h) Heun sub-steps of the cheap, stiff local part
        (F/(6 pi a) and the dashpots). Second order in h, and stable where plain Heun is not
        (lambda h > 2). euler: forward Euler (for order tests; indicator 0).
        """
        cells, bonds = st.cells, st.bonds
        mob = np.flatnonzero(cells.state != C.WALL)
        rows = cells.rows(bonds.pairs)
        x0, s0 = cells.pos, bonds.damper
        gain = self.cluster_gain(st) if bonds.m and self.multirate else None
        n_sub = self.substeps(st, h, gain)
        self.timers["substeps"] += n_sub
        if n_sub == 1:
            v0, g0 = self.rates(cells, bonds, x0, s0, rows, mob)
            x1 = x0.copy()
            x1[mob] += h * v0
            s1 = s0 + h * g0
            if self.scene.time.scheme != "rk2":
                return x1, s1, 0.0
            xe, se = x1, s1
            v1, g1 = self.rates(cells, bonds, x1, s1, rows, mob)  # Heun: the trapezoid
            x1 = x0.copy()
            x1[mob] += (0.5 * h) * (v0 + v1)
            s1 = s0 + (0.5 * h) * (g0 + g1)
            return x1, s1, _difference(x1[mob], xe[mob], s1, se)
        gm = np.zeros(cells.n)  # the local part's mobility per cell; 0: wall cells stay put
        gm[mob] = self.mobility * gain[mob]
        back = (gm - self.mobility)[mob, None]  # what the explicit part takes back, per force
        F0, _ = self.forces(cells, bonds, x0, s0, rows)
        u0 = np.zeros_like(x0)
        u0[mob] = self.hydro(cells, x0, F0, mob) - back * F0[mob]
        xp, sp = self._local(rows, bonds, x0, s0, gm, u0, u0, n_sub, h, mob)  # predictor
        Fp, _ = self.forces(cells, bonds, xp, sp, rows)
        u1 = np.zeros_like(x0)
        u1[mob] = self.hydro(cells, xp, Fp, mob) - back * Fp[mob]
        x1, s1 = self._local(rows, bonds, x0, s0, gm, u0, u1, n_sub, h, mob)
        return x1, s1, _difference(x1[mob], xp[mob], s1, sp)

    def _speed(self, x0, x1, mob, st: RunState, h: float) -> None:
        """Record the largest cell speed of a (sub-)step h; warn once when it is implausibly large.

        Cells are carried by a flow of speed ~|v_inf|; bond forces add F/(6 pi a). Speeds of
        20 |v_inf| and more have so far meant an unstable step (dense clusters, docs/dynamics.md).
        """
        v = float(np.sqrt(((x1[mob] - x0[mob]) ** 2).sum(axis=1)).max()) / h if len(mob) else 0.0
        self.last_max_speed = max(self.last_max_speed, v)
        ref = max(float(np.linalg.norm(self.scene.flow)), 1e-12)
        if v > 20.0 * ref and self.warn is not None and not self.fast_warned:
            self.fast_warned = True
            self.warn(f"warning: at t = {(st.step + 1) * self.dt:g} a cell moved at {v:.3g} a per unit "
                      f"time ({v / ref:.0f} |v_inf|): the step is probably unstable; reduce time.dt "
                      f"or time.tol")

    def _local(self, rows, bonds, x0, s0, gm, u0, u1, n, dt, mob=None):
        """Integrate dX/dt = u(t) + gm F(X), dx2/dt = f/c over dt by n Heun sub-steps.

        u(t) (n, 3) is linear from u0 (t = 0) to u1 (t = dt); gm (n,) the local mobility.
        With walls, the mobile rows mob are moved out of the bodies after every sub-step
        (walls.push_out_cell, the projection walls.push_out makes between steps): a bonded
        cell pulled onto a pillar then slides along it within the step instead of sinking in
        and being put back at the step's end, a kick that the stiff bonds turned into a
        transient in every following step.
        """
        t0 = time.perf_counter()
        Ly, Lz = (float(self.box[1]), float(self.box[2])) if self.box is not None else (0.0, 0.0)
        push = np.zeros(len(x0), np.bool_)
        if self.analytic and mob is not None:
            push[mob] = True
        rows = np.ascontiguousarray(rows, np.int64)
        ptr, ends = incidence(rows, len(x0))
        x, s = _local_heun(np.ascontiguousarray(x0), np.ascontiguousarray(s0), rows, ptr, ends,
                           np.ascontiguousarray(bonds.rest), float(self.ad.k),
                           1.0 / float(self.ad.c), gm, u0, u1, float(dt), int(n), Ly, Lz, push,
                           *self._walls, float(self.radius), self.push_margin)
        self.timers["bonds_s"] += time.perf_counter() - t0
        return x, s

    def coupled_mobility(self, pos: np.ndarray) -> np.ndarray:
        """Return the discrete mobility (3n, 3n) of point forces at pos (n, 3): dv/dF of eq. 2.12.

        Column 3j+c is the velocity change of every cell for a unit force on cell j along c:
        self-mobility, the periodic Stokeslets made RPY at short range and the walls' response (one
        solve of eq. 2.11 each, so 3n solves). The exact Stokes mobility is symmetric positive
        definite; this one's asymmetry and negative eigenvalues measure how well the mesh
        resolves cells near the walls (docs/dynamics.md, "Dense clusters").
        """
        pos = np.asarray(pos, float).reshape(-1, 3)
        n = len(pos)
        M = np.zeros((3 * n, 3 * n))
        # every cell is a force carrier (zero force but in column j), as bonded cells are in
        # a run; the reference with no force takes the same path (solve, full wall sum)
        where = np.arange(n)
        rest = self.flow.velocity(pos, pos, np.zeros((n, 3)), where)
        for j in range(n):
            for c in range(3):
                F = np.zeros((n, 3))
                F[j, c] = 1.0
                v = self.flow.velocity(pos, pos, F, where) - rest
                v += rpy_pair_correction(pos, pos, F, where, self.radius, self.box)
                v[j] += self.mobility * F[j]
                M[:, 3 * j + c] = v.reshape(-1)
        return M

    # ------------------------------------------------------------------ events
    def events(self, st: RunState) -> dict:
        """Apply the between-step events at the new time; return their counts."""
        t0 = time.perf_counter()
        cells, bonds, box = st.cells, st.bonds, self.box
        ev = {"pushed": 0, "left": 0, "entered": 0, "stuck": 0, **self.pending}
        self.pending = {"broken": 0, "formed": 0}
        mob = cells.state != C.WALL
        if self.analytic and mob.any():
            p, k = push_out(self.analytic, cells.pos[mob], box, self.radius)
            cells.pos[mob] = p
            ev["pushed"] = k
            st.n_pushed += k
        if self.meshed is not None and mob.any():
            p, k = push_out_mesh(self.meshed, cells.pos[mob], box, self.radius)
            cells.pos[mob] = p
            ev["pushed"] += k
            st.n_pushed += k
        if box is not None:
            for a in (1, 2):
                cells.pos[:, a] = np.mod(cells.pos[:, a], box[a])
            gone = (cells.pos[:, 0] >= box[0]) & (cells.state != C.WALL)
            if gone.any():
                gone_ids = cells.ids[gone]
                cells.keep(~gone)
                if bonds.m:
                    bonds.keep(~np.isin(bonds.pairs, gone_ids).any(axis=1))
                ev["left"] = int(gone.sum())
                st.n_left += ev["left"]
        if self.wall_adhesion:
            free = np.flatnonzero(cells.state == C.FREE)
            if len(free) and (self.analytic or self.meshed is not None):
                stick = free[self._wall_distance(cells.pos[free], self.ad.r_ad_wall)
                             <= self.ad.r_ad_wall]
                cells.state[stick] = C.WALL
                ev["stuck"] = len(stick)
        else:
            if bonds.m:
                _, r = C.bond_geometry(cells.pos, cells.rows(bonds.pairs), box)
                keep = r <= self.ad.r_det
                k = int((~keep).sum())  # the located ones are counted already (_bond_events)
                ev["broken"] += k
                st.n_detachments += k
                bonds.keep(keep)
            C.update_states(cells, bonds)
            pairs, rest = C.new_bonds(cells, bonds, self.ad.r_ad, box, self.ad.pairs)
            if len(pairs):
                bonds.add(pairs, rest)
                ev["formed"] += len(pairs)
            C.update_states(cells, bonds)
        ev["entered"] = self.influx(st)
        if (bonds.m and self.warn is not None and not self.stiff_warned
                and self.substeps(st) == 1):  # the multirate rk2 step handles stiff bonds
            self._check_stiffness(st)
        conn = C.wall_connected(cells, bonds)
        now = cells.ids[conn]
        lost = np.setdiff1d(st.connected, now, assume_unique=True)
        # a cell that left through the outlet while connected was not shed from the wall
        st.n_shed += int(np.isin(lost, cells.ids).sum())
        st.connected = now
        self.timers["bonds_s"] += time.perf_counter() - t0
        return ev

    def _check_stiffness(self, st: RunState) -> None:
        """Warn once when dt exceeds the explicit scheme's stability limit for the densest cell.

        A cell with q bonds relaxes at about lambda = q k / (6 pi a) + k / c; Heun's method
        (and Euler) are stable on the negative real axis for lambda dt <= 2. Only Euler and
        plain Heun get here: rk2 sub-steps stiff bonds (advance).
        """
        q_max, lam = self.stiffness(st)
        if lam * self.dt > 2.0:
            self.stiff_warned = True
            self.warn(f"warning: at t = {st.step * self.dt:g} a cell has {q_max} bonds: "
                      f"lambda dt = {lam * self.dt:.2f} > 2, beyond the stability limit of the "
                      f"explicit scheme; reduce time.dt below {2.0 / lam:.3g}")

    def influx(self, st: RunState) -> int:
        """Add the cells due by the current time at x = 0, uniform in (y, z) outside bodies."""
        rate = self.scene.cells.influx_rate
        if rate <= 0 or self.box is None:
            return 0
        t = st.step * self.dt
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
            if self._wall_distance(p[None, :], self.radius)[0] >= self.radius:
                return p
        raise RuntimeError("no room at the inlet x = 0: the bodies cover it")

    def _wall_distance(self, p: np.ndarray, cutoff: float) -> np.ndarray:
        """Return the signed distance (P,) of points p (P, 3) to the nearest body; inf beyond cutoff of a mesh."""
        d = np.full(len(p), np.inf)
        if self.analytic:
            d = nearest_wall(self.analytic, p, self.box)[0]
        if self.meshed is not None:
            d = np.minimum(d, mesh_distance(self.meshed, p, self.box, cutoff)[0])
        return d

    # ------------------------------------------------------------------ metrics
    def metrics(self, st: RunState) -> dict:
        """Return the series row at the current step (Fig. 3: l_st, N, counts)."""
        cells = st.cells
        conn = np.isin(cells.ids, st.connected)
        face = self.x_face
        if face is None:
            wall = cells.state == C.WALL
            face = float(cells.pos[wall, 0].max()) if wall.any() else 0.0
        lst = float(max(0.0, cells.pos[conn, 0].max() - face)) if conn.any() else 0.0
        return {"t": st.step * self.dt, "streamer_length": lst, "n_adherent": int(conn.sum()),
                "n_cells": cells.n, "n_bonds": st.bonds.m, "n_detachments": st.n_detachments,
                "n_shed": st.n_shed, "n_wall": int((cells.state == C.WALL).sum()),
                "n_bonded": int((cells.state == C.BONDED).sum()), "n_left": st.n_left,
                "max_speed": self.last_max_speed, "substeps": self.last_substeps}

    def snapshot_extras(self, st: RunState) -> tuple[dict, dict]:
        """Return per-cell and per-bond extra fields for a snapshot (force, tension)."""
        cells, bonds = st.cells, st.bonds
        rows = cells.rows(bonds.pairs)
        d, r = C.bond_geometry(cells.pos, rows, self.box)
        f = C.tension(r, bonds.rest, bonds.damper, self.ad.k)
        F = C.net_forces(cells.n, rows, d, r, f)
        conn = np.isin(cells.ids, st.connected).astype(np.int8)
        return {"force": F, "connected": conn}, {"tension": f, "length": r}


@njit(cache=True, inline="always")
def _separation(x, i, j, Ly, Lz):
    """Return x[j] - x[i] as three scalars, minimum image in y and z when Ly, Lz > 0."""
    dx = x[j, 0] - x[i, 0]
    dy = x[j, 1] - x[i, 1]
    dz = x[j, 2] - x[i, 2]
    # the test first spares the division for the (usual) pairs within half a period
    if Ly > 0.0 and abs(dy) > 0.5 * Ly:
        dy -= Ly * np.rint(dy / Ly)
    if Lz > 0.0 and abs(dz) > 0.5 * Lz:
        dz -= Lz * np.rint(dz / Lz)
    return dx, dy, dz


def incidence(rows: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (ptr (n+1,), ends (2m,)): cell i's bond ends are ends[ptr[i]:ptr[i+1]], in bond order.

    An end e is bond e // 2, cell i being its first cell when e is even.
    """
    flat = np.ascontiguousarray(rows, np.int64).reshape(-1)
    ends = np.argsort(flat, kind="stable").astype(np.int64)
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(flat, minlength=n), out=ptr[1:])
    return ptr, ends


@njit(cache=True, parallel=True)
def _bond_terms(x, s, rows, rest, k, Ly, Lz, T, f):
    """Fill f (m,) with the tensions and T (m, 3) with each bond's force on its first cell."""
    for b in prange(rows.shape[0]):
        dx, dy, dz = _separation(x, rows[b, 0], rows[b, 1], Ly, Lz)
        r = math.sqrt(dx * dx + dy * dy + dz * dz)
        fb = k * (r - rest[b] - s[b])
        f[b] = fb
        t = fb / max(r, 1e-300)
        T[b, 0], T[b, 1], T[b, 2] = t * dx, t * dy, t * dz


@njit(cache=True, inline="always")
def _gather(T, ptr, ends, i, F):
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


@njit(cache=True, parallel=True)
def _local_heun(x0, s0, rows, ptr, ends, rest, k, inv_c, gm, u0, u1, dt, n, Ly, Lz, push, kinds,
                par, box, clearance, margin):
    """Return (x (N, 3), s (m,)) after n Heun steps of dX/dt = u(t) + gm F, dx2/dt = f/c.

    After each sub-step the cells with push[i] are moved out of the bodies (walls.push_out_cell).
    A cell that starts at clearance + margin or more from every body is only tested once it
    has moved 0.9 margin from its start: before that it cannot be within clearance (the
    distance is 1-Lipschitz), so the result is that of testing every cell at every sub-step.
    """
    N, m = x0.shape[0], s0.shape[0]
    x, s = x0.copy(), s0.copy()
    xa, sa = np.empty_like(x), np.empty_like(s)
    Fa, Fb = np.zeros((N, 3)), np.zeros((N, 3))
    T = np.zeros((m, 3))
    fa, fb = np.zeros(m), np.zeros(m)
    near = np.zeros(N, np.bool_)
    for i in prange(N):
        if push[i]:
            near[i] = nearest_body(x0[i, 0], x0[i, 1], x0[i, 2], kinds, par, box)[0] < clearance + margin
    far2 = (0.9 * margin) ** 2  # below this squared displacement a far cell stays out of reach
    h = dt / n
    for step in range(n):
        wa, wb = step / n, (step + 1) / n
        _bond_terms(x, s, rows, rest, k, Ly, Lz, T, fa)
        for b in prange(m):
            sa[b] = s[b] + h * (fa[b] * inv_c)
        for i in prange(N):
            _gather(T, ptr, ends, i, Fa)
            for c in range(3):
                xa[i, c] = x[i, c] + h * (u0[i, c] + (u1[i, c] - u0[i, c]) * wa + gm[i] * Fa[i, c])
        _bond_terms(xa, sa, rows, rest, k, Ly, Lz, T, fb)
        for b in prange(m):
            s[b] += (0.5 * h) * ((fa[b] + fb[b]) * inv_c)
        for i in prange(N):
            _gather(T, ptr, ends, i, Fb)
            for c in range(3):
                va = u0[i, c] + (u1[i, c] - u0[i, c]) * wa + gm[i] * Fa[i, c]
                vb = u0[i, c] + (u1[i, c] - u0[i, c]) * wb + gm[i] * Fb[i, c]
                x[i, c] += (0.5 * h) * (va + vb)
            if push[i]:
                if not near[i]:
                    d2 = ((x[i, 0] - x0[i, 0]) ** 2 + (x[i, 1] - x0[i, 1]) ** 2
                          + (x[i, 2] - x0[i, 2]) ** 2)
                    near[i] = d2 >= far2
                if near[i]:
                    push_out_cell(x, i, kinds, par, box, clearance)
    return x, s


@njit(cache=True, parallel=True)
def _rpy_row_bound(p, a, rc, Ly, Lz, out):
    """Fill out (n,) with sum over j != i within rc of |M_ij| 6 pi a for RPY (free space).

    Candidates come from a window of width 2 rc in x (p sorted by x); each row is summed in
    ascending j, as a double loop would.
    """
    n = p.shape[0]
    order = np.argsort(p[:, 0])
    xs = p[order, 0]
    for i in prange(n):
        lo = np.searchsorted(xs, p[i, 0] - rc, side="left")
        hi = np.searchsorted(xs, p[i, 0] + rc, side="right")
        js = np.empty(hi - lo, np.int64)
        terms = np.empty(hi - lo)
        k = 0
        for j in order[lo:hi]:
            if j == i:
                continue
            dx, dy, dz = _separation(p, i, j, Ly, Lz)
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            if r >= rc:
                continue
            js[k] = j
            if r < 2.0 * a:  # overlap form: largest eigenvalue along the line of centres
                terms[k] = 1.0 - 3.0 * r / (16.0 * a)
            else:  # (1/8 pi r)(2 - 4a^2/3r^2) along the line of centres, over 1/(6 pi a)
                terms[k] = 0.75 * a / r * (2.0 - 4.0 * a * a / (3.0 * r * r))
            k += 1
        acc = 0.0
        for e in np.argsort(js[:k]):
            acc += terms[e]
        out[i] = acc


def _difference(x, xp, s, sp) -> float:
    """Return the largest |x - xp| (cell positions, rows) or |s - sp| (dashpots), a.

    Between Heun's result and its Euler predictor (or the multirate step and its predictor
    with the flow frozen at the start) this is the local error estimate of the first-order
    step, O(dt^2): Heun-Euler's embedded pair.
    """
    e = float(np.sqrt(((x - xp) ** 2).sum(axis=1)).max()) if len(x) else 0.0
    return max(e, float(np.abs(s - sp).max())) if len(s) else e


# the a^2 term of RPY beyond 2a is kept in full to 8a and tapered to 0 at 12a: on random
# clusters of 300-800 cells at 0.11-0.57 cells per a^3 this gives the same smallest eigenvalue
# as untruncated RPY (positive), where tapering from 4a to 6a left it at -0.02..-0.29
# (benchmarks/rpy_taper.py)
RPY_TAPER = (8.0, 12.0)


@njit(cache=True, inline="always")
def _neighbour_cell(i, c, n, periodic):
    """Return the i-th (0..2) cell along an axis of n cells around cell c, or -1 if outside.

    Fewer than 3 cells: cell i itself (each once). Periodic: wrapped; else clipped.
    """
    if n < 3:
        return i
    g = c + i - 1
    if periodic:
        return g % n
    return g if 0 <= g < n else -1


@njit(parallel=True, cache=True)
def _rpy_kernel(ts, ss, F, self_index, a, r1, r2, periodic, L, lo, csize, nc, cstart, order, out):
    """Add the RPY pair correction at targets ts (P, 3) of forces F at ss (M, 3) to out (P, 3).

    Sources are binned in cells of >= r2 (cell c owns order[cstart[c]:cstart[c+1]]); each
    target visits its cell and the neighbours (all cells along an axis with fewer than 3),
    in a fixed order on one thread, so the result is deterministic.
    """
    m_self = 1.0 / (6.0 * math.pi * a)
    inv8pi = 1.0 / (8.0 * math.pi)
    for p in prange(ts.shape[0]):
        x0, x1, x2 = ts[p, 0], ts[p, 1], ts[p, 2]
        c0 = min(max(int(math.floor((x0 - lo[0]) / csize[0])), 0), nc[0] - 1)
        c1 = min(max(int(math.floor((x1 - lo[1]) / csize[1])), 0), nc[1] - 1)
        c2 = min(max(int(math.floor((x2 - lo[2]) / csize[2])), 0), nc[2] - 1)
        u0 = u1 = u2 = 0.0
        for i0 in range(min(nc[0], 3)):
            g0 = _neighbour_cell(i0, c0, nc[0], periodic)
            if g0 < 0:
                continue
            for i1 in range(min(nc[1], 3)):
                g1 = _neighbour_cell(i1, c1, nc[1], periodic)
                if g1 < 0:
                    continue
                for i2 in range(min(nc[2], 3)):
                    g2 = _neighbour_cell(i2, c2, nc[2], periodic)
                    if g2 < 0:
                        continue
                    cell = (g0 * nc[1] + g1) * nc[2] + g2
                    for kk in range(cstart[cell], cstart[cell + 1]):
                        j = order[kk]
                        if j == self_index[p]:
                            continue
                        d0 = x0 - ss[j, 0]
                        d1 = x1 - ss[j, 1]
                        d2 = x2 - ss[j, 2]
                        if periodic:
                            d0 -= L[0] * np.rint(d0 / L[0])
                            d1 -= L[1] * np.rint(d1 / L[1])
                            d2 -= L[2] * np.rint(d2 / L[2])
                        r = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                        if r > r2:
                            continue
                        f0, f1, f2 = F[j, 0], F[j, 1], F[j, 2]
                        if r < 1e-12 * a:  # the point sum skips coincident pairs: all of M(0)
                            u0 += m_self * f0
                            u1 += m_self * f1
                            u2 += m_self * f2
                            continue
                        e0, e1, e2 = d0 / r, d1 / r, d2 / r
                        if r < 2.0 * a:
                            ci = m_self * (1.0 - 9.0 * r / (32.0 * a)) - inv8pi / r
                            ce = m_self * 3.0 * r / (32.0 * a) - inv8pi / r
                        else:
                            x = min(max((r - r1) / (r2 - r1), 0.0), 1.0)
                            fax = (1.0 - x * x * (3.0 - 2.0 * x)) * (2.0 * a * a / 3.0) * inv8pi / r ** 3
                            ci = fax
                            ce = -3.0 * fax
                        ef = ce * (e0 * f0 + e1 * f1 + e2 * f2)
                        u0 += ci * f0 + ef * e0
                        u1 += ci * f1 + ef * e1
                        u2 += ci * f2 + ef * e2
        out[p, 0] += u0
        out[p, 1] += u1
        out[p, 2] += u2


def rpy_pair_correction(tgt: np.ndarray, src: np.ndarray, F: np.ndarray, self_index: np.ndarray,
                        a: float, box) -> np.ndarray:
    """Return the velocity (P, 3) that turns the pair Stokeslets of nearby cells into RPY.

    The paper's pair mobility is the point Stokeslet (1/8 pi r)(I + e e). For r < 2a it
    diverges and, with the self-mobility, makes the mobility matrix indefinite; beyond 2a it
    lacks RPY's a^2 term, and dense clusters make it indefinite too (docs/dynamics.md,
    "Dense clusters"). So for r < 2a the pair term becomes the RPY overlap form
    (1/6 pi a)[(1 - 9r/32a) I + (3r/32a) e e] (bounded, the self-mobility at r = 0), and
    for r >= 2a RPY's difference from the Stokeslet, (2a^2/3)(1/8 pi r^3)(I - 3 e e), is
    added in full to RPY_TAPER[0] * a and tapered smoothly (cubic) to 0 at RPY_TAPER[1] * a
    (it is 0.1 % of the self-mobility at 8a). Minimum image in every periodic direction.
    """
    tgt = np.ascontiguousarray(np.asarray(tgt, float).reshape(-1, 3))
    src = np.ascontiguousarray(np.asarray(src, float).reshape(-1, 3))
    out = np.zeros((len(tgt), 3))
    if len(src) == 0 or len(tgt) == 0:
        return out
    r1, r2 = RPY_TAPER[0] * a, RPY_TAPER[1] * a
    periodic = box is not None
    if periodic:
        L = np.asarray(box, float)
        lo = np.zeros(3)
        ss = np.mod(src, L)
        ss = np.where(ss >= L, 0.0, ss)
        ext = L
    else:
        L = np.ones(3)
        lo = np.minimum(src.min(axis=0), tgt.min(axis=0))
        ss = src
        ext = np.maximum(src.max(axis=0), tgt.max(axis=0)) - lo + 1e-9
    nc = np.maximum(np.floor(ext / r2), 1).astype(np.int64)
    csize = ext / nc
    ts = np.mod(tgt, L) if periodic else tgt
    ts = np.where(ts >= L, 0.0, ts) if periodic else ts
    idx = np.minimum(np.maximum(np.floor((ss - lo) / csize).astype(np.int64), 0), nc - 1)
    cell = (idx[:, 0] * nc[1] + idx[:, 1]) * nc[2] + idx[:, 2]
    order = np.argsort(cell, kind="stable").astype(np.int64)
    cstart = np.zeros(int(np.prod(nc)) + 1, np.int64)
    np.cumsum(np.bincount(cell, minlength=len(cstart) - 1), out=cstart[1:])
    si = np.ascontiguousarray(np.broadcast_to(np.asarray(self_index, np.int64), (len(tgt),)))
    _rpy_kernel(np.ascontiguousarray(ts), np.ascontiguousarray(ss), np.ascontiguousarray(F, dtype=float),
                si, float(a), r1, r2, periodic, L, lo, csize, nc, cstart, order, out)
    return out
    if box is not None:
        L = np.asarray(box, float)
        ts, ss = np.mod(tgt, L), np.mod(src, L)
        ts = np.where(ts >= L, 0.0, ts)
        ss = np.where(ss >= L, 0.0, ss)
        tree = cKDTree(ss, boxsize=L)
    else:
        ts, ss = tgt, src
        tree = cKDTree(ss)
    r1, r2 = RPY_TAPER[0] * a, RPY_TAPER[1] * a
    lists = tree.query_ball_point(ts, r2, return_sorted=True)
    p = np.repeat(np.arange(len(ts)), [len(x) for x in lists])
    if len(p) == 0:
        return out
    j = np.concatenate([np.asarray(x, np.int64) for x in lists if len(x)])
    keep = j != np.asarray(self_index)[p]
    p, j = p[keep], j[keep]
    d = ts[p] - ss[j]
    if box is not None:
        d -= L * np.rint(d / L)
    r = np.sqrt(np.einsum("ij,ij->i", d, d))
    Fj = F[j]
    m_self = 1.0 / (6.0 * math.pi * a)
    tiny = r < 1e-12 * a  # the point sum skips coincident pairs: all of RPY's M(0) here
    rs = np.where(tiny, 1.0, r)
    e = d / rs[:, None]
    ef = np.einsum("ij,ij->i", e, Fj)
    inner = r < 2.0 * a
    # coefficients of F and of (e.F) e in the velocity added to the point Stokeslet's
    ci = np.where(inner, m_self * (1.0 - 9.0 * r / (32.0 * a)) - 1.0 / (8.0 * math.pi * rs), 0.0)
    ce = np.where(inner, m_self * 3.0 * r / (32.0 * a) - 1.0 / (8.0 * math.pi * rs), 0.0)
    # beyond 2a: RPY - Stokeslet = (2 a^2 / 3)(1 / 8 pi r^3)(I - 3 e e), tapered
    x = np.clip((r - r1) / (r2 - r1), 0.0, 1.0)
    taper = 1.0 - x * x * (3.0 - 2.0 * x)
    fax = np.where(inner, 0.0, taper * (2.0 * a * a / 3.0) / (8.0 * math.pi * rs ** 3))
    ci = ci + fax
    ce = ce - 3.0 * fax
    ci = np.where(tiny, m_self, ci)
    ce = np.where(tiny, 0.0, ce)
    v = ci[:, None] * Fj + (ce * ef)[:, None] * e
    for c in range(3):
        out[:, c] = np.bincount(p, weights=v[:, c], minlength=len(ts))
    return out


def initial_state(scene: Scene, wall_positions: np.ndarray | None, dyn: Dynamics) -> RunState:
    """Return the state at t = 0: placed cells (ids in file order), wall-adherent cells, bonds."""
    cs = scene.cells
    cells = C.CellSet()
    codes = {n: i for i, n in enumerate(C.STATE_NAMES)}
    if cs.place:
        cells.add(np.array([p.position for p in cs.place]),
                  np.array([codes[p.state] for p in cs.place], np.int8))
    if wall_positions is not None and len(wall_positions):
        cells.add(wall_positions, C.WALL)
    if cs.place and dyn.meshed is not None:  # analytic bodies are checked by parse_scene
        d, _, body = mesh_distance(dyn.meshed, cells.pos[:len(cs.place)], scene.box, 0.0)
        for i in np.flatnonzero(d < 0.0)[:1]:
            raise InputError(f"cells.place[{i}].position", f"{list(cs.place[i].position)} is "
                                                           f"inside body {dyn.meshed.names[body[i]]!r}")
    st = RunState(0, cells, C.BondSet(), np.random.default_rng(cs.seed))
    pairs, rest = C.new_bonds(cells, st.bonds, scene.adhesion.r_ad, scene.box,
                              scene.adhesion.pairs)
    if len(pairs):
        st.bonds.add(pairs, rest)
    C.update_states(cells, st.bonds)
    dyn.influx(st)
    st.connected = cells.ids[C.wall_connected(cells, st.bonds)]
    return st

"""The time step of the cells: Heun's RK2 with adaptive sub-steps and a multirate local part.

The loop calls `Integrator.advance(state)` once per step dt with the bond topology frozen;
between steps `cells.events` forms and breaks bonds and moves cells in and out. Per stage
(docs/dynamics.md): bond tensions and net forces F from the stage positions and dashpot
extensions; the coupled flow velocity (cells.flow.CoupledFlow, eq. 2.12 with eq. 2.11
solved per stage); positions and dashpot extensions advance together (Heun's RK2, or
Euler for order tests).

Hooks for investigations: `on_try(st, h, x1, xp, err)` after every tried (sub-)step (x1 the
result, xp its first-order predictor, both (n, 3)) and `on_commit(st, x1, s1, err, h)` before a
tried sub-step is taken; both lists start empty.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict

import numpy as np
from numba import njit, prange

from pbem.cells import model as C
from pbem.cells.events import bond_events
from pbem.cells.model import bond_terms_along, dashpot_rate, gather, incidence
from pbem.cells.rkc import rkc_coefficients, rkc_plan
from pbem.cells.rpy import cluster_row_bound, rpy_pair_correction
from pbem.cells.state import RunState
from pbem.cells.walls import CellBodies, faxen_parallel, nearest_body, nearest_wall, push_out_cell, push_out_rows
from pbem.errors import BlowUp
from pbem.scene import MAX_BOND_SUBSTEPS, Scene

from pbem.numba_cache import drop_stale  # noqa: E402

# _local_heun compiles model.bond_terms_along/gather (and periodic.wrap) and walls.push_out_cell
drop_stale(__file__, "model.py", "periodic.py", "walls.py")

MAX_LEVEL = 6  # adaptive rk2: sub-steps down to dt / 2^6
MAX_WAIT = 64  # adaptive rk2: the most sub-steps to wait before trying a larger one again
CLUSTER_MARGIN = 0.6  # > 1/2, the stiff-limit stability bound: time.cluster_margin's default, the gain's floor
# time.gain_adapt: a sub-step over tol (at the floor, also one >= tol/5) whose indicator comes
# from at most GAIN_CELLS cells (those above half of it) is tried again at once with their
# factor on the cluster gain halved, and halved again down to GAIN_FLOOR, until the retry's
# indicator is below GAIN_KEEP of the first's; if none is, the factors are undone and those
# cells are not tried again for GAIN_RECOVER steps dt; a kept
# factor doubles back every GAIN_RECOVER steps dt after it was last lowered; the gain itself
# stays at or above CLUSTER_MARGIN (a cell's own mode is then still damped: its mobility is at
# most 1/(6 pi a))
GAIN_CELLS = 3
GAIN_FLOOR = 0.125
GAIN_RECOVER = 64
# steps dt in a row at the floor dt / 2^MAX_LEVEL after which the run says once what its bonds hold
FLOOR_NOTE_STEPS = 20
GAIN_KEEP = 0.75
MAX_SPLITS = 16  # time.locate_events: the most bond events located per (sub-)step
# a (positions, dashpot extensions): no run's cells get this far; beyond it the pair searches
# and point sums overflow. A step that takes a value past it (or to NaN or inf) is a blow-up.
BLOWUP_BOUND = 1e12
# time.speed_limit's default, in |domain.flow|: cells go with the flow, at a few |v_inf| in the
# pillars' gaps (3.8 on the paper scene); the collapsing clusters of an unstable step threw
# them at 400-650 |v_inf| (issue 19), a dense plug's stressed cells reach ~50
SPEED_LIMIT_FLOW = 1000.0


class Integrator:
    """One time step dt of the cells (eqs 2.8-2.12): rk2 (adaptive, multirate) or euler.

    scene: its [time], [adhesion] and [cells]; flow: cells.flow.CoupledFlow (or None for the
    local part alone); bodies: cells.walls.CellBodies; the step is time.dt;
    wall_adhesion: the Appendix A.1 pre-run (no bond events located); warn: one-line
    warnings (None: silent).
    """

    def __init__(self, scene: Scene, flow, bodies: CellBodies, wall_adhesion: bool = False,
                 warn=None):
        self.scene = scene
        self.flow = flow
        self.bodies = bodies
        self.box = scene.box
        self.dt = scene.time.dt
        self.warn = warn
        self.wall_adhesion = wall_adhesion
        self.ad = scene.adhesion
        self.radius = scene.cells.radius
        self.mobility = 1.0 / (6.0 * math.pi * self.radius)
        self.multirate = True  # False: plain Heun even when stiff (tests show why not)
        self.push_margin = float(self.radius)  # _local_heun: test far cells after this move
        self.last_max_speed = 0.0  # largest cell speed over the last step dt, a U-units
        self.last_error = 0.0  # the last sub-step's error indicator, a (see _difference)
        self.last_substeps = 1  # sub-steps taken by the last step dt (adaptive rk2)
        self.last_event_time = None  # time of the last located bond event (time.locate_events)
        self.counts: dict[str, int] = defaultdict(int)  # steps (sub-steps taken), rejected, located
        self.pending = {"broken": 0, "formed": 0}  # bond events located within the last step
        self.timers: dict[str, float] = defaultdict(float)
        self.tol_warned = self.fast_warned = self.stiff_warned = self.moving_warned = False
        self.floor_noted, self._floor_steps = False, 0  # note_floor
        self._last_moves = None  # (ids (m,), displacements (m, 3)) of the last taken sub-step
        vinf = float(np.linalg.norm(scene.flow))
        lim = scene.time.speed_limit
        self.speed_limit = float(lim) if lim is not None else (
            SPEED_LIMIT_FLOW * vinf if vinf > 0 else math.inf)
        self.on_try: list = []
        self.on_commit: list = []
        self._tracer_rows = None  # the free cells' own memo of the near-wall correction
        self._last_try = None  # time.gain_adapt: (result, predictor) of the last tried sub-step
        # (ids, mean velocity over the last step dt, a per unit time): the strain rate of the
        # series (output.rheology); not in the checkpoint, so a restart's first step sets it
        self.last_velocity = (np.zeros(0, np.int64), np.zeros((0, 3)))

    def take_pending(self) -> dict:
        """Return the counts of the bond events located within the last step, and reset them."""
        p, self.pending = self.pending, {"broken": 0, "formed": 0}
        return p

    def forces(self, cells: C.CellSet, bonds: C.BondSet, pos: np.ndarray, damper: np.ndarray,
               rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (net bond force F (n, 3), tension f (m,)) at a stage."""
        t0 = time.perf_counter()
        F, f, _ = C.bond_forces(pos, rows, bonds.rest, damper, self.ad.k, self.box)
        self.timers["bonds_s"] += time.perf_counter() - t0
        return F, f

    def hydro(self, cells: C.CellSet, pos: np.ndarray, F: np.ndarray, mob: np.ndarray,
              keep: dict | None = None) -> np.ndarray:
        """Return the flow velocity (len(mob), 3) at the mobile rows: eq. 2.12 without F/(6 pi a).

        keep: a dict that gets the stage's flow for tracer sub-steps (CoupledFlow.velocity)."""
        car = self.carriers(cells)
        where = np.full(cells.n, -1, np.int64)
        where[car] = np.arange(len(car))
        # the near-wall correction is memoised per cell (quadrature.cell_reuse), but not for
        # the pre-run's tracers, which leave their cubes every step
        keys = None if self.wall_adhesion else cells.ids[mob]
        v = self.flow.velocity(pos[mob], pos[car], F[car], where[mob], keys=keys, keep=keep)
        if len(car) and len(mob):
            t0 = time.perf_counter()
            v += rpy_pair_correction(pos[mob], pos[car], F[car], where[mob], self.radius, self.box)
            self.flow.timers["cell_cell_s"] += time.perf_counter() - t0
        return v

    def compression_split(self, x0: np.ndarray, rows: np.ndarray, f0: np.ndarray) -> np.ndarray:
        """Return E0 (m, 3): the unit vector of each bond compressed at x0 (f0 < 0), 0 for the others.

        time.compression_explicit: in the multirate step's local part such a bond acts along
        E0 at the length d . E0 (model.bond_terms_along), which has its axial stiffness k but
        not the transverse f/r < 0 with which a compressed bond buckles. Moved at the gain's
        mobility g/(6 pi a), that transverse part grows g times faster than the cells do at
        their own (on Fig. 7a's c* 1e5 plug, 2 300 against 33 per unit time linearised,
        docs/journal.md, eleventh sitting); the explicit part keeps it at their own.
        """
        d, r = C.bond_geometry(x0, rows, self.box)
        E0 = np.zeros((len(r), 3))
        c = (f0 < 0.0) & (r > 0.0)
        E0[c] = d[c] / r[c, None]
        return E0

    def forces_along(self, bonds: C.BondSet, pos: np.ndarray, damper: np.ndarray, rows: np.ndarray,
                     E0: np.ndarray) -> np.ndarray:
        """Return the net bond force (n, 3) of the local part's law (bond_terms_along with E0)."""
        t0 = time.perf_counter()
        Ly, Lz = (float(self.box[1]), float(self.box[2])) if self.box is not None else (0.0, 0.0)
        m = len(bonds.rest)
        T, f = np.zeros((m, 3)), np.zeros(m)
        rows = np.ascontiguousarray(rows, np.int64)
        bond_terms_along(np.ascontiguousarray(pos), np.ascontiguousarray(damper), rows,
                         np.ascontiguousarray(bonds.rest), float(self.ad.k), Ly, Lz,
                         np.ascontiguousarray(E0), T, f)
        F = C.bond_sums(len(pos), rows, T)
        self.timers["bonds_s"] += time.perf_counter() - t0
        return F

    def carriers(self, cells: C.CellSet) -> np.ndarray:
        """Return the rows whose force enters the flow (eq. 2.12): the bonded cells."""
        return np.flatnonzero(cells.state == C.BONDED)

    def rates(self, cells: C.CellSet, bonds: C.BondSet, pos: np.ndarray, damper: np.ndarray,
              rows: np.ndarray, mob: np.ndarray, keep: dict | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """Return (velocity (len(mob), 3) of the mobile rows, dashpot rates (m,)) at a stage."""
        F, f = self.forces(cells, bonds, pos, damper, rows)
        v = self.hydro(cells, pos, F, mob, keep)
        v += self.mobility * F[mob]
        return v, C.dashpot_rate(f, self.ad.c)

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

    def cluster_gain(self, st: RunState, margin: float | None = None) -> np.ndarray:
        """Return the gain g (n,) >= 1 of each cell's mobility in the multirate step's local part.

        The local part moves a bonded cell with g/(6 pi a) times its bond force, and the
        explicit part takes (g - 1)/(6 pi a) of it back, so the step is unchanged to second
        order. In the stiff limit a mode of the mobility M is then damped if M < 2 g/(6 pi a)
        (in the sense of quadratic forms), where with g = 1 only modes with less than twice
        the self-mobility are: a dense cluster moved by its own flow is not. g is Gershgorin's
        bound on RPY's M over the bonded cells within time.cluster_radius, times margin
        (time.cluster_margin, default 0.6 over the 1/2, when None): g_i = max(1, margin (1 +
        sum_j |M_ij| 6 pi a)) (docs/dynamics.md, "Cluster gain"); walls screen the flow, so
        near them a lower margin can hold, which no bound here guarantees. time.cluster_screen:
        each |M_ij| screened by the plane of i's nearest pillar face (rpy.blake_screening) and
        the 1, the cell's own, by Faxen's factor at its distance from that face.
        time.cluster_radius = 0: g = 1. With time.cluster_radius_max, a cell
        farther than cluster_radius from every body sums over its distance to the nearest one,
        up to cluster_radius_max: a wall screens the cells' flow beyond about that distance, so
        a cluster in open flow moves collectively over a larger extent than one on a pillar.
        """
        g = np.ones(st.cells.n)
        tm = self.scene.time
        margin = tm.cluster_margin if margin is None else margin
        rc = tm.cluster_radius
        car = np.flatnonzero(st.cells.state == C.BONDED)
        if rc <= 0 or len(car) < 2:
            return g
        t0 = time.perf_counter()
        Ly, Lz = (float(self.box[1]), float(self.box[2])) if self.box is not None else (0.0, 0.0)
        row = np.zeros(len(car))
        pos = np.ascontiguousarray(st.cells.pos[car])
        rcs = np.full(len(car), float(rc))
        screen = bool(tm.cluster_screen and self.bodies.analytic)
        if screen:
            d, nrm = nearest_wall(self.bodies.analytic, pos, self.box)
        if tm.cluster_radius_max is not None and tm.cluster_radius_max > rc and self.bodies.any:
            # bodies.distance is nearest_wall's distance when no body is a mesh
            dr = d if screen and self.bodies.meshed is None else self.bodies.distance(pos, tm.cluster_radius_max)
            rcs = np.clip(dr, rc, tm.cluster_radius_max)
        own = 1.0
        if screen:
            # walls screen the flow: each pair's by the plane of the cell's nearest face, and
            # the cell's own by Faxen's factor (a cell pressed onto a pillar moves at ~half)
            cluster_row_bound(pos, self.radius, rcs, Ly, Lz, row, d, np.ascontiguousarray(nrm))
            own = faxen_parallel(d, self.radius)
        else:
            cluster_row_bound(pos, self.radius, rcs, Ly, Lz, row)
        g[car] = np.maximum(1.0, margin * (own + row))
        self.timers["bonds_s"] += time.perf_counter() - t0
        return g

    def local_gain(self, st: RunState) -> np.ndarray:
        """Return the gain (n,) of the multirate step's local part: cluster_gain, times the
        factors of time.gain_adapt (gain_factors) but not below CLUSTER_MARGIN."""
        g = self.cluster_gain(st)
        return np.maximum(CLUSTER_MARGIN, g * self.gain_factors(st)) if self.scene.time.gain_adapt else g

    def gain_factors(self, st: RunState) -> np.ndarray:
        """Return each cell's factor (n,) in (0, 1] on its cluster gain (time.gain_adapt; 1 without)."""
        phi = np.ones(st.cells.n)
        if len(st.gain_ids):
            # all of them are there within a step (_prune_gain); phi < 0 marks a refused trial
            there = np.isin(st.gain_ids, st.cells.ids) & (st.gain_phi > 0)
            phi[st.cells.rows(st.gain_ids[there])] = adapted_factor(st.gain_phi[there],
                                                                     st.gain_step[there], st.step)
        return phi

    def _prune_gain(self, st: RunState) -> None:
        """Drop the lowered gains that have recovered, the refusals GAIN_RECOVER steps old, and
        the entries of cells that have left (the factors are unchanged)."""
        if not len(st.gain_ids):
            return
        keep = np.isin(st.gain_ids, st.cells.ids)
        low = keep & (st.gain_phi > 0)
        keep[low] = adapted_factor(st.gain_phi[low], st.gain_step[low], st.step) < 1.0
        ref = keep & (st.gain_phi < 0)
        keep[ref] = st.step - st.gain_step[ref] < GAIN_RECOVER
        st.gain_ids, st.gain_phi, st.gain_step = st.gain_ids[keep], st.gain_phi[keep], st.gain_step[keep]

    def _gain_candidates(self, st: RunState, err: float) -> np.ndarray:
        """Return the rows (k,) of the bonded cells behind the last try, if they are 1 to GAIN_CELLS.

        The cells behind a try are those whose indicator |x1 - xp| exceeds half of err. A try
        over tol that comes from one to GAIN_CELLS of them is a mode of those cells alone, and
        may be one that the cluster gain leaves undamped when it exceeds their mobility: a
        cell pressed onto a pillar by its bonds moves at a fraction of 1/(6 pi a), while the
        gain, Gershgorin's bound over its neighbours, is that of a cluster in open flow
        (docs/dynamics.md, "Adaptive gain"). Many cells at once are a cluster's mode, or free
        cells, which carry no gain: none then. Cells refused in the last GAIN_RECOVER steps
        are left out, and those whose gain a halving would not change (its factor at
        GAIN_FLOOR, or the gain at CLUSTER_MARGIN).
        """
        none = np.zeros(0, np.int64)
        if self._last_try is None:
            return none
        x1, xp = self._last_try
        e = np.sqrt(((x1 - xp) ** 2).sum(axis=1))
        behind = np.flatnonzero(e > 0.5 * err)
        if not 1 <= len(behind) <= GAIN_CELLS:
            return none
        behind = behind[st.cells.state[behind] == C.BONDED]
        refused = st.gain_ids[st.gain_phi < 0]
        behind = behind[~np.isin(st.cells.ids[behind], refused)]
        if not len(behind):
            return none
        return self._lowerable(st, behind)

    def _lowerable(self, st: RunState, rows: np.ndarray) -> np.ndarray:
        """Return those of rows (k,) whose gain a halving changes: factor above GAIN_FLOOR, gain above CLUSTER_MARGIN."""
        phi = self.gain_factors(st)[rows]
        return rows[(phi > GAIN_FLOOR) & (self.cluster_gain(st)[rows] * phi > CLUSTER_MARGIN)]

    def _lower_gain(self, st: RunState, rows: np.ndarray) -> None:
        """Halve the factor on the cluster gain of the cells rows (k,), down to GAIN_FLOOR, from this step."""
        ids = st.cells.ids[rows]
        phi = np.maximum(GAIN_FLOOR, 0.5 * self.gain_factors(st)[rows])
        old = ~(np.isin(st.gain_ids, ids) & (st.gain_phi > 0))
        st.gain_ids = np.concatenate([st.gain_ids[old], ids])
        st.gain_phi = np.concatenate([st.gain_phi[old], phi])
        st.gain_step = np.concatenate([st.gain_step[old], np.full(len(ids), st.step, np.int64)])

    def _gain_trial(self, st: RunState, h: float, x1, s1, err: float):
        """After a try over tol (or one >= tol/5 at the floor): try h again with the gain of the
        few cells behind it halved.

        The halving is repeated, one try each, until the retry's indicator is below GAIN_KEEP
        of err or the factors reach their floor (at most 3 tries: 1/2, 1/4, 1/8): a cell's
        undamped mode may need the whole range. Return the first such retry's (positions,
        dashpots, indicator), keeping its factors. If none helps, undo them, mark those cells
        refused for GAIN_RECOVER steps (their mode is not an undamped one: their gain is not
        too large) and return the first try unchanged.
        """
        rows = self._gain_candidates(st, err)
        if not len(rows):
            return x1, s1, err
        saved = (st.gain_ids, st.gain_phi, st.gain_step)
        first, tried = self._last_try, rows
        while len(rows):
            self._lower_gain(st, rows)
            self.counts["gain_trials"] += 1
            x1b, s1b, errb = self._try(st, h)
            if errb < GAIN_KEEP * err:
                self.counts["gain_lowered"] += len(rows)
                return x1b, s1b, errb
            rows = self._lowerable(st, rows)
        ids = st.cells.ids[tried]
        st.gain_ids = np.concatenate([saved[0], ids])
        st.gain_phi = np.concatenate([saved[1], np.full(len(ids), -1.0)])
        st.gain_step = np.concatenate([saved[2], np.full(len(ids), st.step, np.int64)])
        self._last_try = first
        self.counts["gain_refused"] += len(ids)
        return x1, s1, err

    def substeps(self, st: RunState, h: float | None = None, gain: np.ndarray | None = None) -> int:
        """Return the number of bond sub-steps per step h (default dt) that keeps lambda h <= 1."""
        if st.bonds.m == 0 or self.scene.time.scheme != "rk2" or not self.multirate:
            return 1
        q, lam = self.stiffness(st, gain)
        n = lam * (h or self.dt)
        if not n <= MAX_BOND_SUBSTEPS:  # NaN too
            raise BlowUp(self.scene.time.at(st.step),
                         f"a cell with {q} bonds relaxes at {lam:.3g} per unit time: {n:.3g} bond "
                         f"sub-steps per step, more than {MAX_BOND_SUBSTEPS:g}; take time.scheme = "
                         "\"ros2\" (implicit bonds) or a smaller time.dt")
        return max(1, int(math.ceil(n)))

    def advance(self, st: RunState) -> None:
        """Move positions and dashpots over one step dt with the topology frozen (_advance); keep
        each cell's mean velocity over the step (last_velocity: ids (n,), velocities (n, 3))."""
        ids, x0 = st.cells.ids.copy(), st.cells.pos.copy()
        self._advance(st)
        self.last_velocity = (ids, (st.cells.pos - x0) / self.dt)

    def velocity_of(self, ids: np.ndarray) -> np.ndarray:
        """Return the last step's mean velocity (len(ids), 3) of the cells ids, 0 for a cell it did not move."""
        out = np.zeros((len(ids), 3))
        have, v = self.last_velocity
        if len(have) and len(ids):
            order = np.argsort(have, kind="stable")
            at = np.minimum(np.searchsorted(have[order], ids), len(have) - 1)
            hit = have[order][at] == ids
            out[hit] = v[order][at[hit]]
        return out

    def _advance(self, st: RunState) -> None:
        """Move positions and dashpots over one step dt with the topology frozen.

        With time.tol > 0 (rk2) the step is taken as 2^l equal sub-steps, l = st.level:
        - a sub-step whose error indicator (_difference: the second-order result against its
          first-order predictor, a) exceeds tol is taken again at half the size;
        - the sub-step doubles after st.wait sub-steps in a row with indicator below tol / 5
          (~0.8 tol at twice the size, the indicator being O(h^2)), at one that ends on the
          coarser grid;
        - st.wait doubles (to MAX_WAIT) each time a doubled sub-step fails at once and halves
          when it holds, so a step held back by stability, not accuracy, does not pay a
          rejected try every step;
        - time.gain_adapt: a try over tol (at any level, the floor dt / 2^MAX_LEVEL too) is
          tried again with the cluster gain of the few cells behind it halved, which is kept
          if it helps (_gain_trial).
        Dense clusters need this: there the flow of the other cells (explicit in the multirate
        step, _try) moves a cluster faster than its own drag does, and dt = 0.05 amplifies
        that mode (docs/dynamics.md, "Adaptive sub-steps"). tol = 0: one step dt.
        """
        tol = self.scene.time.tol
        adapt = self.scene.time.gain_adapt
        self.last_max_speed, self.last_substeps = 0.0, 0  # over this step's sub-steps
        t = self.scene.time.at(st.step)
        if adapt:
            self._prune_gain(st)
        if tol <= 0 or self.scene.time.scheme == "euler":
            x1, s1, err = self._try(st, self.dt)
            self._take(st, x1, s1, err, self.dt, t)
            return
        ticks, done, floor = 1 << MAX_LEVEL, 0, True
        while done < ticks:
            lev = st.level
            h = self.dt / (1 << lev)
            x1, s1, err = self._try(st, h)
            # at the floor dt / 2^MAX_LEVEL too, and there also a try within tol that breaks
            # the streak needed to grow: nothing is rejected at the floor, and an undamped
            # cell's indicator, which spikes at every size, held influx 8, c* 10^5 there with
            # every try within tol. (Above the floor that costs more tries than it saves:
            # docs/journal.md, ninth sitting.)
            if adapt and (err > tol or (lev == MAX_LEVEL and 5.0 * err >= tol)):
                x1, s1, err = self._gain_trial(st, h, x1, s1, err)
            if err > tol and lev < MAX_LEVEL:
                if st.grown:  # just doubled, and failed at once: wait longer next time
                    st.wait = min(2 * st.wait, MAX_WAIT)
                st.level, st.streak, st.grown = lev + 1, 0, 0
                self.counts["rejected"] += 1
                continue
            if err > tol and self.warn is not None and not self.tol_warned:
                self.tol_warned = True
                self.warn(f"warning: at t = {self.scene.time.at(st.step):g} the error indicator "
                          f"{err:.3g} a exceeds time.tol = {tol:g} even at dt / {1 << MAX_LEVEL}; "
                          f"taken anyway")
            self._take(st, x1, s1, err, h, t + done * (self.dt / ticks))
            floor = floor and lev == MAX_LEVEL
            done += ticks >> lev
            if st.grown:  # the doubled sub-step held
                st.wait, st.grown = max(1, st.wait // 2), 0
            st.streak = st.streak + 1 if 5.0 * err < tol else 0
            if lev > 0 and st.streak >= st.wait and done % (ticks >> (lev - 1)) == 0:
                st.level, st.streak, st.grown = lev - 1, 0, 1
        self._floor_steps = self._floor_steps + 1 if floor else 0
        if self._floor_steps >= FLOOR_NOTE_STEPS and self.warn is not None and not self.floor_noted:
            self.floor_noted = True
            self.warn(self.note_floor(st, t + self.dt))

    def note_floor(self, st: RunState, t: float) -> str:
        """Return the one-line note on a run held at the floor dt / 2^MAX_LEVEL: how compressed its bonds are.

        A compressed bond (f < 0) has the transverse stiffness f/r < 0 of a compressed rod, and a
        plug of point cells crushed onto a pillar at high damping buckles. Without
        time.compression_explicit the local part's cluster gain speeds that up (docs/dynamics.md,
        "What holds a dense plug"), and the note says to set it.
        """
        rows = st.cells.rows(st.bonds.pairs)
        _, r = C.bond_geometry(st.cells.pos, rows, self.box)
        f = C.tension(r, st.bonds.rest, st.bonds.damper, self.ad.k)
        q = np.bincount(rows.reshape(-1), minlength=st.cells.n)
        comp = float((f < 0).mean()) if len(f) else 0.0
        head = (f"note: at t = {t:g} the step has been at dt / {1 << MAX_LEVEL} for {self._floor_steps} "
                f"steps; {len(f)} bonds, {100.0 * comp:.0f} % compressed")
        if len(f):
            head += f" (lowest tension f = {float(f.min()):.3g} mu a U), up to {int(q.max())} on a cell"
        if comp > 0.5 and self.scene.time.compression_explicit:
            return (head + ": compressed bonds buckle, and the step follows them (docs/dynamics.md, "
                    "\"What holds a dense plug\")")
        if comp > 0.5:
            return (head + ": compressed bonds buckle, and the cluster gain speeds that up; try time."
                    "compression_explicit = true (docs/dynamics.md, \"What holds a dense plug\")")
        return head + ": tools/error_source RUN.h5 names the cells that hold it"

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
                b, f = bond_events(st, brk, form, self.ad, self.box)
                self.pending["broken"] += b
                self.pending["formed"] += f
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

    def _commit(self, st: RunState, x1, s1, err: float, h: float) -> None:
        """Take a tried (sub-)step: new positions and dashpots, its speed and indicator."""
        # NaN and inf fail the comparison too
        if not ((np.abs(x1) < BLOWUP_BOUND).all() and (np.abs(s1) < BLOWUP_BOUND).all()):
            raise BlowUp(self.scene.time.at(st.step), _runaway(st, x1, s1))
        for hook in self.on_commit:
            hook(st, x1, s1, err, h)
        mob = np.flatnonzero(st.cells.state != C.WALL)
        self._speed(st.cells.pos, x1, mob, st, h)
        if self.last_max_speed > self.speed_limit:
            v = np.sqrt(((x1[mob] - st.cells.pos[mob]) ** 2).sum(axis=1)) / h
            i = int(mob[np.argmax(v)])
            raise BlowUp(self.scene.time.at(st.step),
                         f"cell {int(st.cells.ids[i])} at {np.round(st.cells.pos[i], 3).tolist()} "
                         f"moved at {float(v.max()):.3g} a per unit time, beyond time.speed_limit "
                         f"= {self.speed_limit:g}")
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
        gain = self.local_gain(st) if bonds.m and self.multirate else None
        n_sub = self.substeps(st, h, gain)
        self.timers["substeps"] += n_sub
        kept = [{}, {}] if self._tracing(st) else [None, None]
        if n_sub == 1:
            v0, g0 = self.rates(cells, bonds, x0, s0, rows, mob, kept[0])
            x1 = x0.copy()
            x1[mob] += h * v0
            s1 = s0 + h * g0
            if self.scene.time.scheme != "rk2":
                return x1, s1, 0.0
            xe, se = x1, s1
            v1, g1 = self.rates(cells, bonds, x1, s1, rows, mob, kept[1])  # Heun: the trapezoid
            x1 = x0.copy()
            x1[mob] += (0.5 * h) * (v0 + v1)
            s1 = s0 + (0.5 * h) * (g0 + g1)
            x1, err = self._retrace(st, h, x1, xe, s1, se, mob, kept)
            return x1, s1, self._tried(st, h, x1, xe, err)
        gm = np.zeros(cells.n)  # the local part's mobility per cell; 0: wall cells stay put
        gm[mob] = self.mobility * gain[mob]
        back = (gm - self.mobility)[mob, None]  # what the explicit part takes back, per force
        F0, f0 = self.forces(cells, bonds, x0, s0, rows)
        E0 = self.compression_split(x0, rows, f0) if self.scene.time.compression_explicit else None
        u0 = np.zeros_like(x0)
        u0[mob] = self.hydro(cells, x0, F0, mob, kept[0]) - back * F0[mob]
        xp, sp = self._local(rows, bonds, x0, s0, gm, u0, u0, n_sub, h, mob, E0)  # predictor
        Fp, _ = self.forces(cells, bonds, xp, sp, rows)
        u1 = np.zeros_like(x0)
        u1[mob] = self.hydro(cells, xp, Fp, mob, kept[1]) - back * Fp[mob]
        if E0 is not None:
            # the local part moves by gm F_along, not gm F: the explicit part takes back that,
            # which leaves the compressed bonds' rotation at the cells' own mobility (u0 needs
            # nothing: at x0 F_along = F)
            u1[mob] += gm[mob, None] * (Fp[mob] - self.forces_along(bonds, xp, sp, rows, E0)[mob])
        x1, s1 = self._local(rows, bonds, x0, s0, gm, u0, u1, n_sub, h, mob, E0)
        x1, err = self._retrace(st, h, x1, xp, s1, sp, mob, kept)
        return x1, s1, self._tried(st, h, x1, xp, err)

    def _tracing(self, st: RunState) -> bool:
        """Return whether this step keeps its stages' flow for tracer sub-steps (time.tracer_substeps)."""
        tm = self.scene.time
        return (tm.tracer_substeps and tm.tol > 0 and tm.scheme == "rk2" and self.flow is not None
                and not self.wall_adhesion and bool(np.any(st.cells.state == C.FREE)))

    def _retrace(self, st: RunState, h: float, x1, xp, s1, sp, mob, kept):
        """Return (positions (n, 3), error indicator, a) with the free cells re-stepped if only they miss tol.

        Free cells carry no force, so nothing else depends on their path within the step: when
        their indicator alone exceeds time.tol they take k Heun sub-steps of h / k in the flow
        of the step's two stages, linear in time between them (the carriers' Stokeslets, the
        walls' response, the RPY pairs; the base flow as it is), k from their indicator's h^2
        scaling. The step itself stays. Else (or kept is None) x1 and the plain indicator.
        """
        if kept[0] is None:
            return x1, _difference(x1[mob], xp[mob], s1, sp)
        state = st.cells.state[mob]
        free, other = mob[state == C.FREE], mob[state != C.FREE]
        e_free = float(np.sqrt(((x1[free] - xp[free]) ** 2).sum(axis=1)).max()) if len(free) else 0.0
        e_other = _difference(x1[other], xp[other], s1, sp)
        tol = self.scene.time.tol
        if e_free <= tol or e_other > tol:
            return x1, max(e_free, e_other)
        k = min(1 << MAX_LEVEL, int(math.ceil(math.sqrt(2.0 * e_free / tol))))
        t0 = time.perf_counter()
        x = st.cells.pos[free].copy()
        keys = st.cells.ids[free]
        hs, err = h / k, 0.0
        for j in range(k):
            va = self._tracer_velocity(x, kept, j / k, keys)
            xe = x + hs * va
            self._keep_tracers_out(xe)
            vb = self._tracer_velocity(xe, kept, (j + 1) / k, keys)
            xn = x + (0.5 * hs) * (va + vb)
            self._keep_tracers_out(xn)
            err = max(err, float(np.sqrt(((xn - xe) ** 2).sum(axis=1)).max()))
            x = xn
        x1 = x1.copy()
        x1[free] = x
        self.timers["tracer_substeps"] += k
        self.timers["tracers_s"] += time.perf_counter() - t0
        return x1, max(err, e_other)

    def _tracer_velocity(self, x: np.ndarray, kept: list, theta: float, keys) -> np.ndarray:
        """Return the velocity (P, 3) of free cells at x (P, 3), a fraction theta into the step."""
        if self._tracer_rows is None and getattr(self.flow.wallflow, "rows", None) is not None:
            from pbem.bem.wallflow import LocalRows

            self._tracer_rows = LocalRows(self.flow.wallflow, self.flow.wallflow.rows.reuse)
        w = (1.0 - theta, theta)
        u = self.flow.tracer_velocity(x, kept, w, keys, self._tracer_rows)
        none = np.full(len(x), -1, np.int64)
        for k, wk in zip(kept, w):
            if wk != 0.0 and len(k["src"]):
                u += wk * rpy_pair_correction(x, k["src"], k["F"], none, self.radius, self.box)
        return u

    def _keep_tracers_out(self, x: np.ndarray) -> None:
        """Move the tracers x (P, 3) out of the analytic bodies (in place), as the local part does."""
        if self.bodies.analytic and len(x):
            push_out_rows(x, np.arange(len(x), dtype=np.int64), *self.bodies.table, float(self.radius))

    def _tried(self, st: RunState, h: float, x1, xp, err: float) -> float:
        """Call the on_try hooks with a tried step's result and predictor; return err."""
        if self.scene.time.gain_adapt:
            self._last_try = (x1, xp)
        for hook in self.on_try:
            hook(st, h, x1, xp, err)
        return err

    def _speed(self, x0, x1, mob, st: RunState, h: float) -> None:
        """Record the largest cell speed of a (sub-)step h; say once when it is implausibly large.

        Cells are carried by a flow of speed ~|v_inf|; bond forces add F/(6 pi a). At 20 |v_inf|
        and more a cell that reverses its direction every sub-step is an unstable step (the
        dense clusters of docs/dynamics.md); one that keeps its direction is motion (a clogged
        gap's fast channel, a bond's recoil): the cosine with its previous sub-step tells them
        apart, and each gets its own one-line message.
        """
        d = x1[mob] - x0[mob]
        sp = np.sqrt((d * d).sum(axis=1))
        v = float(sp.max()) / h if len(mob) else 0.0
        self.last_max_speed = max(self.last_max_speed, v)
        prev, self._last_moves = self._last_moves, (st.cells.ids[mob], d)
        ref = max(float(np.linalg.norm(self.scene.flow)), 1e-12)
        if v <= 20.0 * ref or self.warn is None or (self.fast_warned and self.moving_warned):
            return
        i = int(np.argmax(sp))
        cid = int(st.cells.ids[mob[i]])
        cos = direction_cosine(d[i], prev, cid)
        if not np.isfinite(cos):
            return  # its previous sub-step is not known (it has just entered, or a restart)
        t = self.scene.time.at(st.step + 1)
        what = f"at t = {t:g} cell {cid} moved at {v:.3g} a per unit time ({v / ref:.0f} |v_inf|)"
        if cos < -0.5 and not self.fast_warned:
            self.fast_warned = True
            tm = self.scene.time
            # below 1/2 the cluster's collective mode is not damped in the stiff limit
            # (cluster_gain); Fig. 7a's dense plug showed it (docs/dynamics.md, "What holds")
            low = (f"; or raise time.cluster_margin ({tm.cluster_margin:g}) to {CLUSTER_MARGIN:g}"
                   if tm.cluster_radius > 0 and tm.cluster_margin < 0.5 else "")
            self.warn(f"warning: {what} and reversed its direction from its previous sub-step "
                      f"(cos {cos:+.2f}): the step is unstable; reduce time.dt or time.tol{low}")
        elif cos >= -0.5 and not self.moving_warned:
            self.moving_warned = True
            self.warn(f"note: {what} in its previous sub-step's direction (cos {cos:+.2f}): a "
                      f"fast flow or a bond's recoil that the step follows, not an instability")

    def _local(self, rows, bonds, x0, s0, gm, u0, u1, n, dt, mob=None, E0=None):
        """Integrate dX/dt = u(t) + gm F(X), dx2/dt = f/c over dt by n Heun sub-steps.

        u(t) (n, 3) is linear from u0 (t = 0) to u1 (t = dt); gm (n,) the local mobility; E0
        (m, 3): the bonds that act along a fixed unit vector (compression_split), 0 for the others.
        With walls, the mobile rows mob are moved out of the bodies after every sub-step
        (walls.push_out_cell, the projection walls.push_out makes between steps): a bonded
        cell pulled onto a pillar then slides along it within the step instead of sinking in
        and being put back at the step's end, a kick that the stiff bonds turned into a
        transient in every following step.
        """
        t0 = time.perf_counter()
        Ly, Lz = (float(self.box[1]), float(self.box[2])) if self.box is not None else (0.0, 0.0)
        push = np.zeros(len(x0), np.bool_)
        if self.bodies.analytic and mob is not None:
            push[mob] = True
        rows = np.ascontiguousarray(rows, np.int64)
        ptr, ends = incidence(rows, len(x0))
        args = (np.ascontiguousarray(x0), np.ascontiguousarray(s0), rows, ptr, ends,
                np.ascontiguousarray(bonds.rest),
                np.zeros((len(bonds.rest), 3)) if E0 is None else np.ascontiguousarray(E0),
                float(self.ad.k), float(self.ad.c), gm, u0, u1, float(dt))
        tail = (Ly, Lz, push, *self.bodies.table, float(self.radius), self.push_margin)
        if self.scene.time.local == "rkc":
            # n Heun sub-steps keep lambda h <= 1, i.e. the spectral radius (<= 2 lambda, by
            # Gershgorin over a cell's bonds) within Heun's stretch [-2, 0]: RKC2 covers the
            # same 2 n with m steps of s stages
            m, st = rkc_plan(2.0 * n, self.scene.time.local_stages)
            x, s = _local_rkc(*args, m, *rkc_coefficients(st), *tail)
            self.timers["local_evals"] += m * st
        else:
            x, s = _local_heun(*args, int(n), *tail)
            self.timers["local_evals"] += 2 * n
        self.timers["bonds_s"] += time.perf_counter() - t0
        return x, s


    def check_stiffness(self, st: RunState) -> None:
        """Warn once when dt exceeds the explicit scheme's stability limit for the densest cell.

        A cell with q bonds relaxes at about lambda = q k / (6 pi a) + k / c; Heun's method
        (and Euler) are stable on the negative real axis for lambda dt <= 2. Only Euler and
        plain Heun get here: rk2 sub-steps stiff bonds (advance).
        """
        q_max, lam = self.stiffness(st)
        if lam * self.dt > 2.0:
            self.stiff_warned = True
            self.warn(f"warning: at t = {self.scene.time.at(st.step):g} a cell has {q_max} bonds: "
                      f"lambda dt = {lam * self.dt:.2f} > 2, beyond the stability limit of the "
                      f"explicit scheme; reduce time.dt below {2.0 / lam:.3g}")


@njit(cache=True, inline="always")
def _keep_out(x, i, x0, near, far2, kinds, par, box, clearance):
    """Move cell i of x out of the bodies once it may be near one (see _local_heun)."""
    if not near[i]:
        d2 = (x[i, 0] - x0[i, 0]) ** 2 + (x[i, 1] - x0[i, 1]) ** 2 + (x[i, 2] - x0[i, 2]) ** 2
        near[i] = d2 >= far2
    if near[i]:
        push_out_cell(x, i, kinds, par, box, clearance)


@njit(cache=True, parallel=True)
def _local_heun(x0, s0, rows, ptr, ends, rest, E0, k, c, gm, u0, u1, dt, n, Ly, Lz, push, kinds,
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
        bond_terms_along(x, s, rows, rest, k, Ly, Lz, E0, T, fa)
        for b in prange(m):
            sa[b] = s[b] + h * dashpot_rate(fa[b], c)
        for i in prange(N):
            gather(T, ptr, ends, i, Fa)
            for c in range(3):
                xa[i, c] = x[i, c] + h * (u0[i, c] + (u1[i, c] - u0[i, c]) * wa + gm[i] * Fa[i, c])
        bond_terms_along(xa, sa, rows, rest, k, Ly, Lz, E0, T, fb)
        for b in prange(m):
            s[b] += (0.5 * h) * (dashpot_rate(fa[b], c) + dashpot_rate(fb[b], c))
        for i in prange(N):
            gather(T, ptr, ends, i, Fb)
            for c in range(3):
                va = u0[i, c] + (u1[i, c] - u0[i, c]) * wa + gm[i] * Fa[i, c]
                vb = u0[i, c] + (u1[i, c] - u0[i, c]) * wb + gm[i] * Fb[i, c]
                x[i, c] += (0.5 * h) * (va + vb)
            if push[i]:
                _keep_out(x, i, x0, near, far2, kinds, par, box, clearance)
    return x, s


@njit(cache=True, inline="always")
def _local_rate(x, s, wt, rows, ptr, ends, rest, E0, k, c, gm, u0, u1, Ly, Lz, T, f, V, G):
    """Fill V (N, 3) with u(wt) + gm F(x, s) and G (m,) with the dashpot rates f / c."""
    bond_terms_along(x, s, rows, rest, k, Ly, Lz, E0, T, f)
    for b in prange(s.shape[0]):
        G[b] = dashpot_rate(f[b], c)
    for i in prange(x.shape[0]):
        gather(T, ptr, ends, i, V)
        for d in range(3):
            V[i, d] = u0[i, d] + (u1[i, d] - u0[i, d]) * wt + gm[i] * V[i, d]


@njit(cache=True, parallel=True)
def _local_rkc(x0, s0, rows, ptr, ends, rest, E0, k, c, gm, u0, u1, dt, n, mu, nu, mut, gt, cc,
               Ly, Lz, push, kinds, par, box, clearance, margin):
    """Return (x (N, 3), s (m,)) after n RKC2 steps (cells.rkc) of dX/dt = u(t) + gm F, dx2/dt = f/c.

    The cells with push[i] are moved out of the bodies at every stage: a stage is a step of up
    to h of a cell whose bonds relax within a fraction of h, and one pulled onto a pillar would
    otherwise reach its unconstrained balance inside it (~h lambda its own sub-step's depth)
    before being put back; at every stage a balance on the body's surface stays one.
    """
    N, m = x0.shape[0], s0.shape[0]
    S = mu.shape[0] - 1
    x, s = x0.copy(), s0.copy()
    xa, sa = x0.copy(), s0.copy()  # Y_{j-2}
    xb, sb = x0.copy(), s0.copy()  # Y_{j-1}
    xc, sc = x0.copy(), s0.copy()  # Y_j
    V0, G0 = np.zeros((N, 3)), np.zeros(m)
    V, G = np.zeros((N, 3)), np.zeros(m)
    T = np.zeros((m, 3))
    f = np.zeros(m)
    near = np.zeros(N, np.bool_)
    for i in prange(N):
        if push[i]:
            near[i] = nearest_body(x0[i, 0], x0[i, 1], x0[i, 2], kinds, par, box)[0] < clearance + margin
    far2 = (0.9 * margin) ** 2
    h = dt / n
    for step in range(n):
        t0 = step / n
        _local_rate(x, s, t0, rows, ptr, ends, rest, E0, k, c, gm, u0, u1, Ly, Lz, T, f, V0, G0)
        for i in prange(N):
            for d in range(3):
                xa[i, d] = x[i, d]
                xb[i, d] = x[i, d] + mut[1] * h * V0[i, d]
            if push[i]:
                _keep_out(xb, i, x0, near, far2, kinds, par, box, clearance)
        for b in prange(m):
            sa[b] = s[b]
            sb[b] = s[b] + mut[1] * h * G0[b]
        for j in range(2, S + 1):
            _local_rate(xb, sb, t0 + cc[j - 1] / n, rows, ptr, ends, rest, E0, k, c, gm, u0, u1, Ly, Lz,
                        T, f, V, G)
            w0, w1, w2 = 1.0 - mu[j] - nu[j], mu[j], nu[j]
            hv, hg = mut[j] * h, gt[j] * h
            for i in prange(N):
                for d in range(3):
                    xc[i, d] = (w0 * x[i, d] + w1 * xb[i, d] + w2 * xa[i, d] + hv * V[i, d]
                                + hg * V0[i, d])
                if push[i]:
                    _keep_out(xc, i, x0, near, far2, kinds, par, box, clearance)
            for b in prange(m):
                sc[b] = w0 * s[b] + w1 * sb[b] + w2 * sa[b] + hv * G[b] + hg * G0[b]
            xa, xb, xc = xb, xc, xa
            sa, sb, sc = sb, sc, sa
        for i in prange(N):
            for d in range(3):
                x[i, d] = xb[i, d]
        for b in prange(m):
            s[b] = sb[b]
    return x, s


def adapted_factor(phi: np.ndarray, since: np.ndarray, step: int) -> np.ndarray:
    """Return the factors (k,) on the cluster gain at step: each set to phi at step since, doubling every GAIN_RECOVER steps after."""
    return np.minimum(1.0, phi * np.exp2((step - since) // GAIN_RECOVER))


def _runaway(st: RunState, x1: np.ndarray, s1: np.ndarray) -> str:
    """Return which cell's position, or which bond's dashpot extension, went past BLOWUP_BOUND first."""
    bad = np.flatnonzero(~(np.abs(x1) < BLOWUP_BOUND).all(axis=1))
    if len(bad):
        i = int(bad[0])
        return (f"cell {int(st.cells.ids[i])} moved to {x1[i].tolist()} ({len(bad)} cell(s) "
                f"beyond {BLOWUP_BOUND:g} a or not finite)")
    b = int(np.flatnonzero(~(np.abs(s1) < BLOWUP_BOUND))[0])
    i, j = (int(v) for v in st.bonds.pairs[b])
    return f"the dashpot extension of bond {i}-{j} became {float(s1[b])!r}"


def direction_cosine(d: np.ndarray, prev, cid: int) -> float:
    """Return the cosine between displacement d (3,) and cell cid's in prev = (ids (m,),
    displacements (m, 3)) of the sub-step before; NaN when prev has no such cell or a zero move."""
    if prev is None:
        return float("nan")
    j = np.flatnonzero(prev[0] == cid)
    if not len(j):
        return float("nan")
    b = prev[1][j[0]]
    nn = float(np.linalg.norm(d) * np.linalg.norm(b))
    return float(d @ b) / nn if nn > 0 else float("nan")


def _difference(x, xp, s, sp) -> float:
    """Return the largest |x - xp| (cell positions, rows) or |s - sp| (dashpots), a.

    Between Heun's result and its Euler predictor (or the multirate step and its predictor
    with the flow frozen at the start) this is the local error estimate of the first-order
    step, O(dt^2): Heun-Euler's embedded pair.
    """
    e = float(np.sqrt(((x - xp) ** 2).sum(axis=1)).max()) if len(x) else 0.0
    return max(e, float(np.abs(s - sp).max())) if len(s) else e



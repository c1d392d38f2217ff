"""Cells and Maxwell bonds against analytic answers and exact properties (docs/dynamics.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pbem.cells import model as C
from pbem.sim.converge import observed_order
from pbem.cells.dynamics import Dynamics
from pbem.cells.flow import CoupledFlow
from pbem.cells.state import initial_state
from pbem.scene import override, parse_scene
from pbem.presets import cluster_scene_raw
from pbem.bem.pointsums import PointSums
from pbem.sim.run import run_dynamic


def bond_scene(k=10.0, c=20.0, r0=2.5, r_ad=3.0, r_det=12.0, dt=0.01, t_end=1.0,
               scheme="rk2", every=None, extra_cells=(), tol=0.0, locate=False):
    """A wall cell at the origin and a cell r0 downstream in uniform flow U = 1 (unbounded).

    Fixed steps dt by default (tol = 0): these tests measure the scheme itself.
    """
    place = [{"position": [0.0, 0.0, 0.0], "state": "wall"},
             {"position": [r0, 0.0, 0.0], "state": "free"}, *extra_cells]
    raw = {"domain": {"flow": [1.0, 0.0, 0.0]},
           "cells": {"radius": 1.0, "place": place},
           "adhesion": {"k": k, "c": c, "r_ad": r_ad, "r_det": r_det},
           "time": {"t_end": t_end, "dt": dt, "scheme": scheme, "tol": tol,
                    "locate_events": locate},
           "output": {"every": every or t_end, "checkpoint_every": t_end}}
    return parse_scene(raw)


def single_bond_exact(t, k, c, r0, a=1.0, U=1.0):
    """Return r(t) of the cell held by one Maxwell bond in uniform flow (two linear ODEs).

    s = r - L0 - x2 obeys ds/dt = U - k s (1/(6 pi a) + 1/c), and dr/dt = U - k s/(6 pi a).
    """
    m = 1.0 / (6 * math.pi * a)
    tau = 1.0 / (k * (m + 1.0 / c))
    s_inf = U * tau
    return r0 + U * t - k * m * s_inf * (t - tau * (1.0 - np.exp(-t / tau)))


def make(scene):
    from pbem.bem.solver import build_green

    flow = CoupledFlow(scene, sums=PointSums(build_green(scene), 1e-8))
    dyn = Dynamics(scene, flow)
    return dyn, initial_state(scene, None, dyn)


def run_steps(dyn, st, n):
    for _ in range(n):
        dyn.integrator.advance(st)
        st.step += 1
        dyn.events(st)


def cell_x(st, cid):
    return st.cells.pos[st.cells.rows(np.array([cid]))[0], 0]


def test_a_fast_cell_is_called_unstable_only_when_it_reverses():
    """The speed message at 20 |v_inf| (U = 1): a cell moving at 30 U in the same direction for
    two sub-steps is motion ('note', cos +1); one that goes back at 30 U is an unstable step
    ('warning', cos -1); each is said once; below 20 U nothing is said."""
    from pbem.cells.step import direction_cosine

    for second, word, cos in ((1.0, "note:", "cos +1.00"), (-1.0, "warning:", "cos -1.00")):
        dyn, st = make(bond_scene())
        it, said = dyn.integrator, []
        it.warn = said.append
        mob = np.array([1])
        x0 = st.cells.pos.copy()
        step = np.zeros_like(x0)
        step[1] = [0.3, 0.0, 0.0]  # 30 a per unit time over h = 0.01
        it._speed(x0, x0 + step, mob, st, 0.01)
        assert said == []  # its previous sub-step is not known yet
        it._speed(x0 + step, x0 + step + second * step, mob, st, 0.01)
        assert len(said) == 1 and said[0].startswith(word) and cos in said[0], said
        it._speed(x0, x0 + step, mob, st, 0.01)  # the same kind again (second * second = 1)
        assert len(said) == 1  # once
    dyn, st = make(bond_scene())
    said = []
    dyn.integrator.warn = said.append
    x0 = st.cells.pos.copy()
    slow = np.zeros_like(x0)
    slow[1] = [0.03, 0.0, 0.0]  # 3 U
    for j in range(3):
        dyn.integrator._speed(x0, x0 + (-1) ** j * slow, np.array([1]), st, 0.01)
    assert said == []
    ids = np.array([5, 7])
    assert direction_cosine(np.array([1.0, 0, 0]), (ids, np.array([[0, 0, 0], [0, 2.0, 0]])), 7) == 0.0
    assert math.isnan(direction_cosine(np.array([1.0, 0, 0]), (ids, np.zeros((2, 3))), 9))


@pytest.mark.parametrize("margin, advice", [(0.3, True), (0.6, False)])
def test_an_unstable_step_with_a_low_cluster_margin_names_it(margin, advice):
    """With the cluster gain below the stiff-limit bound's 1/2 (cluster_gain), the unstable-step
    warning names time.cluster_margin; at the default it does not (docs/dynamics.md)."""
    raw = cluster_raw(0.05, 0.2, 2.0, cluster_radius=4.0)
    raw["time"]["cluster_margin"] = margin
    dyn, st = make(parse_scene(raw))
    it, said = dyn.integrator, []
    it.warn = said.append
    mob = np.flatnonzero(st.cells.state != C.WALL)
    x0 = st.cells.pos.copy()
    step = np.zeros_like(x0)
    step[mob[0]] = [0.3, 0.0, 0.0]  # 30 a per unit time over h = 0.01, then back
    it._speed(x0, x0 + step, mob, st, 0.01)
    it._speed(x0 + step, x0, mob, st, 0.01)
    assert len(said) == 1 and said[0].startswith("warning:"), said
    assert ("raise time.cluster_margin (0.3) to 0.6" in said[0]) == advice, said[0]


class TestSingleBond:
    """A cell held by one bond to a wall cell: creep and break time from the two ODEs."""

    k, c, r0 = 10.0, 20.0, 2.5

    def test_bond_forms_at_start(self):
        dyn, st = make(bond_scene(self.k, self.c, self.r0))
        assert st.bonds.m == 1 and st.bonds.rest[0] == pytest.approx(self.r0)
        assert list(st.cells.state) == [C.WALL, C.BONDED]

    @pytest.mark.slow
    def test_creep_matches_exact(self):
        dt, T = 0.01, 4.0
        dyn, st = make(bond_scene(self.k, self.c, self.r0, dt=dt, t_end=T))
        errs = []
        for _ in range(4):
            run_steps(dyn, st, 100)
            errs.append(abs(cell_x(st, 1) - single_bond_exact(st.step * dt, self.k, self.c, self.r0)))
        # RK2 at dt = 0.01 with tau = 1.59: error ~ (dt/tau)^2 * r ~ 1e-5
        assert max(errs) < 2e-5, errs
        # the dashpot extension: x2 = r - L0 - f/k with f/k -> U tau
        m = 1 / (6 * math.pi)
        tau = 1 / (self.k * (m + 1 / self.c))
        s = cell_x(st, 1) - self.r0 - st.bonds.damper[0]
        assert s == pytest.approx(tau * (1 - math.exp(-T / tau)), rel=1e-4)

    @pytest.mark.slow
    def test_break_time(self):
        from scipy.optimize import brentq

        r_det, dt = 12.0, 0.01
        t_b = brentq(lambda t: single_bond_exact(t, self.k, self.c, self.r0) - r_det, 0.0, 200.0)
        dyn, st = make(bond_scene(self.k, self.c, self.r0, r_det=r_det, dt=dt, t_end=100.0))
        while st.bonds.m and st.step < 10000:
            run_steps(dyn, st, 1)
        t_seen = st.step * dt
        # the break is detected at the end of the first step with r > r_det
        assert t_b <= t_seen + 1e-9 < t_b + dt + 1e-9, (t_b, t_seen)
        assert st.n_detachments == 1 and list(st.cells.state) == [C.WALL, C.FREE]


class TestRK2Order:
    """Observed order of the time stepping against the exact single-bond trajectory."""

    def _error(self, scheme, dt, T=3.0, k=10.0, c=20.0, r0=2.5):
        dyn, st = make(bond_scene(k, c, r0, dt=dt, t_end=T, scheme=scheme))
        run_steps(dyn, st, int(round(T / dt)))
        return abs(cell_x(st, 1) - single_bond_exact(T, k, c, r0))

    # ros2 from dt = 0.1: at 0.2 its error (gamma = 1.7) is still pre-asymptotic (order 1.7)
    @pytest.mark.parametrize("scheme, expected, dt0", [("rk2", 2.0, 0.2), ("ros2", 2.0, 0.1),
                                                       ("imex2", 2.0, 0.1), ("rosw3", 3.0, 0.2),
                                                       ("euler", 1.0, 0.2)])
    def test_order(self, scheme, expected, dt0):
        dts = dt0 * np.array([1.0, 0.5, 0.25])
        errs = np.array([self._error(scheme, dt) for dt in dts])
        rate = observed_order(dts, np.array(errs))
        print(f"{scheme}: dt {dts} errors {errs} observed order {rate:.2f}")
        assert abs(rate - expected) < 0.2, f"observed order {rate:.2f}, expected {expected}"


class TestStiffBond:
    """ros2 on a bond far stiffer than its step: k* = 1e4 (lambda dt = 530 at dt = 1), the exact creep."""

    @pytest.mark.parametrize("scheme", ["ros2", "imex2", "rosw3"])
    @pytest.mark.parametrize("c", [20.0, 1e5])
    def test_creep_at_dt_1(self, c, scheme):
        k, r0, dt, T = 1e4, 2.5, 1.0, 10.0
        dyn, st = make(bond_scene(k, c, r0, dt=dt, t_end=T, scheme=scheme))
        worst = 0.0
        for _ in range(int(T / dt)):
            run_steps(dyn, st, 1)
            worst = max(worst, abs(cell_x(st, 1) - single_bond_exact(st.step * dt, k, c, r0)))
        print(f"k* = {k:g}, c* = {c:g}, dt = {dt}: largest |r - r_exact| {worst:.2e} a")
        assert worst < 1e-3, worst
        assert st.bonds.m == 1


def test_bond_substep_cap_stops_the_run(monkeypatch):
    """A step that would need more than MAX_BOND_SUBSTEPS bond sub-steps is a blow-up (status 3),
    not an endless loop: here the cap is lowered to 2 under the k* = 1000 bond (lambda dt = 2.7)."""
    import pbem.cells.step as S
    from pbem.errors import BlowUp

    monkeypatch.setattr(S, "MAX_BOND_SUBSTEPS", 2.0)
    dyn, st = make(bond_scene(1000.0, 1000.0, 2.5, dt=0.05, t_end=1.0, r_det=1e3))
    with pytest.raises(BlowUp, match=r"1 bonds relaxes at 54\.\d per unit time: 2\.7\d* bond sub-steps"):
        run_steps(dyn, st, 1)


class TestStiffBondRKC:
    """rk2 with its local part by RKC2 (time.local = "rkc") on the k* = 1e4 bond at dt = 1: the exact creep."""

    @pytest.mark.parametrize("c", [20.0, 1e5])
    def test_creep_at_dt_1(self, c):
        k, r0, dt, T = 1e4, 2.5, 1.0, 10.0
        sc = override(bond_scene(k, c, r0, dt=dt, t_end=T), "time.local", "rkc")
        dyn, st = make(sc)
        worst = 0.0
        for _ in range(int(T / dt)):
            run_steps(dyn, st, 1)
            worst = max(worst, abs(cell_x(st, 1) - single_bond_exact(st.step * dt, k, c, r0)))
        # Heun's evaluations for the same stretch: two local integrations per try (predictor and
        # corrector), two evaluations per sub-step
        heun = 4 * dyn.integrator.timers["substeps"]
        evals = dyn.integrator.timers["local_evals"]
        print(f"rkc, c* = {c:g}: largest |r - r_exact| {worst:.2e} a, {evals:g} evaluations "
              f"against Heun's {heun:g}")
        assert worst < 1e-3, worst
        assert evals < heun / 4  # the point of it: ~0.65 s^2 against s


def compressed_chain(k, L0, mid, dt, T, **time):
    """Return (dyn, st, row of the middle cell): a cell at mid (3,) bonded to wall cells at
    x = -2a and 2a in still fluid, its bonds' rest length L0 (c* = 1e6: the dashpots barely creep)."""
    raw = {"domain": {"flow": [0.0, 0.0, 0.0]},
           "cells": {"radius": 1.0,
                     "place": [{"position": [-2.0, 0.0, 0.0], "state": "wall"},
                               {"position": [2.0, 0.0, 0.0], "state": "wall"},
                               {"position": list(mid)}]},
           "adhesion": {"k": k, "c": 1e6, "r_ad": 2.5, "r_det": 12.0},
           "time": {"t_end": T, "dt": dt, **time},
           "output": {"every": T, "checkpoint_every": T}}
    dyn, st = make(parse_scene(raw))
    dyn.events(st)  # the free cell bonds to both wall cells, at their distance
    assert st.bonds.m == 2
    st.bonds.rest[:] = L0
    return dyn, st, st.cells.rows(np.array([2]))[0]


@pytest.mark.parametrize("scheme, local", [("rk2", "heun"), ("rk2", "rkc"), ("ros2", "heun")])
def test_a_compressed_chain_buckles_at_its_linear_rate(scheme, local):
    """A cell between two wall cells 2a either side, its two bonds compressed (rest length 3a,
    f = -k a): its transverse offset y grows as exp(sigma t), sigma = 2 |f| / (6 pi a r), the
    negative transverse stiffness f/r of a compressed bond (dashpots c* = 1e6 barely creep).

    The steps follow the model's own buckling rather than damping it: this is what holds a
    dense plug at high damping at small steps (docs/dynamics.md, "What holds a dense plug").
    """
    k, L0, r0, y0, dt, T = 100.0, 3.0, 2.0, 1e-4, 0.02, 1.0
    dyn, st, mid = compressed_chain(k, L0, (0.0, y0, 0.0), dt, T, scheme=scheme, local=local, tol=0.0)
    run_steps(dyn, st, int(round(T / dt)))
    y = st.cells.pos[mid, 1]
    sigma = 2.0 * k * (L0 - r0) / (6.0 * math.pi * r0)
    rate = math.log(y / y0) / T
    print(f"{scheme}/{local}: growth rate {rate:.4f} against sigma = {sigma:.4f}")
    assert abs(st.cells.pos[mid, 0]) < 1e-12 and abs(st.cells.pos[mid, 2]) < 1e-12
    assert abs(rate / sigma - 1.0) < 0.01, (rate, sigma)
    assert st.bonds.m == 2


@pytest.mark.parametrize("split", [False, True])
@pytest.mark.parametrize("local", ["heun", "rkc"])
def test_the_multirate_step_follows_a_slow_buckling(split, local):
    """The compressed chain at f = -0.1 k a, dt 0.2: lambda h = 2.1 (multirate, 3 bond sub-steps)
    while sigma h = 0.11. With time.compression_explicit the compressed bonds act along their
    start direction in the local part and their rotation is explicit: the same rate, 2|f|/(6 pi a r)."""
    k, L0, r0, y0, dt, T = 100.0, 2.1, 2.0, 1e-4, 0.2, 5.0
    dyn, st, mid = compressed_chain(k, L0, (0.0, y0, 0.0), dt, T, local=local, tol=0.0,
                                    compression_explicit=split)
    assert dyn.integrator.substeps(st) == 3
    run_steps(dyn, st, int(round(T / dt)))
    sigma = 2.0 * k * (L0 - r0) / (6.0 * math.pi * r0)
    rate = math.log(st.cells.pos[mid, 1] / y0) / T
    print(f"split {split}, {local}: growth rate {rate:.5f} against sigma = {sigma:.5f}")
    assert abs(rate / sigma - 1.0) < 0.01, (rate, sigma)


@pytest.mark.parametrize("L0, says", [(3.0, "100 % compressed (lowest tension f = -"),
                                      (1.0, "0 % compressed (lowest tension f = ")])
def test_a_run_held_at_the_floor_says_what_its_bonds_hold(L0, says):
    """After FLOOR_NOTE_STEPS steps in a row at dt / 2^MAX_LEVEL (here forced by time.tol = 1e-12)
    the run says once how compressed its bonds are, and names buckling only when most are."""
    from pbem.cells.step import FLOOR_NOTE_STEPS, MAX_LEVEL

    dyn, st, _ = compressed_chain(100.0, L0, (0.3, 0.2, 0.0), 0.01, 1.0, tol=1e-12)
    said = []
    dyn.integrator.warn = said.append
    run_steps(dyn, st, FLOOR_NOTE_STEPS - 1)
    floor = "the step has been at dt"
    assert st.level == MAX_LEVEL and not [m for m in said if floor in m], said
    run_steps(dyn, st, 5)
    notes = [m for m in said if floor in m]
    assert len(notes) == 1 and f"at dt / {1 << MAX_LEVEL} for {FLOOR_NOTE_STEPS} steps; 2 bonds" in notes[0], said
    assert says in notes[0] and "up to 2 on a cell" in notes[0], notes[0]
    assert ("compressed bonds buckle" in notes[0]) == (L0 > 2.0), notes[0]
    assert ("try time.compression_explicit = true" in notes[0]) == (L0 > 2.0), notes[0]
    assert ("tools/error_source" in notes[0]) == (L0 < 2.0), notes[0]


class TestContact:
    """[cells] contact (ros2): a steric push apart closer than contact_distance, in W's implicit part."""

    @pytest.mark.parametrize("scheme", ["ros2", "imex2", "rosw3"])
    def test_free_pair_separates_to_contact_distance(self, scheme):
        """Two free cells 1a apart in still fluid: they end at d_c = 2a, their centroid fixed (the
        contact forces are equal and opposite, and both cells carry theirs into the flow)."""
        raw = {"domain": {"flow": [0.0, 0.0, 0.0]},
               "cells": {"radius": 1.0, "contact": 1e3,
                         "place": [{"position": [0.0, 0.0, 0.0]}, {"position": [0.6, 0.8, 0.0]}]},
               "adhesion": {"k": 10.0, "c": 20.0, "r_ad": 0.5, "r_det": 12.0},
               "time": {"t_end": 5.0, "dt": 0.1, "scheme": scheme, "tol": 0.0},
               "output": {"every": 5.0, "checkpoint_every": 5.0}}
        dyn, st = make(parse_scene(raw))
        c0 = st.cells.pos.mean(axis=0)
        r = []
        for _ in range(50):
            run_steps(dyn, st, 1)
            r.append(float(np.linalg.norm(st.cells.pos[1] - st.cells.pos[0])))
        assert st.bonds.m == 0
        if scheme == "ros2":
            assert abs(r[-1] - 2.0) < 1e-6, r[-5:]
            assert max(r) < 2.0 + 1e-9, max(r)  # no overshoot past the contact (L-stable)
        else:  # the law's kink at d_c inside a step: these stop a little beyond (no force there)
            assert 2.0 - 1e-9 < r[-1] < 2.05 and r[-1] == r[-2], r[-5:]
        assert np.abs(st.cells.pos.mean(axis=0) - c0).max() < 1e-12

    @pytest.mark.parametrize("scheme", ["ros2", "imex2", "rosw3"])
    @pytest.mark.parametrize("k_c, dt", [(1e3, 0.1), (1e4, 0.5)])
    def test_cell_held_on_wall_cell(self, k_c, dt, scheme):
        """A free cell carried onto a wall cell by U = 1 rests where its own mobility times the
        contact force cancels U (the wall cell carries no force into the flow):
        r = d_c - 6 pi a U / k_c, at lambda dt = k_c dt / (6 pi a) up to 265."""
        raw = {"domain": {"flow": [-1.0, 0.0, 0.0]},
               "cells": {"radius": 1.0, "contact": k_c,
                         "place": [{"position": [0.0, 0.0, 0.0], "state": "wall"},
                                   {"position": [4.0, 0.0, 0.0]}]},
               "adhesion": {"k": 10.0, "c": 20.0, "r_ad": 0.5, "r_det": 12.0},
               "time": {"t_end": 20.0, "dt": dt, "scheme": scheme, "tol": 0.0},
               "output": {"every": 20.0, "checkpoint_every": 20.0}}
        dyn, st = make(parse_scene(raw))
        run_steps(dyn, st, int(round(20.0 / dt)))
        r = float(np.linalg.norm(st.cells.pos[1] - st.cells.pos[0]))
        exact = 2.0 - 6.0 * math.pi / k_c
        print(f"k_c = {k_c:g}, dt = {dt}: r = {r:.9f}, exact {exact:.9f}")
        assert abs(r - exact) < 1e-6, (r, exact)


def test_cell_thrown_upstream_leaves_and_is_said():
    """A free cell carried back through the inlet x = 0 is removed and counted in n_left, once said."""
    from pbem.bem.solver import build_green

    raw = {"domain": {"box": [10.0, 10.0, 10.0], "flow": [-1.0, 0.0, 0.0]}, "ewald": {"tol": 1e-4},
           "cells": {"radius": 1.0, "place": [{"position": [0.55, 5.0, 5.0]}, {"position": [5.0, 5.0, 5.0]}]},
           "adhesion": {"k": 10.0, "c": 20.0, "r_ad": 0.5, "r_det": 12.0},
           "time": {"t_end": 1.0, "dt": 0.1, "tol": 0.0}, "output": {"every": 1.0}}
    scene = parse_scene(raw)
    said = []
    dyn = Dynamics(scene, CoupledFlow(scene, sums=PointSums(build_green(scene), 1e-6)), warn=said.append)
    st = initial_state(scene, None, dyn)
    run_steps(dyn, st, 5)  # x = 0.55 - 0.5 > 0: still in
    assert st.cells.n == 2 and st.n_left == 0
    run_steps(dyn, st, 1)
    assert list(st.cells.ids) == [1] and st.n_left == 1
    assert len(said) == 1 and "cell 0 left the box upstream" in said[0], said


class TestLocatedEvents:
    """time.locate_events: a step split at each break or formation is second order through it.

    References: the single bond's break time t_b from its two ODEs, after which the free
    cell moves at U (x(T) = r_det + U (T - t_b)); and a free cell that drifts onto a wall
    cell from 6.03a upstream, bonds at r_ad at t_f = 3.03 (off the step grid) and then
    follows the same ODEs with U = -1 in its distance to the wall cell.
    """

    # r_det = 4a: the break comes at t_b = 2.2, while the creep still curves (tau = 0.97);
    # at 12a (TestSingleBond) r(t) is linear by then, and the located break exact to rounding
    k, c, r0, r_det, t_f = 10.0, 20.0, 2.5, 4.0, 3.03

    def _t_break(self):
        from scipy.optimize import brentq

        return brentq(lambda t: single_bond_exact(t, self.k, self.c, self.r0) - self.r_det,
                      0.0, 200.0)

    def _break_error(self, dt, locate, T=5.0):
        dyn, st = make(bond_scene(self.k, self.c, self.r0, r_det=self.r_det, dt=dt, t_end=T,
                                  locate=locate))
        run_steps(dyn, st, int(round(T / dt)))
        assert st.bonds.m == 0 and st.n_detachments == 1
        return abs(cell_x(st, 1) - (self.r_det + T - self._t_break())), dyn

    def _formation_error(self, dt, locate, T=5.0):
        r_ad = 3.0
        dyn, st = make(bond_scene(self.k, self.c, r0=-(r_ad + self.t_f), r_ad=r_ad,
                                  r_det=self.r_det, dt=dt, t_end=T, locate=locate))
        assert st.bonds.m == 0
        run_steps(dyn, st, int(round(T / dt)))
        assert st.bonds.m == 1
        exact = -single_bond_exact(T - self.t_f, self.k, self.c, r_ad, U=-1.0)
        return abs(cell_x(st, 1) - exact), dyn, st

    def test_break_time_to_second_order(self):
        t_b = self._t_break()
        errs = []
        for dt in (0.04, 0.02, 0.01):
            _, dyn = self._break_error(dt, True)
            assert dyn.integrator.counts["located"] == 1
            errs.append(abs(dyn.integrator.last_event_time - t_b))
        rate = observed_order(np.array([0.04, 0.02, 0.01]), np.array(errs))
        print(f"break time errors {errs}, observed order {rate:.2f}")
        assert rate > 1.8, f"observed order of the break time {rate:.2f}, expected 2"

    @pytest.mark.parametrize("event", ["break", "formation"])
    def test_order_through_event(self, event):
        dts = np.array([0.2, 0.1, 0.05])
        err = self._break_error if event == "break" else self._formation_error
        located = np.array([err(dt, True)[0] for dt in dts])
        at_end = np.array([err(dt, False)[0] for dt in dts])
        rate, rate_end = observed_order(dts, located), observed_order(dts, at_end)
        print(f"{event}: located {located} order {rate:.2f}; at the step's end {at_end} "
              f"order {rate_end:.2f}")
        assert abs(rate - 2.0) < 0.25, f"observed order {rate:.2f} with located events, expected 2"
        assert located[-1] < at_end[-1]

    def test_two_located_breaks_are_counted_once(self):
        """Two bonds that break at different times, each inside a step: two detachments."""
        extra = [{"position": [0.0, 20.0, 0.0], "state": "wall"},
                 {"position": [2.0, 20.0, 0.0], "state": "free"}]
        dyn, st = make(bond_scene(self.k, self.c, self.r0, r_det=self.r_det, dt=0.1, t_end=5.0,
                                  extra_cells=extra, locate=True))
        assert st.bonds.m == 2
        counted = 0
        for _ in range(50):
            dyn.integrator.advance(st)
            st.step += 1
            counted += dyn.events(st)["broken"]
        assert dyn.integrator.counts["located"] == 2 and st.bonds.m == 0
        assert st.n_detachments == 2 and counted == 2

    def test_formation_rest_length_is_r_ad(self):
        _, dyn, st = self._formation_error(0.1, True)
        assert st.bonds.rest[0] == pytest.approx(3.0, abs=1e-3)
        assert dyn.integrator.last_event_time == pytest.approx(self.t_f, abs=1e-9)  # linear motion: exact
        _, _, st = self._formation_error(0.1, False)
        assert st.bonds.rest[0] < 3.0 - 1e-3  # found at the end of the step past r_ad


class TestSweptBonds:
    """time.swept_bonds: a pair whose straight paths over a step came within r_ad bonds.

    References: the closest approach of two straight paths (elementary), a brute-force search
    over all pairs, and a free cell carried at U past a wall cell at 2.9a, which the
    continuous law bonds and steps of 3 t* straddle.
    """

    def test_closest_approach_is_elementary(self):
        d0 = np.array([[-5.0, 1.0, 0.0], [4.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
        d1 = np.array([[5.0, 1.0, 0.0], [5.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
        assert C.closest_approach(d0, d1) == pytest.approx([1.0, 4.0, 2.0], abs=1e-15)

    def test_swept_pairs_are_the_brute_force_set(self):
        rng = np.random.default_rng(11)
        box = np.array([30.0, 10.0, 10.0])
        n = 300
        pos = rng.uniform([0, 0, 0], box, (n, 3))
        disp = rng.normal(0.0, 0.1, (n, 3))
        fast = rng.random(n) < 0.2
        disp[fast] = rng.normal(0.0, 2.0, (fast.sum(), 3))  # both of swept_pairs' searches
        got = {tuple(p) for p in C.swept_pairs(pos, disp, 3.0, box)}
        i, j = np.triu_indices(n, 1)
        d1 = C.separation(pos[i], pos[j], box)
        d0 = d1 - (disp[j] - disp[i])
        want = (np.linalg.norm(d1, axis=1) > 3.0) & (C.closest_approach(d0, d1) < 3.0)
        assert want.sum() > 20
        assert got == set(zip(i[want].tolist(), j[want].tolist()))
        # only the pairs with an end among a few cells wanted (fewer than the fast ones): those
        # all found, and nothing that is not a swept pair
        among = rng.random(n) < 0.1
        assert 0 < among.sum() < fast.sum()
        some = {tuple(p) for p in C.swept_pairs(pos, disp, 3.0, box, among=among)}
        mine = want & (among[i] | among[j])
        assert mine.sum() > 5 and set(zip(i[mine].tolist(), j[mine].tolist())) <= some <= got

    @pytest.mark.parametrize("swept", [False, True])
    def test_a_grazing_pass_bonds_at_any_step_when_swept(self, swept):
        def run(dt):
            sc = override(bond_scene(r0=50.0, dt=dt, t_end=6.0), "time.swept_bonds", swept)
            dyn, st = make(sc)
            st.cells.pos[1] = [-4.5, 2.9, 0.0]  # free, at U = 1: nearest the wall cell at t = 4.5
            run_steps(dyn, st, int(round(6.0 / dt)))
            return st

        fine = run(0.05)  # the continuous law: bonded
        assert fine.bonds.m == 1
        coarse = run(3.0)  # at t = 3 and 6 the cell is 3.26a off: both ends beyond r_ad
        assert coarse.bonds.m == (1 if swept else 0)
        if swept:  # unstressed at its length at the step's end, as every new bond
            assert coarse.bonds.rest[0] == pytest.approx(math.hypot(1.5, 2.9), abs=1e-12)

    def test_a_pair_found_within_r_ad_bonds_as_without_the_sweep(self):
        """A cell that drifts onto a wall cell (r_ad crossed at t = 3.03): the same bond either way."""
        got = []
        for swept in (False, True):
            sc = override(bond_scene(r0=-6.03, dt=0.2, t_end=5.0), "time.swept_bonds", swept)
            dyn, st = make(sc)
            run_steps(dyn, st, 25)
            assert st.bonds.m == 1
            got.append((st.bonds.rest[0], st.cells.pos[1].copy()))
        assert got[0][0] == got[1][0] and np.array_equal(got[0][1], got[1][1])
        assert got[0][0] < 3.0 - 0.1  # found at the end of the step past r_ad, 0.17a closer


class TestThresholds:
    """Bonds form within r_ad (one of the pair producing EPS) and break beyond r_det."""

    @pytest.mark.parametrize("r0, bonded", [(2.999, True), (3.001, False)])
    def test_formation_radius(self, r0, bonded):
        dyn, st = make(bond_scene(r0=r0, r_ad=3.0))
        assert (st.bonds.m == 1) == bonded

    def test_free_and_wall_pairs_do_not_bond(self):
        extra = [{"position": [0.0, 20.0, 0.0], "state": "free"},
                 {"position": [1.0, 20.0, 0.0], "state": "free"},
                 {"position": [0.0, -20.0, 0.0], "state": "wall"},
                 {"position": [1.0, -20.0, 0.0], "state": "wall"}]
        dyn, st = make(bond_scene(r0=50.0, extra_cells=extra))
        assert st.bonds.m == 0

    def test_bonded_cells_recruit(self):
        # wall - a - b: b is 5 from the wall cell but 2.5 from a. One formation pass per step
        # with the states before it, so a (recruited at t = 0) recruits b in the next pass
        extra = [{"position": [5.0, 0.0, 0.0], "state": "free"}]
        dyn, st = make(bond_scene(r0=2.5, extra_cells=extra))
        assert st.bonds.m == 1 and list(st.cells.state) == [C.WALL, C.BONDED, C.FREE]
        dyn.events(st)
        assert st.bonds.m == 2
        assert [tuple(p) for p in st.bonds.pairs] == [(0, 1), (1, 2)]
        assert np.isin(st.connected, [1, 2]).all() and len(st.connected) == 2

    @pytest.mark.parametrize("pairs, bonded_pair_bonds",
                             [("eps", True), ("free-eps", False), ("wall-path", True)])
    def test_which_pairs_bond(self, pairs, bonded_pair_bonds):
        """Two bonded cells that come within r_ad bond under "eps" and "wall-path" (both are
        joined to a wall), not "free-eps"; capture under all three."""
        from pbem.scene import override

        # wall cells at y = 0 and y = 6, each holding one cell (2.5a and 2.2a off), 5a apart
        extra = [{"position": [0.0, 6.0, 0.0], "state": "wall"},
                 {"position": [2.0, 5.0, 0.0], "state": "free"}]
        sc = override(bond_scene(r0=2.5, extra_cells=extra), "adhesion.pairs", pairs)
        dyn, st = make(sc)
        assert st.bonds.m == 2 and list(st.cells.state) == [C.WALL, C.BONDED, C.WALL, C.BONDED]
        st.cells.pos[3] = [2.5, 2.0, 0.0]  # 2a from cell 1, 4.7a from its wall cell, 3.2a from 0
        dyn.events(st)
        pairs_now = [tuple(p) for p in st.bonds.pairs]
        assert ((1, 3) in pairs_now) == bonded_pair_bonds
        st.cells.add(np.array([[2.5, 1.0, 1.0]]), C.FREE)  # a free cell 1.4a from 1 and 3
        dyn.events(st)
        got = {tuple(p) for p in st.bonds.pairs}
        assert {(1, 4), (3, 4)} <= got and (0, 4) in got  # captured by everything within r_ad

    @pytest.mark.parametrize("pairs, piece_recruits", [("eps", True), ("wall-path", False)])
    def test_a_broken_off_piece_recruits(self, pairs, piece_recruits):
        """A piece that lost its wall (two cells bonded to each other only) captures a free cell
        under "eps" and not under "wall-path"; a wall-connected cell captures under both."""
        from pbem.scene import override

        # wall - 0: cell 1 2.5a off; cells 2, 3 a free pair 40a away, bonded to each other
        extra = [{"position": [40.0, 0.0, 0.0], "state": "free"},
                 {"position": [42.0, 0.0, 0.0], "state": "free"}]
        dyn, st = make(override(bond_scene(r0=2.5, extra_cells=extra), "adhesion.pairs", pairs))
        st.bonds.add(np.array([[2, 3]]), np.array([2.0]))
        C.update_states(st.cells, st.bonds)
        assert list(st.cells.state) == [C.WALL, C.BONDED, C.BONDED, C.BONDED]
        assert list(C.recruiters(st.cells, st.bonds)) == [True, True, False, False]
        st.cells.add(np.array([[41.0, 2.0, 0.0], [2.5, 1.0, 1.0]]), C.FREE)  # ids 4 and 5
        dyn.events(st)
        got = {tuple(p) for p in st.bonds.pairs}
        assert ((2, 4) in got and (3, 4) in got) == piece_recruits
        assert (1, 5) in got and (0, 5) in got

    def test_drop_pairs_is_the_set_difference(self):
        """drop_pairs keeps, in order, exactly the pairs not in the other list (keys distinct)."""
        rng = np.random.default_rng(5)
        next_id = 40
        ij = np.sort(rng.integers(0, next_id + 1, (300, 2)), axis=1)
        ij = ij[ij[:, 0] < ij[:, 1]]
        ids, other = ij[:150], ij[100:]
        assert len(np.unique(C.pair_keys(ij, next_id))) == len({tuple(p) for p in ij})
        keep = C.drop_pairs(ids, other, next_id)
        gone = {tuple(p) for p in other}
        assert [tuple(p) for p in keep] == [tuple(p) for p in ids if tuple(p) not in gone]
        assert C.drop_pairs(ids, other[:0], next_id) is ids

    def test_break_beyond_r_det(self):
        dyn, st = make(bond_scene(r0=2.0, r_ad=3.0, r_det=3.5))
        st.cells.pos[1, 0] = 3.4999
        dyn.events(st)
        assert st.bonds.m == 1
        st.cells.pos[1, 0] = 3.5001
        dyn.events(st)
        assert st.bonds.m == 0 and st.n_detachments == 1 and st.n_shed == 1


def box_scene(t_end=20.0, rate=4.0, dt=0.1, bodies=(), place=(), seed=3, box=(20.0, 10.0, 10.0),
              locate=False, quadrature=None, scheme="rk2", k=10.0, swept=False):
    """A periodic box with influx; scheme "rk2-rkc" is rk2 with time.local = "rkc"."""
    tm = {"scheme": "rk2", "local": "rkc"} if scheme == "rk2-rkc" else {"scheme": scheme}
    raw = {"domain": {"box": list(box), "flow": [1.0, 0.0, 0.0]},
           "ewald": {"tol": 1e-5},
           "cells": {"radius": 1.0, "influx_rate": rate, "seed": seed, "place": list(place)},
           "adhesion": {"k": k, "c": 50.0, "r_ad": 3.0, "r_det": 6.0},
           "time": {"t_end": t_end, "dt": dt, "locate_events": locate, "swept_bonds": swept, **tm},
           "output": {"every": 1.0, "checkpoint_every": 5.0}}
    if quadrature:
        raw["quadrature"] = dict(quadrature)
    if bodies:
        raw["bodies"] = list(bodies)
        raw["mesh"] = {"size": 2.0}
    return parse_scene(raw)


def test_influx_outflow_balance():
    """Cells enter at the stated rate and leave at x = Lx: n = entered - left, n -> rate Lx / U."""
    sc = box_scene(t_end=40.0, rate=4.0)
    dyn, st = make(sc)
    ns = []
    for k in range(40):
        run_steps(dyn, st, 10)
        t = st.step * sc.time.dt
        assert st.n_entered == math.floor(t * 4.0 + 1e-9) + 1
        assert st.cells.n == st.n_entered - st.n_left
        ns.append(st.cells.n)
    # no bodies, no bonds: every cell moves at U = 1, so Lx / U * rate are in the box
    assert np.mean(ns[-10:]) == pytest.approx(80.0, abs=1.0)
    assert (st.cells.pos[:, 0] < 20.0).all() and (st.cells.pos[:, 0] >= 0).all()


@pytest.mark.slow
@pytest.mark.parametrize("scheme,k", [("rk2", 10.0), ("rk2-rkc", 1000.0)])
def test_no_cell_inside_a_pillar(mesh_dir, scheme, k):
    """Cells pulled toward a pillar by bonds stay outside it (centre at least a from the wall);
    rk2-rkc at k* = 1000 (lambda dt = 5.3: an RKC2 step in the local part, pushed at its stages)."""
    from pbem.cells.walls import nearest_wall

    p = {"kind": "pillar", "name": "p", "section": "square", "center": [10.0, 5.0], "side": 4.0}
    sc = box_scene(t_end=2.0, rate=0.0, bodies=[p], box=(20.0, 10.0, 10.0), scheme=scheme, k=k,
                   place=[{"position": [7.0, 5.0, 5.0], "state": "wall"},
                          {"position": [5.0, 5.3, 5.0], "state": "free"}])
    from pbem.cells.flow import build_flow

    solver, flow = build_flow(sc, progress=lambda m: None)
    try:
        dyn = Dynamics(sc, flow)
        st = initial_state(sc, None, dyn)
        for _ in range(20):
            run_steps(dyn, st, 1)
            d, _ = nearest_wall(dyn.bodies.analytic, st.cells.pos[st.cells.state != C.WALL], sc.box)
            assert (d >= 1.0 - 1e-9).all()
        assert st.bonds.m == 1
        if scheme == "rk2-rkc":
            assert dyn.integrator.substeps(st) > 1  # the local part took RKC2 steps
    finally:
        solver.destroy()


def test_the_far_part_of_the_wall_flow_is_timed_as_base_plus_response(mesh_dir):
    """The wall flow's far part at the cells splits into the base grid and the response sum:
    the two timers add up to it, and a stage without cell forces has no response part."""
    p = {"kind": "pillar", "name": "p", "section": "square", "center": [10.0, 5.0], "side": 4.0}
    sc = box_scene(t_end=1.0, rate=0.0, bodies=[p], box=(20.0, 10.0, 10.0))
    from pbem.cells.flow import build_flow

    solver, flow = build_flow(sc, progress=lambda m: None)
    try:
        tgt = np.array([[6.0, 5.0, 5.0], [14.0, 2.0, 3.0], [3.0, 8.0, 7.0]])
        flow.velocity(tgt, tgt[:1], np.array([[1.0, 0.5, 0.0]]), self_index=np.array([0, -1, -1]))
        tm = flow.timers
        assert tm["cell_wall_far_response_s"] > 0
        assert tm["cell_wall_far_base_s"] + tm["cell_wall_far_response_s"] == pytest.approx(
            tm["cell_wall_far_s"], rel=1e-9)
        resp = tm["cell_wall_far_response_s"]
        flow.velocity(tgt, np.zeros((0, 3)), np.zeros((0, 3)))  # tracers only: the base grid
        assert tm["cell_wall_far_response_s"] == resp
        assert tm["cell_wall_far_base_s"] + tm["cell_wall_far_response_s"] == pytest.approx(
            tm["cell_wall_far_s"], rel=1e-9)
    finally:
        solver.destroy()


def _snapshots(path):
    import h5py

    out = {}
    with h5py.File(path, "r") as h:
        for k in sorted(h["snapshots"]):
            g = h["snapshots"][k]
            out[k] = (float(g.attrs["t"]), {n: g[n][()] for n in g})
        ser = {n: h["series"][n][()] for n in h["series"]}
        if "breakoffs" in h:  # compared with the series (issue 22)
            ser.update({f"breakoffs/{n}": h["breakoffs"][n][()] for n in h["breakoffs"]})
    return out, ser


def _assert_same_run(full, half):
    """Assert equal snapshots and series in DIR/run.h5 of two runs; return the series."""
    a, sa = _snapshots(full / "run.h5")
    b, sb = _snapshots(half / "run.h5")
    assert a.keys() == b.keys()
    for k in a:
        assert a[k][0] == b[k][0]
        for n in a[k][1]:
            assert np.array_equal(a[k][1][n], b[k][1][n]), (k, n)
    for n in sa:
        assert np.array_equal(sa[n], sb[n]), n
    return sa


@pytest.mark.slow
@pytest.mark.parametrize("locate, swept", [(False, False), (True, False), (False, True)])
def test_restart_is_bit_for_bit(tmp_path, locate, swept):
    """Stop at t = 10, restart to 20: identical snapshots and series to a run never stopped."""
    place = [{"position": [6.0, 5.0, 5.0], "state": "wall"},
             {"position": [8.0, 3.0, 4.0], "state": "wall"}]
    full = tmp_path / "full"
    half = tmp_path / "half"
    kw = {"place": place, "locate": locate, "swept": swept}
    run_dynamic(box_scene(t_end=20.0, **kw), full, progress=lambda m: None)
    run_dynamic(box_scene(t_end=10.0, **kw), half, progress=lambda m: None)
    run_dynamic(box_scene(t_end=20.0, **kw), half, restart=half / "run.h5",
                progress=lambda m: None)
    sa = _assert_same_run(full, half)
    assert sa["n_bonds"].max() > 0  # the run did exercise bonds
    assert sa["n_detachments"][-1] > 0


@pytest.mark.slow
def test_restart_from_a_compacted_copy_is_bit_for_bit(tmp_path):
    """`pbem compact` keeps series, checkpoint and every 4th snapshot; a restart from it into a
    new folder continues bit for bit as the run never stopped, with the same snapshot numbers."""
    from pbem.cli import main

    place = [{"position": [6.0, 5.0, 5.0], "state": "wall"},
             {"position": [8.0, 3.0, 4.0], "state": "wall"}]
    full, half, cont = tmp_path / "full", tmp_path / "half", tmp_path / "cont"
    run_dynamic(box_scene(t_end=16.0, place=place), full, progress=lambda m: None)
    run_dynamic(box_scene(t_end=9.0, place=place), half, progress=lambda m: None)
    carry = tmp_path / "carry" / "run-small.h5"
    assert main(["compact", str(half / "run.h5"), str(carry), "--every", "4"]) == 0
    a, _ = _snapshots(half / "run.h5")
    b, _ = _snapshots(carry)
    # t = 0, 4, 8 by the rule, and t = 9, the last before the checkpoint at t_end
    assert sorted(t for t, _ in b.values()) == [0.0, 4.0, 8.0, 9.0]
    for k in b:
        assert all(np.array_equal(b[k][1][n], a[k][1][n]) for n in a[k][1])
    run_dynamic(box_scene(t_end=16.0, place=place), cont, restart=carry, progress=lambda m: None)
    f, sf = _snapshots(full / "run.h5")
    c, sc = _snapshots(cont / "run.h5")
    assert set(c) == set(b) | {k for k in f if f[k][0] > 9.0}
    for k in c:
        assert c[k][0] == f[k][0]
        for n in f[k][1]:
            assert np.array_equal(c[k][1][n], f[k][1][n]), (k, n)
    for n in sf:
        assert np.array_equal(sf[n], sc[n]), n
    assert sf["n_bonds"].max() > 0


def test_compact_refuses_bad_input(tmp_path, capsys):
    """A missing source, --every <= 0, or the source as destination: one line, status 2."""
    from pbem.cli import main

    run = tmp_path / "r"
    run_dynamic(box_scene(t_end=2.0), run, progress=lambda m: None)
    src = run / "run.h5"
    before = src.read_bytes()
    assert main(["compact", str(tmp_path / "nope.h5"), str(tmp_path / "x.h5")]) == 2
    assert main(["compact", str(src), str(tmp_path / "x.h5"), "--every", "0"]) == 2
    assert main(["compact", str(src), str(src)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("pbem: error: ") for e in err), err
    assert "--every" in err[1] and "DST" in err[2]
    assert src.read_bytes() == before and not (tmp_path / "x.h5").exists()


def test_restart_with_adaptive_substeps_is_bit_for_bit(tmp_path):
    """The dense cluster with time.tol: a checkpoint mid-way holds the step control too."""
    full, half = tmp_path / "full", tmp_path / "half"
    def scene(t_end):  # the plain multirate step (the default): the sub-steps adapt
        return parse_scene(cluster_raw(0.05, 0.2, t_end, 0.1, 0.5))

    run_dynamic(scene(1.0), full, progress=lambda m: None)
    run_dynamic(scene(0.5), half, progress=lambda m: None)
    run_dynamic(scene(1.0), half, restart=half / "run.h5", progress=lambda m: None)
    sa = _assert_same_run(full, half)
    assert sa["substeps"][sa["t"] > 0.5].max() > 1  # the step control was active after the stop


@pytest.mark.slow
def test_signal_stops_after_a_step_with_a_checkpoint_and_restart_is_bit_for_bit(tmp_path,
                                                                               monkeypatch):
    """SIGINT at step 73 (off the output and checkpoint grids): checkpoint there; resume exact."""
    import os
    import signal

    from pbem.errors import Interrupted

    place = [{"position": [6.0, 5.0, 5.0], "state": "wall"},
             {"position": [8.0, 3.0, 4.0], "state": "wall"}]
    full, cut = tmp_path / "full", tmp_path / "cut"
    run_dynamic(box_scene(t_end=12.0, place=place), full, progress=lambda m: None)
    events = Dynamics.events

    def events_then_signal(self, st):
        ev = events(self, st)
        if st.step == 73:
            os.kill(os.getpid(), signal.SIGINT)
        return ev  # the loop records its break-offs

    monkeypatch.setattr(Dynamics, "events", events_then_signal)
    # the handler in place before the run comes back after it: Python's default, or SIG_IGN
    # when the tests run as a background job of a shell without job control
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(Interrupted) as e:
        run_dynamic(box_scene(t_end=12.0, place=place), cut, progress=lambda m: None)
    assert e.value.signum == signal.SIGINT and e.value.t == pytest.approx(7.3)
    assert e.value.status == 130 and signal.getsignal(signal.SIGINT) is before
    from pbem.output.runfile import read_checkpoint, read_series

    assert int(read_checkpoint(cut / "run.h5")[1]["step"]) == 73
    assert read_series(cut / "run.h5")["t"][-1] == 7.0 and (cut / "run.xdmf").is_file()
    assert not (cut / "summary.json").exists()
    monkeypatch.setattr(Dynamics, "events", events)
    run_dynamic(box_scene(t_end=12.0, place=place), cut, restart=cut / "run.h5",
                progress=lambda m: None)
    sa = _assert_same_run(full, cut)
    assert sa["n_bonds"].max() > 0


@pytest.mark.slow
def test_restart_may_change_the_step_control_and_records_it(tmp_path):
    """time.cluster_radius 0 -> 4 on a restart at t = 0.5: accepted, recorded, takes effect."""
    import json

    from pbem.output.runfile import read_root_attrs

    full, cut = tmp_path / "full", tmp_path / "cut"
    run_dynamic(parse_scene(cluster_raw(0.05, 0.2, 1.0, 0.1, 0.5)), full, progress=lambda m: None)
    run_dynamic(parse_scene(cluster_raw(0.05, 0.2, 0.5, 0.1, 0.5)), cut, progress=lambda m: None)
    run_dynamic(parse_scene(cluster_raw(0.05, 0.2, 1.0, 0.1, 0.5, cluster_radius=4.0)), cut,
                restart=cut / "run.h5", progress=lambda m: None)
    attrs = read_root_attrs(cut / "run.h5")
    assert json.loads(attrs["restarts"]) == [{"t": 0.5, "changed": {"cluster_radius": [0.0, 4.0]}}]
    assert json.loads(attrs["scene_toml"])["time"]["cluster_radius"] == 4.0
    a, sa = _snapshots(full / "run.h5")
    b, sb = _snapshots(cut / "run.h5")
    assert a.keys() == b.keys()
    for k in a:  # identical to the checkpoint, the gain's trajectory after it
        same = np.array_equal(a[k][1]["position"], b[k][1]["position"])
        assert same == (a[k][0] <= 0.5 + 1e-9), (k, a[k][0])


PILLAR = {"kind": "pillar", "name": "p", "section": "square", "center": [10.0, 5.0], "side": 4.0}


@pytest.mark.slow
@pytest.mark.parametrize("scheme,reuse,k", [("rk2", 0.0, 10.0), ("ros2", 0.2, 10.0),
                                            ("rk2-rkc", 0.2, 300.0)])
def test_restart_with_walls_is_bit_for_bit(tmp_path, mesh_dir, scheme, reuse, k):
    """Same with a pillar: LU solves every stage, wall flow, cells pushed out of the pillar; and
    with the near-wall correction memoised per cell (quadrature.cell_reuse), which is kept
    across steps but not in the checkpoint: the memo is a function of the positions alone.
    rk2-rkc at k* = 300: the bonds are stiff enough for RKC2 steps in the local part."""
    place = [{"position": [7.0, 4.0, 2.0], "state": "wall"},
             {"position": [7.0, 6.0, 6.0], "state": "wall"},
             {"position": [5.5, 4.5, 2.5], "state": "free"}]
    kw = dict(rate=4.0, bodies=[PILLAR], place=place, dt=0.1, scheme=scheme, k=k,
              quadrature={"cell_reuse": reuse} if reuse else None)
    full, half = tmp_path / "full", tmp_path / "half"
    run_dynamic(box_scene(t_end=6.0, **kw), full, progress=lambda m: None)
    run_dynamic(box_scene(t_end=3.0, **kw), half, progress=lambda m: None)
    run_dynamic(box_scene(t_end=6.0, **kw), half, restart=half / "run.h5", progress=lambda m: None)
    sa = _assert_same_run(full, half)
    assert sa["n_bonds"].max() > 0
    if scheme == "rk2-rkc":  # the multirate step was active, so RKC2 steps were taken
        import json

        d = json.loads((full / "summary.json").read_text())["dynamics"]
        assert d["local"] == "rkc" and d["mean_bond_substeps"] > 1, d


@pytest.mark.slow
def test_wall_adherent_cells_appendix_a1(own_mesh_dir):
    """A.1 pre-run: n cells stick within r_ad_wall of the pillar, outside it; cached bit for bit."""
    from pbem.cells.flow import build_flow
    from pbem.sim.wallcells import wall_cells
    from pbem.cells.walls import nearest_wall

    raw_sc = box_scene(t_end=1.0, rate=8.0, bodies=[PILLAR], dt=0.1)
    raw = dict(raw_sc.raw)
    raw["cells"] = dict(raw["cells"], wall_adherent=6, wall_adherent_dt=0.2)
    sc = parse_scene(raw)
    solver, flow = build_flow(sc, progress=lambda m: None)
    try:
        p1, src1 = wall_cells(sc, flow, lambda m: None, own_mesh_dir)  # generated, then cached
        p2, src2 = wall_cells(sc, flow, lambda m: None, own_mesh_dir)
    finally:
        solver.destroy()
    assert p1.shape == (6, 3) and src1 == src2 and np.array_equal(p1, p2)
    d, _ = nearest_wall([sc.bodies[0]], p1, sc.box)
    assert (d >= 1.0 - 1e-9).all() and (d <= 1.0 + 1e-9).all(), d  # touching: a <= d <= r_ad_wall


class TestStiffBonds:
    """k* = 1000: lambda dt = 2.7 at dt = 0.05, beyond Heun's limit of 2; the multirate step holds.

    Fixed steps (time.tol = 0); with tol > 0 plain Heun would halve its way to stability too.
    """

    k, c, r0, dt, T = 1000.0, 1000.0, 2.5, 0.05, 3.0

    def _final(self, multirate):
        dyn, st = make(bond_scene(self.k, self.c, self.r0, dt=self.dt, t_end=self.T, r_det=1e3))
        dyn.integrator.multirate = multirate
        assert dyn.integrator.substeps(st) == (3 if multirate else 1)
        run_steps(dyn, st, int(round(self.T / self.dt)))
        return cell_x(st, 1)

    def test_plain_heun_is_unstable(self):
        exact = single_bond_exact(self.T, self.k, self.c, self.r0)
        assert abs(self._final(False) - exact) > 1.0  # the oscillation has grown by ~1e10

    def test_multirate_matches_exact(self):
        exact = single_bond_exact(self.T, self.k, self.c, self.r0)
        assert abs(self._final(True) - exact) < 1e-3 * exact


def cluster_raw(dt, tol, t_end, every=None, checkpoint=None, cluster_radius=0.0):
    """40 free cells within 1.5a of a wall cell at the origin, in uniform flow (unbounded)."""
    return cluster_scene_raw(dt=dt, tol=tol, t_end=t_end, every=every, checkpoint_every=checkpoint,
                             cluster_radius=cluster_radius)


@pytest.mark.slow
class TestDenseCluster:
    """40 cells within 1.5a, bonded to each other and to a wall cell, in uniform flow (unbounded).

    The cluster's collective mobility is ~20 times a cell's own. The plain multirate step
    (time.cluster_radius = 0, the default) takes the other cells' flow explicitly and diverges at
    dt = 0.05, as the paper run did at t* ~ 537 (docs/journal.md). Two remedies must each
    stay on the converged trajectory (fixed dt = 0.05 / 32, plain): the adaptive sub-steps of
    time.tol = 0.2a to within tol, and the cluster gain with fixed steps to within 0.1a.
    """

    T = 2.0

    def _run(self, dt, tol, cluster_radius=0.0, T=None, scheme="rk2", local="heun"):
        T = T or self.T
        raw = cluster_raw(dt, tol, T, cluster_radius=cluster_radius)
        raw["time"].update(scheme=scheme, local=local)
        dyn, st = make(parse_scene(raw))
        run_steps(dyn, st, int(round(T / dt)))
        return st, dyn

    @classmethod
    def reference(cls, T=None):
        T = T or cls.T
        refs = cls.__dict__.get("_refs", {})
        if T not in refs:
            st, _ = cls._run(cls, 0.05 / 32, 0.0, 0.0, T)
            assert st.bonds.m == 40 * 41 // 2  # every pair came within r_ad
            refs[T] = st.cells.pos
            cls._refs = refs
        return refs[T]

    def test_plain_fixed_steps_diverge(self):
        """Plain multirate rk2 at fixed dt = 0.05 is unstable here: the run stops (time.speed_limit)."""
        from pbem.errors import BlowUp

        with pytest.raises(BlowUp, match="beyond time.speed_limit = 1000"):
            self._run(0.05, 0.0, cluster_radius=0.0)

    @pytest.mark.parametrize("scheme", ["ros2", "imex2", "rosw3"])
    def test_implicit_fixed_steps_hold(self, scheme):
        """ros2, imex2 and rosw3 with the cluster gain hold the dense cluster at fixed dt = 0.05 (rk2
        without it diverges)."""
        st, dyn = self._run(0.05, 0.0, cluster_radius=4.0, scheme=scheme)
        err = np.abs(st.cells.pos - self.reference()).max()
        print(f"{scheme}, gain, fixed dt = 0.05: error {err:.3g} a")
        assert err < 0.1, err

    def test_adaptive_steps_hold(self):
        st, dyn = self._run(0.05, 0.2, cluster_radius=0.0)
        err = np.abs(st.cells.pos - self.reference()).max()
        print(f"adaptive: {dyn.integrator.counts['steps']} sub-steps for 40 steps, "
              f"{dyn.integrator.counts['rejected']} rejected, error {err:.3g} a")
        assert err < 0.2, err
        assert dyn.integrator.counts["rejected"] > 0 and dyn.integrator.counts["steps"] > 40

    @pytest.mark.parametrize("local", ["heun", "rkc"])
    def test_cluster_gain_holds_fixed_steps(self, local):
        st, dyn = self._run(0.05, 0.0, cluster_radius=4.0, local=local)
        err = np.abs(st.cells.pos - self.reference()).max()
        print(f"gain, local part by {local}: error {err:.3g} a, "
              f"{dyn.integrator.timers['local_evals']:g} local evaluations")
        assert err < 0.1, err

    def test_cluster_gain_order(self):
        """The gain's step converges at order >= 1 here (stiff modes: order reduction from 2)."""
        T = 0.5
        dts = np.array([0.05, 0.025, 0.0125])
        errs = [np.abs(self._run(dt, 0.0, 4.0, T)[0].cells.pos - self.reference(T)).max()
                for dt in dts]
        rate = observed_order(dts, np.array(errs))
        print(f"cluster gain: dt {dts} errors {errs} observed order {rate:.2f}")
        assert rate > 1.0, f"observed order {rate:.2f} < 1 (errors {errs})"


def _adaptive_cluster(tol=0.2):
    """The dense cluster with time.gain_adapt and the cluster gain, after its first step (all bonded)."""
    raw = cluster_raw(0.05, tol, 2.0, cluster_radius=4.0)
    raw["time"]["gain_adapt"] = True
    dyn, st = make(parse_scene(raw))
    run_steps(dyn, st, 1)
    assert (st.cells.state == C.BONDED).sum() == 40
    return dyn, st


def test_adaptive_gain_tries_the_few_cells_behind_a_rejection_keeps_what_helps_and_recovers():
    """time.gain_adapt (cells.step): a try over tol whose indicator comes from 1-3 bonded cells
    (above half of it) is tried again with their factor halved, and halved again (to 1/8 at
    least) until the retry's indicator is below GAIN_KEEP of the first's: kept; if none is, all
    undone, and those cells are not tried for GAIN_RECOVER steps. More cells, or free ones, are
    not tried. A factor doubles every GAIN_RECOVER steps after it was set; the local gain stays
    >= CLUSTER_MARGIN."""
    from pbem.cells.step import CLUSTER_MARGIN, GAIN_KEEP, GAIN_RECOVER, adapted_factor

    dyn, st = _adaptive_cluster()
    it = dyn.integrator
    x, s = st.cells.pos.copy(), st.bonds.damper.copy()
    retry = {"errs": [], "n": 0}

    def fake_try(state, h):  # the retries' indicators, in turn (the last one repeated)
        retry["n"] += 1
        e = retry["errs"]
        return x, s, (e.pop(0) if len(e) > 1 else e[0])

    it._try = fake_try

    def over(rows, *errs):  # a try with indicator 1a, from the cells rows; the others at 0.4a
        xp = x + [0.0, 0.4, 0.0]
        xp[list(rows)] = x[list(rows)] + [1.0, 0.0, 0.0]
        it._last_try = (x, xp)
        retry["errs"] = list(errs)
        return it._gain_trial(st, 0.05, x, s, 1.0)[2]

    rows = [3, 7]
    ids = st.cells.ids[rows]
    g = it.cluster_gain(st)
    assert np.all(g[rows] / 8 > CLUSTER_MARGIN)  # the factor's floor binds first
    keep = 0.5 * GAIN_KEEP
    for want in (0.5, 0.25, 0.125):
        assert over(rows, keep) == keep  # kept at the first halving: the retry is taken
        assert sorted(st.gain_ids) == sorted(ids) and np.all(st.gain_phi == want), st.gain_phi
    before = (st.gain_ids.copy(), st.gain_phi.copy(), retry["n"])
    assert over(rows, 0.0) == 1.0  # at the floor a halving changes nothing: not tried
    assert over([1, 2, 4, 5], 0.0) == 1.0  # four cells: a cluster's mode, not tried
    st.cells.state[9] = C.FREE
    assert over([9], 0.0) == 1.0  # a free cell carries no gain
    st.cells.state[9] = C.BONDED
    assert np.array_equal(st.gain_ids, before[0]) and np.array_equal(st.gain_phi, before[1])
    assert retry["n"] == before[2]
    phi = it.gain_factors(st)
    assert np.all(phi[rows] == 0.125) and np.all(np.delete(phi, rows) == 1.0)
    assert np.array_equal(it.local_gain(st), np.maximum(CLUSTER_MARGIN, g * phi))
    # helps only at the second halving: kept there, two tries
    n0 = retry["n"]
    assert over([13], 0.9, keep) == keep and retry["n"] == n0 + 2 and it.gain_factors(st)[13] == 0.25
    # no halving helps: all three tried, all undone, the cell refused for GAIN_RECOVER steps
    n0 = retry["n"]
    assert g[11] / 8 > CLUSTER_MARGIN
    assert over([11], 0.9) == 1.0 and retry["n"] == n0 + 3
    assert it.gain_factors(st)[11] == 1.0 and np.array_equal(np.delete(it.gain_factors(st), 13),
                                                             np.delete(phi, 13))
    assert over([11], 0.0) == 1.0 and retry["n"] == n0 + 3  # refused: not tried
    assert it.counts["gain_refused"] == 1 and it.counts["gain_lowered"] == 7
    s_ref = st.step
    st.step = s_ref + GAIN_RECOVER - 1
    it._prune_gain(st)
    assert over([11], 0.0) == 1.0 and retry["n"] == n0 + 3
    st.step = s_ref + GAIN_RECOVER
    it._prune_gain(st)
    assert over([11], 0.0) == 0.0 and it.gain_factors(st)[11] == 0.5  # tried again, kept
    # the schedule: 1/8 set at step s is 1/4 from s + R, 1/2 from s + 2R, 1 from s + 3R
    s0 = int(st.gain_step[st.gain_ids == ids[0]][0])
    got = [float(adapted_factor(np.array([0.125]), np.array([s0]), s0 + d)[0])
           for d in (GAIN_RECOVER - 1, GAIN_RECOVER, 2 * GAIN_RECOVER, 3 * GAIN_RECOVER - 1, 3 * GAIN_RECOVER)]
    assert got == [0.125, 0.25, 0.5, 0.5, 1.0]
    st.step = st.step + 3 * GAIN_RECOVER
    it._prune_gain(st)
    assert len(st.gain_ids) == len(st.gain_phi) == len(st.gain_step) == 0


def test_adaptive_gain_is_tried_on_tries_over_tol_and_at_the_floor_on_those_that_break_the_streak():
    """time.gain_adapt: _advance calls the gain trial after a try over tol, and at the floor
    dt/64 after one within tol that breaks the streak needed to grow (indicator >= tol/5); not
    after one below tol/5, nor above the floor within tol."""
    from pbem.cells.step import MAX_LEVEL

    dyn, st = _adaptive_cluster(tol=0.2)
    it = dyn.integrator
    x, s = st.cells.pos.copy(), st.bonds.damper.copy()
    calls = []
    it._gain_trial = lambda state, h, x1, s1, err: (calls.append(h), (x1, s1, err))[1]

    def step(level, err):
        calls.clear()
        st.level, st.streak, st.wait, st.grown = level, 0, 64, 0
        it._try = lambda state, h: (x.copy(), s.copy(), err)
        it._advance(st)
        st.step += 1
        return len(calls)

    assert step(MAX_LEVEL, 0.1) == 1 << MAX_LEVEL  # at the floor, within tol, >= tol/5: each sub-step
    assert step(MAX_LEVEL, 0.01) == 0  # below tol/5: the streak goes on
    assert step(2, 0.1) == 0 and step(0, 0.1) == 0  # above the floor within tol
    # over tol at every size: tried at each level as it is rejected (0-5), then at each of
    # the 64 sub-steps taken anyway at the floor
    assert step(0, 0.3) == MAX_LEVEL + (1 << MAX_LEVEL) and st.level == MAX_LEVEL


@pytest.mark.slow
def test_a_lowered_gain_changes_the_split_not_the_trajectory():
    """The dense cluster at fixed dt = 0.05 with the cluster gain, three cells' factor at 1/8 (the
    floor) from the first step: still on the converged trajectory (TestDenseCluster's reference,
    dt = 0.05 / 32) to 0.1a, as with the plain gain; the explicit part takes back what the local
    part's mobility leaves out. time.tol 10a: no rejection, so the factors stay."""
    dyn, st = _adaptive_cluster(tol=10.0)
    st.gain_ids = st.cells.ids[[0, 13, 27]].copy()
    st.gain_phi = np.full(3, 0.125)
    st.gain_step = np.full(3, st.step, np.int64)
    run_steps(dyn, st, int(round(TestDenseCluster.T / 0.05)) - 1)
    assert len(st.gain_ids) == 3 and dyn.integrator.counts["rejected"] == 0
    err = np.abs(st.cells.pos - TestDenseCluster.reference()).max()
    print(f"three gains at 1/8: error {err:.3g} a")
    assert err < 0.1, err


@pytest.mark.slow
def test_restart_with_adaptive_gain_is_bit_for_bit(tmp_path):
    """time.gain_adapt: the lowered gains are in the checkpoint, so a run stopped at t = 10 and
    restarted to 20 equals the run never stopped (dt 0.5 under tol 0.05: rejections on few cells)."""
    import json

    from pbem.output.runfile import read_checkpoint

    place = [{"position": [6.0, 5.0, 5.0], "state": "wall"},
             {"position": [8.0, 3.0, 4.0], "state": "wall"}]

    def scene(t_end):
        sc = box_scene(t_end=t_end, place=place, dt=0.5)
        for key, v in (("time.tol", 0.05), ("time.cluster_radius", 4.0), ("time.gain_adapt", True)):
            sc = override(sc, key, v)
        return sc

    full, half = tmp_path / "full", tmp_path / "half"
    run_dynamic(scene(20.0), full, progress=lambda m: None)
    run_dynamic(scene(10.0), half, progress=lambda m: None)
    arrays, _ = read_checkpoint(half / "run.h5")
    assert len(arrays.get("gain_ids", ())) > 0  # the restart has lowered gains to carry
    run_dynamic(scene(20.0), half, restart=half / "run.h5", progress=lambda m: None)
    _assert_same_run(full, half)
    d = json.loads((full / "summary.json").read_text())["dynamics"]
    assert d["gain_adapt"] and d["gains_lowered"] > 0, d


def test_pair_mobility_is_rpy():
    """Stokeslet + rpy_pair_correction: RPY inside 2a, RPY with its a^2 term to 8a, Stokeslet from 12a."""
    from pbem.cells.rpy import rpy_pair_correction

    a, F = 1.0, np.array([[0.3, -1.0, 0.7]])
    e = np.array([1.0, 2.0, -2.0]) / 3.0
    for r in (1e-4, 0.3, 1.0, 1.9, 2.1, 3.0, 7.99, 12.0, 13.5):
        tgt = np.array([[5.0, 5.0, 5.0]]) + r * e
        u = rpy_pair_correction(tgt, np.array([[5.0, 5.0, 5.0]]), F, np.array([-1]), a, None)
        ef = e @ F[0]
        oseen = (F[0] + ef * e) / (8 * math.pi * r)
        if r < 2 * a:
            rpy = ((1 - 9 * r / (32 * a)) * F[0] + 3 * r / (32 * a) * ef * e) / (6 * math.pi * a)
        else:
            rpy = ((1 + 2 * a * a / (3 * r * r)) * F[0] + (1 - 2 * a * a / (r * r)) * ef * e) / (8 * math.pi * r)
        if r <= 8 * a:
            want = rpy - oseen
        elif r >= 12 * a:
            want = np.zeros(3)
        else:
            continue
        assert np.allclose(u[0], want, rtol=1e-9, atol=1e-12), r
    # a self pair is left to the point sum (periodic images only)
    assert not rpy_pair_correction(np.zeros((1, 3)), np.zeros((1, 3)), F, np.array([0]), a, None).any()


@pytest.mark.parametrize("box", [None, (175.0, 50.0, 50.0), (30.0, 20.0, 26.0)])
def test_pair_correction_sums_every_pair_once(box):
    """The cell-list sum equals a brute-force sum over all (target, source) pairs, min image,
    with self pairs left out (boxes with >= 3 and with fewer cells per axis, and free space)."""
    from pbem.cells.rpy import rpy_pair_correction

    rng = np.random.default_rng(4)
    L = np.array(box) if box is not None else np.array([40.0, 30.0, 30.0])
    src = rng.uniform(0, 1, (150, 3)) * L
    tgt = np.vstack([src[:40], rng.uniform(-0.2, 1.2, (60, 3)) * L])
    F = rng.standard_normal((150, 3))
    si = np.full(100, -1)
    si[:40] = np.arange(40)
    u = rpy_pair_correction(tgt, src, F, si, 1.0, box)
    want = np.zeros((100, 3))
    for j in range(150):  # one source at the origin, all targets at their min-image offsets
        d = tgt - src[j]
        if box is not None:
            d -= L * np.rint(d / L)
        v = rpy_pair_correction(d, np.zeros((1, 3)), F[j][None], np.full(100, -1), 1.0, None)
        v[si == j] = 0.0
        want += v
    assert np.abs(u - want).max() < 1e-12 * np.abs(want).max()
    assert np.abs(want).max() > 0


@pytest.mark.slow
def test_dense_cluster_mobility_is_positive_definite():
    """300 cells in a ball of radius 5a (free space): RPY pairs keep the mobility SPD.

    With the paper's Stokeslet beyond 2a (RPY only inside) the same cluster is indefinite:
    the a^2 term matters at these densities (docs/journal.md, "Dense clusters").
    """
    rng = np.random.default_rng(3)
    pts = rng.standard_normal((300, 3))
    pts *= (5.0 * rng.random(300) ** (1 / 3) / np.linalg.norm(pts, axis=1))[:, None]
    sc = parse_scene({"domain": {"flow": [1.0, 0.0, 0.0]}, "cells": {"radius": 1.0},
                      "adhesion": {"k": 1.0, "c": 1.0, "r_ad": 1.0, "r_det": 2.0},
                      "time": {"t_end": 1.0, "dt": 0.5}, "output": {"every": 1.0, "checkpoint_every": 1.0}})
    dyn, _ = make(sc)
    M = dyn.coupled_mobility(pts)
    eig = np.linalg.eigvalsh(0.5 * (M + M.T)) * 6 * math.pi
    assert np.abs(M - M.T).max() < 1e-9 and eig.min() > 0.0, eig.min()
    # the paper's pair term beyond 2a (all pairs here are within 10a < 12a: subtract it all)
    d = pts[:, None, :] - pts[None, :, :]
    r = np.linalg.norm(d, axis=2)
    far = r >= 2.0
    assert r.max() < 8.0 * 1.25 + 1e-9
    rs = np.where(r > 0, r, 1.0)
    e = d / rs[..., None]
    x = np.clip((r - 8.0) / 4.0, 0.0, 1.0)
    fax = np.where(far, (1 - x * x * (3 - 2 * x)) * (2.0 / 3.0) / (8 * math.pi * rs ** 3), 0.0)
    T = fax[..., None, None] * (np.eye(3) - 3 * e[..., :, None] * e[..., None, :])
    M0 = M - T.transpose(0, 2, 1, 3).reshape(900, 900)
    assert np.linalg.eigvalsh(0.5 * (M0 + M0.T)).min() * 6 * math.pi < -0.5


def _mobility(scene, pos):
    from pbem.cells.flow import build_flow

    solver, flow = build_flow(scene, progress=lambda m: None)
    try:
        return Dynamics(scene, flow).coupled_mobility(np.asarray(pos, float))
    finally:
        if solver is not None:
            solver.destroy()


def test_mobility_single_cell_periodic_is_hasimoto():
    """One point force in a cubic periodic box: M = (1 - 2.837297 a/L)/(6 pi a) I (Hasimoto 1959)."""
    sc = box_scene(box=(10.0, 10.0, 10.0))
    M = _mobility(sc, [[3.0, 4.0, 5.0]])
    want = (1.0 - 2.837297 / 10.0) / (6.0 * math.pi)
    assert np.allclose(M, want * np.eye(3), rtol=0, atol=2e-5 * want), M / want


def test_mobility_is_symmetric_positive_definite_away_from_walls(mesh_dir):
    """Cells two mesh sizes or more from a pillar: the coupled mobility is SPD (as Stokes' is)."""
    sc = box_scene(bodies=[PILLAR])  # pillar x in [8, 12], y in [3, 7]; mesh.size 2
    pos = [[4.0, 5.0, 5.0], [5.5, 5.5, 2.0], [16.0, 5.0, 5.0], [10.0, 1.0 - 0.5, 5.0]]
    M = _mobility(sc, pos)
    asym = np.abs(M - M.T).max() / np.abs(M).max()
    eig = np.linalg.eigvalsh(0.5 * (M + M.T))
    m_self = 1.0 / (6.0 * math.pi)
    assert asym < 0.02, asym
    assert eig.min() > 0.2 * m_self, eig / m_self


@pytest.mark.slow
def test_mobility_is_positive_definite_touching_walls(mesh_dir):
    """Cells touching the pillar (centre a from the face, mesh.size 2a): SPD with the blob coupling.

    The paper's point coupling (cell_blob = 0) is indefinite here (smallest eigenvalue about
    -0.23 of the self-mobility), which shows the configuration is the hard case.
    """
    from pbem.scene import override

    sc = box_scene(bodies=[PILLAR])
    pos = [[7.0, 5.0, 5.0], [6.9, 4.0, 5.0], [7.0, 3.5, 2.0], [10.0, 2.0, 5.0]]
    m_self = 1.0 / (6.0 * math.pi)
    M = _mobility(sc, pos)
    eig = np.linalg.eigvalsh(0.5 * (M + M.T))
    asym = np.abs(M - M.T).max() / np.abs(M).max()
    # measured at the default cell_blob = 0.5 (with RPY pairs): smallest eigenvalue 0.017, asymmetry 0.055
    assert eig.min() > 0.0 and asym < 0.08, (eig / m_self, asym)
    M0 = _mobility(override(sc, "quadrature.cell_blob", 0.0), pos)
    assert np.linalg.eigvalsh(0.5 * (M0 + M0.T)).min() < -0.1 * m_self


def test_compiled_push_out_matches_numpy():
    """walls.push_out_rows (the sub-steps' projection) = walls.push_out, with periodic images."""
    from pbem.cells.walls import body_table, nearest_wall, push_out, push_out_rows

    raw = {"domain": {"box": [20.0, 10.0, 10.0], "flow": [1.0, 0.0, 0.0]},
           "bodies": [PILLAR, {"kind": "pillar", "name": "c", "section": "circle",
                               "center": [1.0, 8.0], "radius": 1.5},
                      {"kind": "sphere", "name": "s", "center": [17.0, 2.0, 9.0], "radius": 1.2}]}
    sc = parse_scene(raw)
    rng = np.random.default_rng(4)
    p = rng.uniform(0.0, 1.0, (4000, 3)) * np.array(sc.box)
    p[:8] = [[10.0, 5.0, 1.0], [12.0, 7.0, 3.0], [1.0, 8.0, 0.0], [17.0, 2.0, 9.0],
             [-1.0, 5.0, 2.0], [19.5, 9.5, 0.1], [21.0, 8.0, 5.0], [10.0, 3.0, 4.0]]
    ref, n_ref = push_out(sc.bodies, p, sc.box, 1.0)
    q = p.copy()
    rows = np.arange(0, len(p), 2)  # only these move
    n = push_out_rows(q, rows, *body_table(sc.bodies), np.array(sc.box, float), 1.0)
    assert np.allclose(q[rows], ref[rows], rtol=0, atol=1e-12)
    assert np.array_equal(q[1::2], p[1::2])
    assert n == push_out(sc.bodies, p[rows], sc.box, 1.0)[1] and n > 50 and n_ref > 2 * n - 50
    assert nearest_wall(sc.bodies, q[rows], sc.box)[0].min() >= 1.0 - 1e-9


def test_cells_stay_out_of_walls_within_a_step(mesh_dir):
    """The multirate step's local part keeps mobile cells out of a pillar at every sub-step.

    A cell bonded to a wall cell on the upstream face is driven into the face at 20 U (the
    flow term of the local part, frozen): without walls.push_out after every sub-step it
    would end 0.9a inside; it must end touching the face.
    """
    from pbem.cells.flow import build_flow
    from pbem.cells.walls import nearest_wall

    place = [{"position": [7.0, 5.0, 5.0], "state": "wall"},   # on the face x = 8
             {"position": [6.9, 6.5, 5.0], "state": "free"}]   # 1.1a from it
    sc = parse_scene(dict(box_scene(t_end=1.0, rate=0.0, dt=0.05, bodies=[PILLAR],
                                    place=place).raw))
    solver, flow = build_flow(sc, progress=lambda m: None)
    try:
        dyn = Dynamics(sc, flow)
        st = initial_state(sc, None, dyn)
        assert st.bonds.m == 1
        rows = st.cells.rows(st.bonds.pairs)
        mob = np.flatnonzero(st.cells.state != C.WALL)
        gm = np.where(st.cells.state != C.WALL, dyn.integrator.mobility, 0.0)
        u = np.zeros((st.cells.n, 3))
        u[mob, 0] = 20.0
        x, s = dyn.integrator._local(rows, st.bonds, st.cells.pos, st.bonds.damper, gm, u, u, 10, 0.05, mob)
    finally:
        solver.destroy()
    d, _ = nearest_wall([sc.bodies[0]], x[mob], sc.box)
    assert abs(d[0] - 1.0) < 1e-9, d  # touching the face, not inside it


def _sub_step_inputs(n_cells, n_bonds, seed, box):
    """Random cells (outside a 4a pillar at (10, 5)), bonds between near pairs, and flow terms."""
    from pbem.cells.walls import nearest_wall

    rng = np.random.default_rng(seed)
    L = np.array(box)
    pos = rng.uniform(0.0, 1.0, (4 * n_cells, 3)) * L
    pos = pos[nearest_wall(parse_scene({"domain": {"box": list(box)},
                                        "bodies": [PILLAR]}).bodies, pos, box)[0] > 1.0][:n_cells]
    d = pos[None] - pos[:, None]
    d -= L * np.rint(d / L)
    i, j = np.nonzero(np.triu(np.einsum("ijk,ijk->ij", d, d) < 9.0, 1))
    pick = rng.permutation(len(i))[:n_bonds]
    rows = np.stack([i[pick], j[pick]], axis=1)
    bonds = C.BondSet(rows.copy(), rng.uniform(0.5, 2.5, len(rows)), rng.uniform(-0.3, 0.3, len(rows)))
    u0 = rng.normal(0.0, 20.0, pos.shape)
    return pos, rows, bonds, u0, u0 + rng.normal(0.0, 5.0, pos.shape)


def test_sub_steps_net_forces_are_the_bond_sum():
    """The compiled local part (gathered per cell) = one Heun step with cells.net_forces."""
    box = (20.0, 10.0, 10.0)
    sc = parse_scene({"domain": {"box": list(box), "flow": [1.0, 0.0, 0.0]},
                      "adhesion": {"k": 30.0, "c": 50.0, "r_ad": 3.0, "r_det": 6.0},
                      "time": {"t_end": 1.0, "dt": 0.05}})
    pos, rows, bonds, u0, u1 = _sub_step_inputs(300, 900, 5, box)
    dyn = Dynamics(sc, None)
    gm = np.full(len(pos), dyn.integrator.mobility)
    gm[:10] = 0.0  # wall cells
    u0[:10] = u1[:10] = 0.0
    h = 0.01
    x, s = dyn.integrator._local(rows, bonds, pos, bonds.damper, gm, u0, u1, 1, h, None)

    def rate(p, sd, u):
        d, r = C.bond_geometry(p, rows, box)
        f = C.tension(r, bonds.rest, sd, sc.adhesion.k)
        return u + gm[:, None] * C.net_forces(len(p), rows, d, r, f), f / sc.adhesion.c
    va, ga = rate(pos, bonds.damper, u0)
    vb, gb = rate(pos + h * va, bonds.damper + h * ga, u1)
    assert np.abs(x - (pos + 0.5 * h * (va + vb))).max() < 1e-12 * np.abs(pos).max()
    assert np.abs(s - (bonds.damper + 0.5 * h * (ga + gb))).max() < 1e-14
    assert np.array_equal(x[:10], pos[:10]) and len(np.unique(rows)) > 250


def test_sub_steps_test_far_cells_only_once_they_have_moved():
    """Skipping the wall test for cells that start beyond clearance + margin changes nothing.

    Cells driven at up to ~60 U over dt = 0.05 cross the margin and reach the pillar within
    the step; the result must equal testing every cell after every sub-step, bit for bit.
    """
    from pbem.cells.walls import nearest_wall

    box = (20.0, 10.0, 10.0)
    sc = parse_scene({"domain": {"box": list(box), "flow": [1.0, 0.0, 0.0]}, "bodies": [PILLAR],
                      "adhesion": {"k": 30.0, "c": 50.0, "r_ad": 3.0, "r_det": 6.0},
                      "time": {"t_end": 1.0, "dt": 0.05}})
    pos, rows, bonds, u0, u1 = _sub_step_inputs(400, 600, 6, box)
    u0 *= 3.0
    u1 *= 3.0
    dyn = Dynamics(sc, None)
    mob = np.arange(len(pos))
    gm = np.full(len(pos), dyn.integrator.mobility)
    out = {}
    for margin in (np.inf, 1.0, 0.25):
        dyn.integrator.push_margin = margin
        out[margin] = dyn.integrator._local(rows, bonds, pos, bonds.damper, gm, u0, u1, 8, 0.05, mob)
    for margin in (1.0, 0.25):
        assert np.array_equal(out[margin][0], out[np.inf][0]), margin
        assert np.array_equal(out[margin][1], out[np.inf][1]), margin
    d0 = nearest_wall(sc.bodies, pos, box)[0]
    d1 = nearest_wall(sc.bodies, out[1.0][0], box)[0]
    touching = np.abs(d1 - 1.0) < 1e-9
    assert d1.min() > 1.0 - 1e-9 and (touching & (d0 > 2.0)).sum() >= 5, (touching & (d0 > 2.0)).sum()


def test_cluster_gain_bound_is_the_pair_sum():
    """_rpy_row_bound (an x window) = the sum over all pairs within rc, min image in y and z."""
    from pbem.cells.rpy import cluster_row_bound as _rpy_row_bound

    rng = np.random.default_rng(7)
    L = np.array([30.0, 10.0, 12.0])
    p = rng.uniform(0.0, 1.0, (400, 3)) * L
    p[:40] = p[40:80] + rng.normal(0.0, 0.8, (40, 3))  # overlapping pairs (< 2a) too
    a = 1.0
    d = p[None] - p[:, None]
    d[..., 1:] -= L[1:] * np.rint(d[..., 1:] / L[1:])
    r = np.sqrt(np.einsum("ijk,ijk->ij", d, d))
    with np.errstate(divide="ignore"):
        term = np.where(r < 2 * a, 1 - 3 * r / (16 * a), 0.75 * a / r * (2 - 4 * a * a / (3 * r * r)))
    # one radius for all rows, and a radius per row (time.cluster_radius_max)
    for rcs in (np.full(len(p), 4.0), rng.uniform(2.0, 6.0, len(p))):
        out = np.zeros(len(p))
        _rpy_row_bound(p, a, rcs, L[1], L[2], out)
        want = np.where((r < rcs[:, None]) & ~np.eye(len(p), dtype=bool), term, 0.0).sum(axis=1)
        assert np.abs(out - want).max() < 1e-12 * want.max() and (r[:40, 40:80] < 2 * a).any()


def test_blake_tensor_is_no_slip_reciprocal_and_oseen_far_from_the_wall():
    """Blake's tensor (exact properties): zero on the wall for any force, G(x, y) = G(y, x)^T
    (Lorentz reciprocity), the Oseen tensor as the wall recedes; blake_screening its 2-norm
    over Oseen's."""
    from pbem.cells.rpy import blake_screening, blake_tensor

    rng = np.random.default_rng(3)
    for _ in range(5):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        base = rng.normal(size=3)  # a point of the plane
        tang = lambda: np.cross(n, rng.normal(size=3))  # noqa: E731
        h = rng.uniform(1.0, 4.0)
        x0 = base + h * n + tang()
        on_wall = base + tang()
        G = blake_tensor(on_wall - x0, n, h)
        assert np.abs(G).max() < 1e-13
        h2 = rng.uniform(1.0, 4.0)
        x1 = base + h2 * n + 3 * tang()
        assert np.abs(blake_tensor(x1 - x0, n, h) - blake_tensor(x0 - x1, n, h2).T).max() < 1e-13
        r = rng.normal(size=3) * 2
        d = np.linalg.norm(r)
        oseen = np.eye(3) / d + np.outer(r, r) / d**3
        far = blake_tensor(r, n, 1e6)
        assert np.abs(far - oseen).max() < 1e-5
        assert abs(blake_screening(r, n, h) - np.linalg.norm(blake_tensor(r, n, h), 2) / np.linalg.norm(oseen, 2)) < 1e-12


def test_screened_row_bound_is_the_blake_screened_pair_sum():
    """cluster_row_bound with a face per cell: each RPY term times blake_screening at the
    source's height over the target's face plane (none for a source not above it); an
    infinite distance gives the free-space sum bit for bit."""
    from pbem.cells.rpy import blake_screening, cluster_row_bound

    rng = np.random.default_rng(11)
    n_c = 150
    p = rng.uniform(0.0, 1.0, (n_c, 3)) * np.array([12.0, 8.0, 6.0])
    dist = p[:, 2] + 1.0  # a plane z = -1, below them all
    nrm = np.tile([0.0, 0.0, 1.0], (n_c, 1))
    dist[:10] = np.inf
    rcs = np.full(n_c, 4.0)
    free, scr = np.zeros(n_c), np.zeros(n_c)
    cluster_row_bound(p, 1.0, rcs, 0.0, 0.0, free)
    cluster_row_bound(p, 1.0, rcs, 0.0, 0.0, scr, dist, nrm)
    assert np.array_equal(scr[:10], free[:10])
    want = np.zeros(n_c)
    for i in range(10, n_c):
        for j in range(n_c):
            r = p[i] - p[j]
            d = np.linalg.norm(r)
            if j == i or d >= 4.0:
                continue
            t = 1 - 3 * d / 16 if d < 2 else 0.75 / d * (2 - 4 / (3 * d * d))
            want[i] += t * blake_screening(r, nrm[i], p[j, 2] + 1.0)
    assert np.abs(scr[10:] - want[10:]).max() < 1e-12 * want.max()
    assert (scr[10:] < free[10:]).mean() > 0.9  # the wall screens


def test_cluster_radius_max_follows_the_wall_distance():
    """time.cluster_radius_max: a bonded cell sums its gain within clip(distance to the nearest
    pillar, cluster_radius, cluster_radius_max); equal to cluster_radius it changes nothing."""
    from pbem.bem.solver import build_green
    from pbem.cells.rpy import cluster_row_bound
    from pbem.cells.state import RunState
    from pbem.cells.walls import nearest_wall

    def gain(extra):
        raw = {"domain": {"box": [40.0, 10.0, 10.0], "flow": [1.0, 0.0, 0.0]}, "ewald": {"tol": 1e-4},
               "bodies": [PILLAR], "cells": {"radius": 1.0},
               "adhesion": {"k": 10.0, "c": 20.0, "r_ad": 2.5, "r_det": 12.0},
               "time": {"t_end": 1.0, "dt": 0.1, "cluster_radius": 2.0, **extra}, "output": {"every": 1.0}}
        sc = parse_scene(raw)
        dyn = Dynamics(sc, CoupledFlow(sc, sums=PointSums(build_green(sc), 1e-4)))
        return sc, dyn.integrator.cluster_gain(st)

    rng = np.random.default_rng(5)
    pos = np.column_stack([rng.uniform(13.0, 30.0, 120), rng.uniform(0, 10, 120), rng.uniform(0, 10, 120)])
    n = len(pos)
    cells = C.CellSet(np.arange(n), pos, np.full(n, C.BONDED, np.int8), n)
    st = RunState(0, cells, C.BondSet(np.array([[0, 1]]), np.array([2.0]), np.zeros(1)),
                  np.random.default_rng(0))
    sc, g0 = gain({})
    assert np.array_equal(gain({"cluster_radius_max": 2.0})[1], g0)
    _, g = gain({"cluster_radius_max": 6.0})
    dist = nearest_wall(sc.bodies, pos, sc.box)[0]
    row = np.zeros(n)
    cluster_row_bound(pos, 1.0, np.clip(dist, 2.0, 6.0), 10.0, 10.0, row)
    assert np.array_equal(g, np.maximum(1.0, 0.6 * (1.0 + row)))
    near = dist <= 2.0
    assert near.any() and (~near).any()
    assert np.array_equal(g[near], g0[near]) and (g[~near] >= g0[~near]).all() and (g > g0).any()
    # time.cluster_margin: the same bound at another fraction (the default is 0.6)
    _, g3 = gain({"cluster_radius_max": 6.0, "cluster_margin": 0.3})
    assert np.array_equal(g3, np.maximum(1.0, 0.3 * (1.0 + row)))
    assert (g3 < g).any() and np.array_equal(gain({"cluster_radius_max": 6.0, "cluster_margin": 0.6})[1], g)
    # time.cluster_screen: each pair screened by the cell's nearest face, its own term by Faxen
    from pbem.cells.walls import faxen_parallel
    _, gs = gain({"cluster_radius_max": 6.0, "cluster_screen": True})
    dn, nn = nearest_wall(sc.bodies, pos, sc.box)
    rows = np.zeros(n)
    cluster_row_bound(pos, 1.0, np.clip(dist, 2.0, 6.0), 10.0, 10.0, rows, dn, np.ascontiguousarray(nn))
    assert np.array_equal(gs, np.maximum(1.0, 0.6 * (faxen_parallel(dn, 1.0) + rows)))
    assert (rows <= row).all() and (rows < row).mean() > 0.9 and (gs < g).any()


def test_ros2_stiff_limit_stability_bound():
    """ROS2's amplification R(z, w) for a mode of true rate z = r w under W's rate w (exact
    property of the scheme, docs/dynamics.md "Implicit bonds"): |R| <= 1 for every w in
    [-1e6, -1e-3] while r < 4 gamma = 6.83, L-stable (R -> 0) with J exact, unstable past 4 gamma."""
    from pbem.cells.implicit import GAMMA

    def R(z, w):
        a = z / (1 - GAMMA * w)
        b = (z * (1 + a) - 2 * a) / (1 - GAMMA * w)
        return 1 + 1.5 * a + 0.5 * b

    w = -np.logspace(-3, 6, 2000)
    for r in (0.5, 1.0, 3.0, 6.0, 6.8):
        assert np.abs(R(r * w, w)).max() <= 1.0, r
    assert abs(R(-1e9, -1e9)) < 1e-8  # exact J: L-stable
    assert np.abs(R(7.0 * w, w)).max() > 1.1


def test_imex2_stiff_limit_stability_bound():
    """ARS(2,2,2) linearised with W's rate w for a mode of true rate z = r w (exact property of
    the scheme, cells.implicit.Imex2Integrator._gain): |R| <= 1 for every w in [-1e6, -1e-3]
    while r <= 1.17, L-stable with J exact, unstable from r = 1.2 (hence its gain at the whole
    Gershgorin bound, where ros2's is at 0.29 of it)."""
    from pbem.cells.implicit import ARS_DELTA as d, ARS_GAMMA as g

    def R(z, w):
        y1 = 1 + g * z / (1 - g * w)
        return y1 + (1 - y1 + w * y1 + d * (z - w) + (1 - d) * (z - w) * y1) / (1 - g * w)

    w = -np.logspace(-3, 6, 2000)
    for r in (0.01, 0.5, 0.586, 1.0, 1.17):
        assert np.abs(R(r * w, w)).max() <= 1.0, r
    assert abs(R(-1e9, -1e9)) < 1e-7
    assert np.abs(R(1.2 * w, w)).max() > 1.1


def test_rosw3_stiff_limit_stability_bound():
    """ROS34PW2 with W's rate w for a mode of true rate z = r w (exact property of the tableau in
    cells.implicit): |R| <= 1 for every w in [-1e6, -1e-3] while r <= 1.5, L-stable with J exact,
    unstable at r = 2 (hence its gain at the whole Gershgorin bound)."""
    from pbem.cells.implicit import Rosw3Integrator

    a, c, m, _ = Rosw3Integrator.TABLEAU
    g = Rosw3Integrator.GAMMA

    def R(z, w):
        u = []
        for i in range(len(m)):
            y = 1 + sum(a[i, j] * u[j] for j in range(i))
            u.append((g * z * y + g * sum(c[i, j] * u[j] for j in range(i))) / (1 - g * w))
        return 1 + sum(mi * ui for mi, ui in zip(m, u))

    w = -np.logspace(-3, 6, 2000)
    for r in (0.01, 0.5, 1.0, 1.5):
        assert np.abs(R(r * w, w)).max() <= 1.0, r
    assert abs(R(-1e9, -1e9)) < 1e-7
    assert np.abs(R(2.0 * w, w)).max() > 1.1


@pytest.mark.slow
@pytest.mark.parametrize("reuse", [0.0, 0.05])
def test_tracer_substeps(mesh_dir, reuse):
    """Free cells round a pillar's corner in one step of 0.5 (their indicator above time.tol,
    the carriers' below): with time.tracer_substeps they take their own sub-steps in the
    step's flow. Exact: the carriers and dashpots keep their bits (free cells carry no force).
    Reference: the same step as 64 plain steps of dt/64; the free cells' error must fall by
    at least 4x, and the indicator returned must meet tol."""
    import copy

    from pbem.cells.flow import build_flow

    place = [{"position": [7.0, 5.0, 5.0], "state": "wall"},    # on the upstream face x = 8
             {"position": [5.2, 5.0, 5.0], "state": "free"},    # bonds to it at the start
             {"position": [6.8, 8.2, 5.0], "state": "free"},    # round the corner (8, 7)
             {"position": [6.6, 1.7, 3.0], "state": "free"},    # round the corner (8, 3)
             {"position": [7.2, 8.4, 8.0], "state": "free"}]
    kw = dict(t_end=4.0, rate=0.0, dt=0.5, bodies=[PILLAR], place=place,
              quadrature={"cell_reuse": reuse} if reuse else None)
    sc_on = override(box_scene(**kw), "time.tol", 0.03)
    sc_off = override(sc_on, "time.tracer_substeps", False)
    solver, flow = build_flow(sc_on, progress=lambda m: None)
    try:
        on, off = Dynamics(sc_on, flow), Dynamics(sc_off, flow)
        st = initial_state(sc_on, None, on)
        assert st.bonds.m == 1
        free = np.flatnonzero(st.cells.state == C.FREE)
        assert len(free) == 3
        x_on, s_on, e_on = on.integrator._try(st, 0.5)
        x_off, s_off, e_off = off.integrator._try(st, 0.5)
        assert on.integrator.timers["tracer_substeps"] > 1  # the free cells were re-stepped
        rest = np.flatnonzero(st.cells.state != C.FREE)
        assert np.array_equal(x_on[rest], x_off[rest]) and np.array_equal(s_on, s_off)
        ref = copy.deepcopy(st)
        fine = Dynamics(override(sc_off, "time.tol", 0.0), flow)
        for _ in range(64):
            x, s, _ = fine.integrator._try(ref, 0.5 / 64)
            ref.cells.pos, ref.bonds.damper = x, s
    finally:
        solver.destroy()
    err_on = np.abs(x_on[free] - ref.cells.pos[free]).max()
    err_off = np.abs(x_off[free] - ref.cells.pos[free]).max()
    assert e_on <= 0.03 < e_off, (e_on, e_off)
    assert err_on < err_off / 4, (err_on, err_off)


@pytest.mark.parametrize("capture", [False, True])
def test_wall_capture(capture):
    """adhesion.wall_capture (Fig. 8a): a free and a bonded cell touching a pillar become wall
    cells at the next events, the bonded one keeping its bond; cells 3a and 5a off stay mobile.
    Without it (the paper's default, Fig. 8b) no cell's state changes."""
    p = {"kind": "pillar", "name": "p", "section": "square", "center": [10.0, 5.0], "side": 4.0}
    # the pillar's faces are at x = 8, 12 and y = 3, 7; r_ad_wall = 1 = the radius
    place = [{"position": [7.0, 5.0, 5.0], "state": "free"},       # touching: 1a off
             {"position": [10.0, 2.0, 5.0], "state": "free"},      # touching (bonded below)
             {"position": [10.0, 0.0, 5.0], "state": "free"},      # 3a off, bonded to the last
             {"position": [3.0, 5.0, 5.0], "state": "free"},       # 5a off, 4a from the first
             {"position": [12.5, 0.0, 5.0], "state": "wall"}]      # holds the third at 2.5a
    sc = box_scene(t_end=1.0, rate=0.0, bodies=[p], place=place)
    sc = override(sc, "adhesion.wall_capture", capture)
    sc = override(sc, "adhesion.pairs", "eps")
    dyn = Dynamics(sc, None)
    st = initial_state(sc, None, dyn)
    ids = st.cells.ids
    assert st.bonds.m == 1  # the third cell bonded to the wall cell at t = 0
    st.bonds.add(np.array([[ids[1], ids[2]]]), np.array([2.0]))
    C.update_states(st.cells, st.bonds)
    st.connected = ids[C.wall_connected(st.cells, st.bonds)]
    assert list(st.connected) == [ids[1], ids[2]]
    ev = dyn.events(st)
    want = ([C.WALL, C.WALL, C.BONDED, C.FREE, C.WALL] if capture
            else [C.FREE, C.BONDED, C.BONDED, C.FREE, C.WALL])
    assert list(st.cells.state) == want
    assert st.bonds.m == 2  # the captured cell keeps its bond; no new one within r_ad
    assert ev.get("captured", 0) == (2 if capture else 0)
    # the second cell went from wall-connected to wall: not shed, not a break-off
    assert ev["breakoffs"] == [] and st.n_shed == 0
    assert list(st.connected) == ([ids[2]] if capture else [ids[1], ids[2]])

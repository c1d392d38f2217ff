"""The cells of a run put together: the bodies they meet, the integrator, the events.

`Dynamics(scene, flow)` builds them for a scene; the loop (sim.run) calls
`dyn.integrator.advance(state)` once per step and `dyn.events(state)` between steps. The
integrator is an object behind that one call, chosen by time.scheme (INTEGRATORS:
cells.step.Integrator for rk2 and euler, cells.implicit.Ros2Integrator for ros2).
"""

from __future__ import annotations

import dataclasses

from pbem.cells.events import Events
from pbem.cells.flow import coupled_mobility
from pbem.cells.implicit import Imex2Integrator, Ros2Integrator, Rosw3Integrator
from pbem.cells.state import RunState
from pbem.cells.step import Integrator
from pbem.cells.walls import CellBodies
from pbem.scene import Scene

# the integrator of each time.scheme. What the loop and the run's summary use of one:
# advance(state) (one step dt, topology frozen), take_pending() (bond events located within
# it), counts / timers, last_max_speed / last_substeps (the series row), and for the
# stiffness warning substeps(state), check_stiffness(state), warn, stiff_warned.
INTEGRATORS = {"rk2": Integrator, "ros2": Ros2Integrator, "imex2": Imex2Integrator,
               "rosw3": Rosw3Integrator, "euler": Integrator}


class Dynamics:
    """Bodies, integrator and events of a cell run (eqs 2.8-2.12).

    flow: cells.flow.CoupledFlow or None (the local part alone, for tests); wall_adhesion:
    the Appendix A.1 pre-run; dt: its own step (default time.dt); warn: one-line warnings.
    """

    def __init__(self, scene: Scene, flow, wall_adhesion: bool = False,
                 dt: float | None = None, warn=None):
        if dt is not None and dt != scene.time.dt:  # the pre-run's own step: its own clock
            scene = dataclasses.replace(scene, time=dataclasses.replace(scene.time, dt=dt))
        self.scene = scene
        self.flow = flow
        self.bodies = CellBodies(scene, getattr(getattr(flow, "solver", None), "mesh", None))
        self.integrator = INTEGRATORS[scene.time.scheme](scene, flow, self.bodies,
                                                         wall_adhesion=wall_adhesion, warn=warn)
        self.step_events = Events(scene, self.bodies, wall_adhesion=wall_adhesion)
        self.upstream_warned = False

    def events(self, st: RunState) -> dict:
        """Apply the between-step events at the new time; return their counts."""
        it = self.integrator
        disp = None
        if self.scene.time.swept_bonds and not it.wall_adhesion:
            disp = it.velocity_of(st.cells.ids) * it.dt
        ev = self.step_events.apply(st, it.take_pending(), disp)
        if ev.get("upstream") and it.warn is not None and not self.upstream_warned:
            self.upstream_warned = True
            cid, p = self.step_events.first_upstream
            it.warn(f"warning: at t = {self.scene.time.at(st.step):g} cell {cid} left the box "
                    f"upstream (x = {p[0]:.3g} < 0): removed, and counted in n_left as cells "
                    f"through the outlet are")
        if (st.bonds.m and it.warn is not None and not it.stiff_warned
                and it.substeps(st) == 1):  # the multirate rk2 step handles stiff bonds
            it.check_stiffness(st)
        return ev

    def coupled_mobility(self, pos):
        """Return the run's discrete mobility (3n, 3n) of point forces at pos (n, 3) (cells.flow.coupled_mobility)."""
        return coupled_mobility(self.flow, pos, self.scene.cells.radius, self.scene.box)

    @property
    def timers(self) -> dict:
        """Return the seconds spent in the bond and event work (the flow keeps its own)."""
        t = dict(self.integrator.timers)
        for k, v in self.step_events.timers.items():
            t[k] = t.get(k, 0.0) + v
        return t

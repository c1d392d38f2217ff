"""The state of a cell run: everything a step depends on, as a checkpoint stores it."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from pbem.cells import model as C
from pbem.cells.walls import mesh_distance
from pbem.errors import InputError
from pbem.scene import Scene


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
    n_left: int = 0             # cells that left through x = Lx (or back through x = 0), cumulative
    n_pushed: int = 0           # cell centres moved out of a body, cumulative
    connected: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # ids
    # adaptive rk2 (cells.step.Integrator.advance): the next sub-step is dt / 2^level; streak counts the
    # sub-steps in a row at this level with a small indicator, and at streak >= wait the
    # sub-step doubles; grown = 1 from then until a sub-step of the new size is taken
    level: int = 0
    streak: int = 0
    wait: int = 1
    grown: int = 0
    # time.gain_adapt (cells.step.Integrator, "adaptive gain"): the cells (ids) whose cluster
    # gain is lowered, each factor as set at the step it was last lowered (it recovers from there)
    gain_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    gain_phi: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gain_step: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def arrays(self) -> tuple[dict, dict]:
        """Return (arrays, attrs) for a checkpoint."""
        arrays = {"ids": self.cells.ids, "pos": self.cells.pos, "state": self.cells.state,
                  "pairs": self.bonds.pairs, "rest": self.bonds.rest,
                  "damper": self.bonds.damper, "connected": self.connected}
        if len(self.gain_ids):  # only runs with time.gain_adapt have any
            arrays.update(gain_ids=self.gain_ids, gain_phi=self.gain_phi, gain_step=self.gain_step)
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
        gain = {k: np.asarray(arrays[k], dt) if k in arrays else np.zeros(0, dt)
                for k, dt in (("gain_ids", np.int64), ("gain_phi", float), ("gain_step", np.int64))}
        return cls(int(attrs["step"]), cells, bonds, rng, int(attrs["n_entered"]),
                   int(attrs["n_detachments"]), int(attrs["n_shed"]), int(attrs["n_left"]),
                   int(attrs["n_pushed"]), np.asarray(arrays["connected"], np.int64),
                   # checkpoints from before adaptive rk2 start it afresh
                   *(int(attrs.get(k, d)) for k, d in (("level", 0), ("streak", 0),
                                                        ("wait", 1), ("grown", 0))),
                   **gain)


def initial_state(scene: Scene, wall_positions: np.ndarray | None, dyn) -> RunState:
    """Return the state at t = 0: placed cells (ids in file order), wall-adherent cells, bonds.

    dyn: the run's cells.dynamics.Dynamics (its bodies check the placed cells, its events
    bring the cells due at t = 0).
    """
    cs = scene.cells
    cells = C.CellSet()
    codes = {n: i for i, n in enumerate(C.STATE_NAMES)}
    if cs.place:
        cells.add(np.array([p.position for p in cs.place]),
                  np.array([codes[p.state] for p in cs.place], np.int8))
    if wall_positions is not None and len(wall_positions):
        cells.add(wall_positions, C.WALL)
    if cs.place and dyn.bodies.meshed is not None:  # analytic bodies are checked by parse_scene
        d, _, body = mesh_distance(dyn.bodies.meshed, cells.pos[:len(cs.place)], scene.box, 0.0)
        for i in np.flatnonzero(d < 0.0)[:1]:
            raise InputError(f"cells.place[{i}].position", f"{list(cs.place[i].position)} is "
                                                           f"inside body {dyn.bodies.meshed.names[body[i]]!r}")
    st = RunState(0, cells, C.BondSet(), np.random.default_rng(cs.seed))
    pairs, rest = C.new_bonds(cells, st.bonds, scene.adhesion.r_ad, scene.box,
                              scene.adhesion.pairs)
    if len(pairs):
        st.bonds.add(pairs, rest)
    C.update_states(cells, st.bonds)
    dyn.step_events.influx(st)
    st.connected = cells.ids[C.wall_connected(cells, st.bonds)]
    return st

"""The tools' --set KEY=VALUE overrides on a run file's scene, shared by the step-level scripts."""
import sys

from pbem.errors import InputError
from pbem.output.runfile import scene_of
from pbem.scene import override, parse_value


def scene_with(run, sets):
    """Return the scene of run file `run` with each KEY=VALUE of `sets` applied; a bad one exits
    with one line naming it (status 2)."""
    scene = scene_of(run)
    for kv in sets:
        key, _, val = kv.partition("=")
        try:
            scene = override(scene, key, parse_value(val))
        except InputError as e:
            print(f"{kv}: {e}", file=sys.stderr)
            sys.exit(2)
    return scene


def state_of_snapshot(run, t, scene, dt, seed):
    """Return (RunState, snapshot time) from the snapshot of run file `run` nearest t, for steps
    of dt with a fresh influx generator of `seed`. A snapshot holds positions, states, bonds
    and bond lengths and tensions, which fix each bond's rest length + dashpot extension
    (f = k (r - L0 - x2)); one without them exits with one line (status 2)."""
    import numpy as np

    from pbem.cells import model as C
    from pbem.cells.state import RunState
    from pbem.output.runfile import nearest_snapshot, read_snapshot

    snap = read_snapshot(run, nearest_snapshot(run, t))
    if not {"length", "tension"} <= set(snap.extra_bonds):
        print(f"{run}: snapshot {snap.k} has no bond lengths and tensions", file=sys.stderr)
        sys.exit(2)
    L = snap.extra_bonds["length"] - snap.extra_bonds["tension"] / scene.adhesion.k
    cells = C.CellSet(snap.ids.astype(np.int64), snap.positions.astype(float).copy(),
                      snap.states.astype(np.int8), int(snap.ids.max()) + 1)
    bonds = C.BondSet(snap.bonds.astype(np.int64).reshape(-1, 2), L, np.zeros(len(L)))
    st = RunState(int(round(snap.t / dt)), cells, bonds, np.random.default_rng(seed),
                  n_entered=int(np.floor(snap.t * scene.cells.influx_rate + 1e-9)) + 1,
                  connected=snap.ids[snap.extra_cells["connected"] > 0].astype(np.int64))
    return st, float(snap.t)

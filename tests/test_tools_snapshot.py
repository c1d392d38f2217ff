"""tools/_sets.state_of_snapshot, the state that tools/from_snapshot, swept_check and
error_source --t start from: at a checkpoint's time it is that checkpoint's physical state."""
import sys
from pathlib import Path

import numpy as np
import pytest

from pbem.cells.state import RunState
from pbem.output.runfile import read_checkpoint, scene_of
from pbem.scene import parse_scene
from pbem.sim.run import run_dynamic

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from _sets import state_of_snapshot  # noqa: E402

SCENE = {
    "domain": {"box": [20.0, 10.0, 10.0], "flow": [1.0, 0.0, 0.0]},
    "ewald": {"tol": 1e-5},
    "cells": {"radius": 1.0, "influx_rate": 4.0, "seed": 3,
              "place": [{"position": [6.0, 5.0, 5.0], "state": "wall"},
                        {"position": [8.0, 3.0, 4.0], "state": "wall"}]},
    "adhesion": {"k": 10.0, "c": 50.0, "r_ad": 3.0, "r_det": 6.0},
    "time": {"t_end": 12.0, "dt": 0.1},
    "output": {"every": 1.0, "checkpoint_every": 4.0},
}


@pytest.mark.slow
def test_the_snapshot_state_at_the_last_checkpoint_is_the_checkpoint(tmp_path):
    run_dynamic(parse_scene(SCENE), tmp_path, progress=lambda m: None)
    h5 = tmp_path / "run.h5"
    ck = RunState.from_arrays(*read_checkpoint(h5))
    scene = scene_of(h5)
    st, t = state_of_snapshot(h5, 12.0, scene, scene.time.dt, seed=7)
    assert t == pytest.approx(12.0) and st.step == ck.step == 120
    assert ck.bonds.m > 5  # a network, not an empty case
    np.testing.assert_array_equal(st.cells.ids, ck.cells.ids)
    np.testing.assert_array_equal(st.cells.state, ck.cells.state)
    np.testing.assert_allclose(st.cells.pos, ck.cells.pos, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(st.bonds.pairs, ck.bonds.pairs)
    # the dynamics sees rest length + dashpot extension only (f = k (r - L0 - x2))
    np.testing.assert_allclose(st.bonds.rest + st.bonds.damper, ck.bonds.rest + ck.bonds.damper,
                               rtol=0, atol=1e-9)
    assert np.abs(ck.bonds.damper).max() > 0.1  # the dashpots have moved
    np.testing.assert_array_equal(np.sort(st.connected), np.sort(ck.connected))
    assert st.n_entered == ck.n_entered

"""pbem converge: error against run time, with the analytic reference where one exists."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from pbem.sim.converge import hasimoto_K, observed_order

SPHERE = '[mesh]\nsize = 0.5\n[[bodies]]\nkind = "sphere"\ncenter = [0.0, 0.0, 0.0]\nradius = 1.0\n'


def pbem(*args, env=None):
    return subprocess.run([sys.executable, "-m", "pbem.cli", *args], capture_output=True,
                          text=True, timeout=600, env=env)


@pytest.mark.slow
def test_converge_mesh_size_against_stokes_drag(tmp_path, cli_env):
    (tmp_path / "s.toml").write_text(SPHERE)
    r = pbem("converge", str(tmp_path / "s.toml"), "--vary", "mesh.size=0.6,0.42,0.3",
             "--out", str(tmp_path / "c"), env=cli_env)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(tmp_path / "c" / "convergence.csv")))
    assert [float(x["mesh.size"]) for x in rows] == [0.6, 0.42, 0.3]
    err = np.array([float(x["rel_error"]) for x in rows])
    # the reference is the analytic Stokes drag, so every run has an error, decreasing
    assert np.all(err > 0) and np.all(np.diff(err) < 0)
    info = json.loads((tmp_path / "c" / "convergence.json").read_text())
    assert "Stokes" in info["reference"]
    assert abs(info["observed_order"] - 2.0) < 0.3, info["observed_order"]
    assert (tmp_path / "c" / "convergence.png").stat().st_size > 1000
    assert len(list((tmp_path / "c" / "runs").glob("*/summary.json"))) == 3


def test_converge_bad_value_exit2_nothing_written(tmp_path):
    (tmp_path / "s.toml").write_text(SPHERE)
    r = pbem("converge", str(tmp_path / "s.toml"), "--vary", "mesh.size=1,-1",
             "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "mesh.size" in r.stderr and len(r.stderr.splitlines()) == 1
    assert not (tmp_path / "c").exists()


def test_observed_order_and_hasimoto_limits():
    h = np.array([1.0, 0.5, 0.25])
    assert abs(observed_order(h, 3 * h ** 2) - 2.0) < 1e-12
    assert hasimoto_K(1e-9) > 1 and abs(hasimoto_K(1e-9) - 1) < 2e-3  # K -> 1 + 1.76 phi^1/3


BOND = """[domain]
flow = [1.0, 0.0, 0.0]
[cells]
radius = 1.0
[[cells.place]]
position = [0.0, 0.0, 0.0]
state = "wall"
[[cells.place]]
position = [2.5, 0.0, 0.0]
state = "free"
[[cells.place]]
position = [0.0, 2.5, 0.0]
state = "free"
[adhesion]
k = 10.0
c = 20.0
r_ad = 3.0
r_det = 12.0
[time]
t_end = 0.8
dt = 0.04
tol = 0.0
[output]
every = 0.8
checkpoint_every = 0.8
"""


@pytest.mark.slow
def test_converge_time_step_of_a_cell_run_is_second_order(tmp_path):
    """time.dt of a cell run (two cells held by Maxwell bonds in uniform flow, fixed steps):
    the final positions against the dt = 0.0025 run converge at RK2's order 2 (the reference's
    own error, 1/16 of the finest compared run's, biases the fitted order by about +0.03)."""
    (tmp_path / "b.toml").write_text(BOND)
    r = pbem("converge", str(tmp_path / "b.toml"), "--vary", "time.dt=0.04,0.02,0.01,0.0025",
             "--out", str(tmp_path / "c"))
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(tmp_path / "c" / "convergence.csv")))
    assert [float(x["time.dt"]) for x in rows] == [0.04, 0.02, 0.01, 0.0025]
    assert rows[-1]["position_error_a"] == "" and all(x["bonds"] == "2" for x in rows)
    info = json.loads((tmp_path / "c" / "convergence.json").read_text())
    assert abs(info["observed_order"] - 2.0) < 0.1, (info["observed_order"], rows)
    assert "observed order of the error in time.dt" in r.stdout
    assert len(list((tmp_path / "c" / "runs").glob("*/run.h5"))) == 4
    r = pbem("converge", str(tmp_path / "b.toml"), "--vary", "time.dt=0.04,0.02",
             "--out", str(tmp_path / "c"))  # the runs are there: refuse, touch nothing
    assert r.returncode == 2 and "--out" in r.stderr and len(r.stderr.splitlines()) == 1


@pytest.mark.slow
def test_cell_convergence_with_walls_built_once_is_the_separate_runs(tmp_path, mesh_dir):
    """time.dt leaves the walls as they are: the runs that share one factored operator end
    where runs that build their own do, bit for bit."""
    from pbem.sim.converge import final_cells, run_cell_convergence
    from pbem.scene import override, parse_scene
    from pbem.sim.run import run_dynamic

    raw = {"domain": {"box": [20.0, 10.0, 10.0], "flow": [1.0, 0.0, 0.0]}, "ewald": {"tol": 1e-4},
           "mesh": {"size": 2.0},
           "bodies": [{"kind": "pillar", "name": "p", "section": "square", "center": [10.0, 5.0],
                       "side": 4.0}],
           "cells": {"radius": 1.0, "influx_rate": 4.0, "seed": 2,
                     "place": [{"position": [7.0, 5.0, 5.0], "state": "wall"},
                               {"position": [5.5, 5.5, 5.0], "state": "free"}]},
           "adhesion": {"k": 10.0, "c": 50.0, "r_ad": 3.0, "r_det": 6.0},
           "time": {"t_end": 1.0, "dt": 0.1, "tol": 0.0},
           "output": {"every": 1.0, "checkpoint_every": 1.0}}
    base = parse_scene(raw)
    scenes = [override(base, "time.dt", v) for v in (0.1, 0.05)]
    assert run_cell_convergence(scenes, "time.dt", [0.1, 0.05], tmp_path / "c") == 0
    for v, sc in zip(("0.1", "0.05"), scenes):
        run_dynamic(sc, tmp_path / f"own{v}", progress=lambda m: None)
        shared = final_cells(tmp_path / "c" / "runs" / f"time.dt={v}" / "run.h5")
        own = final_cells(tmp_path / f"own{v}" / "run.h5")
        assert np.array_equal(shared[1], own[1]) and np.array_equal(shared[2], own[2]), v
    assert shared[3] == 1  # the bond to the wall cell formed and held

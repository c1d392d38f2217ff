"""One rank and two ranks (ScaLAPACK LU) give the same answer to 1e-8."""

import json
import shutil
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # each test runs `pbem run` serially and under mpiexec -n 2

SCENE = """
[domain]
box = [12.0, 12.0, 12.0]
[ewald]
tol = 1e-6
[mesh]
size = 0.6
[[bodies]]
kind = "sphere"
center = [6.0, 6.0, 6.0]
radius = 1.5
[[bodies]]
kind = "pillar"
section = "circle"
center = [1.0, 1.0]
radius = 1.0
"""


@pytest.fixture
def mpi_env(cli_env):
    """Return cli_env for `pbem run` on one rank or two under mpiexec (also as root)."""
    return dict(cli_env, NUMBA_NUM_THREADS="1", OMPI_ALLOW_RUN_AS_ROOT="1",
                OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", OMPI_MCA_rmaps_base_oversubscribe="1")


def run_one_and_two_ranks(tmp_path, scene_text: str, env: dict) -> None:
    """Run `pbem run` on the scene serially into tmp/one and under mpiexec -n 2 into tmp/two."""
    (tmp_path / "s.toml").write_text(scene_text)
    cmd = [sys.executable, "-m", "pbem.cli", "run", str(tmp_path / "s.toml")]
    r1 = subprocess.run(cmd + ["--out", str(tmp_path / "one")], env=env, capture_output=True,
                        text=True, timeout=600)
    assert r1.returncode == 0, r1.stderr
    r2 = subprocess.run(["mpiexec", "-n", "2"] + cmd + ["--out", str(tmp_path / "two")], env=env,
                        capture_output=True, text=True, timeout=600)
    assert r2.returncode == 0, r2.stderr


@pytest.mark.mpi
@pytest.mark.skipif(shutil.which("mpiexec") is None, reason="mpiexec not installed")
def test_one_and_two_ranks_agree(tmp_path, mpi_env):
    run_one_and_two_ranks(tmp_path, SCENE, mpi_env)
    s1 = json.loads((tmp_path / "one" / "summary.json").read_text())
    s2 = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert s1["ranks"] == 1 and s2["ranks"] == 2
    assert s2["operator"]["mat_type"] == "scalapack"
    for b1, b2 in zip(s1["bodies"], s2["bodies"]):
        for f1, f2 in zip(b1["force"], b2["force"]):
            assert abs(f1 - f2) <= 1e-8 * max(1.0, abs(f1)), (b1, b2)


CELL_SCENE = """
[domain]
box = [20.0, 10.0, 10.0]
[ewald]
tol = 1e-5
[mesh]
size = 2.0
[[bodies]]
kind = "pillar"
section = "square"
center = [10.0, 5.0]
side = 4.0
[[cells.place]]
position = [7.0, 5.0, 5.0]
state = "wall"
[[cells.place]]
position = [5.0, 5.5, 5.0]
[[cells.place]]
position = [6.0, 3.5, 6.0]
[adhesion]
k = 10.0
c = 50.0
[time]
t_end = 1.0
dt = 0.1
[output]
every = 0.5
"""


@pytest.mark.mpi
@pytest.mark.skipif(shutil.which("mpiexec") is None, reason="mpiexec not installed")
def test_cell_run_one_and_two_ranks_agree(tmp_path, mpi_env):
    """A coupled cell run (LU solve every stage) on 2 ranks matches 1 rank to 1e-8."""
    import h5py
    import numpy as np

    run_one_and_two_ranks(tmp_path, CELL_SCENE, mpi_env)
    with h5py.File(tmp_path / "one" / "run.h5") as a, h5py.File(tmp_path / "two" / "run.h5") as b:
        assert sorted(a["snapshots"]) == sorted(b["snapshots"])
        assert a["series/n_bonds"][()].max() >= 2  # both placed cells bonded: LU solves ran
        for k in a["snapshots"]:
            pa, pb = a["snapshots"][k]["position"][()], b["snapshots"][k]["position"][()]
            assert pa.shape == pb.shape and np.abs(pa - pb).max() < 1e-8, k
    s2 = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert s2["ranks"] == 2 and s2["dynamics"]["solves"] > 0


@pytest.mark.mpi
@pytest.mark.skipif(shutil.which("mpiexec") is None, reason="mpiexec not installed")
def test_sigterm_stops_both_ranks_at_one_step(tmp_path, mpi_env):
    """SIGTERM to mpiexec: the ranks agree on the step (no hang), one message, a checkpoint."""
    import signal
    import time

    from pbem.output.runfile import read_checkpoint

    (tmp_path / "s.toml").write_text(CELL_SCENE.replace("t_end = 1.0", "t_end = 1000.0"))
    out = tmp_path / "two"
    p = subprocess.Popen(["mpiexec", "-n", "2", sys.executable, "-m", "pbem.cli", "run",
                          str(tmp_path / "s.toml"), "--out", str(out)], env=mpi_env,
                         stderr=subprocess.PIPE, text=True)
    for line in p.stderr:
        if "stepping t = 0" in line:  # rank 0 has its handlers in place (rank 1 is silent)
            time.sleep(1.0)  # rank 1 is at most one collective behind
            p.send_signal(signal.SIGTERM)
            break
    rest = p.stderr.read()
    assert p.wait(timeout=120) != 0
    assert rest.count("stopped by SIGTERM") == 1 and "Traceback" not in rest, rest
    t_stop = float(rest.split("at t = ")[1].split(",")[0])
    assert int(read_checkpoint(out / "run.h5")[1]["step"]) == round(t_stop / 0.1)

"""tools/same_run, the bit-for-bit comparison of two run files behind a refactor's check."""
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "same_run"


def same_run(a, b):
    return subprocess.run([sys.executable, str(SCRIPT), str(a), str(b)], capture_output=True,
                          text=True, timeout=60)


def write_run(path, nudge=0.0):
    """Write a minimal run file: a series with a NaN, one snapshot, a checkpoint with attrs."""
    with h5py.File(path, "w") as h:
        h.create_dataset("series/t", data=np.arange(3.0))
        h.create_dataset("series/max_speed", data=np.array([np.nan, 1.0, 2.0]))
        h.create_dataset("snapshots/000000/position", data=np.ones((4, 3)) + nudge)
        c = h.create_group("checkpoint")
        c.create_dataset("pos", data=np.zeros((4, 3)))
        c.attrs["step"] = 40


def test_identical_runs_exit_0_and_one_ulp_is_found(tmp_path):
    write_run(tmp_path / "a.h5")
    shutil.copy(tmp_path / "a.h5", tmp_path / "b.h5")
    r = same_run(tmp_path / "a.h5", tmp_path / "b.h5")
    assert r.returncode == 0 and r.stdout.startswith("IDENTICAL"), r.stdout + r.stderr
    write_run(tmp_path / "c.h5", nudge=np.spacing(1.0))  # one unit in the last place
    r = same_run(tmp_path / "a.h5", tmp_path / "c.h5")
    assert r.returncode == 1, r.stdout + r.stderr
    assert r.stdout.strip() == "differs: snapshots/000000/position: largest |A - B| = 2.22e-16"


def test_a_checkpoint_attribute_counts_and_a_missing_file_exits_2(tmp_path):
    write_run(tmp_path / "a.h5")
    shutil.copy(tmp_path / "a.h5", tmp_path / "b.h5")
    with h5py.File(tmp_path / "b.h5", "a") as h:
        h["checkpoint"].attrs["step"] = 41
    r = same_run(tmp_path / "a.h5", tmp_path / "b.h5")
    assert r.returncode == 1 and "checkpoint@step" in r.stdout, r.stdout
    r = same_run(tmp_path / "a.h5", tmp_path / "missing.h5")
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr

"""tools/series_table, which prints the docs' series rows and window statistics."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "series_table"


def table(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=60)


def write_series(path):
    """Write a run file with a series of 11 rows, t = 0..10; return the series."""
    t = np.arange(11.0)
    series = {"t": t, "n_adherent": (t * 3) % 7, "streamer_length": np.sqrt(t),
              "substeps": np.array([1, 1, 2, 8, 1, 1, 1, 4, 1, 8, 1])}
    with h5py.File(path, "w") as h:
        for name, v in series.items():
            h.create_dataset(f"series/{name}", data=v)
    return series


def test_window_statistics_are_those_of_the_rows_in_the_window(tmp_path):
    s = write_series(tmp_path / "run.h5")
    r = table(str(tmp_path / "run.h5"), "--window", "2,9")
    assert r.returncode == 0, r.stderr
    rows = slice(2, 10)
    n = s["n_adherent"][rows]
    line = next(x for x in r.stdout.splitlines() if x.startswith("| n_adherent"))
    assert line == (f"| n_adherent | {n.min():.4g} ({2 + n.argmin():g}) | "
                    f"{n.max():.4g} ({2 + n.argmax():g}) | {n.mean():.4g} |")
    # rows 2..9: substeps 2, 8, 1, 1, 1, 4, 1, 8 -> 4 of 8 above 1, 2 of 8 at 8 (t = 3, 9)
    assert "> 1 sub-step: 50.0 %; >= 8: 25.0 %, at t* = 3, 9" in r.stdout


def test_rows_and_bad_input(tmp_path):
    write_series(tmp_path / "run.h5")
    r = table(str(tmp_path / "run.h5"), "--t", "4")
    assert r.returncode == 0 and "| 4 | 5 | 2.0 |" in r.stdout, r.stdout + r.stderr
    for args, key in ((["--window", "5,3"], "--window"), (["--window", "x"], "--window"),
                      (["--window", "20,30"], "--window"), (["--t", "a,b"], "--t")):
        r = table(str(tmp_path / "run.h5"), *args)
        assert r.returncode == 2 and key in r.stderr and len(r.stderr.splitlines()) == 1, r.stderr
        assert "Traceback" not in r.stderr


def base_python_env():
    """Return the system interpreter outside any venv, and an environment without one."""
    python = str(Path(sys.base_prefix) / "bin" / "python3")
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONHOME")}
    env["PATH"] = "/usr/bin:/bin"
    return python, env


def test_script_run_by_the_system_python_reruns_itself_under_the_venv(tmp_path):
    write_series(tmp_path / "run.h5")
    python, env = base_python_env()
    r = subprocess.run([python, str(SCRIPT), str(tmp_path / "run.h5"), "--t", "3"],
                       capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0, r.stderr
    assert "| 3 |" in r.stdout


def test_without_a_venv_the_script_says_to_bootstrap_and_exits_2(tmp_path):
    # a copy of tools/ whose root has no .venv
    (tmp_path / "tools").mkdir()
    for name in ("series_table", "_venv.py"):
        shutil.copy(SCRIPT.parent / name, tmp_path / "tools" / name)
    python, env = base_python_env()
    r = subprocess.run([python, str(tmp_path / "tools" / "series_table"), "x.h5", "--t", "1"],
                       capture_output=True, text=True, timeout=60, env=env)
    if r.returncode == 0 or "Traceback" in r.stderr:
        pytest.fail(f"status {r.returncode}: {r.stderr}")
    if "is not installed" not in r.stderr:
        pytest.skip("the system Python here has pbem installed outside a venv")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1

"""run/series_table, which prints the docs' series rows and window statistics."""
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "run" / "series_table"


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

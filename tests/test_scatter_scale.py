"""tools/scatter_scale, which measures how a column's seed scatter grows with its level (issue 21)."""
import csv
import math
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "scatter_scale"


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=60)


def write_results(folder, levels, ratio):
    """results.csv with two seeds per point: l_st + 1 = (level + 1) ratio^(+-1), and a failed run."""
    folder.mkdir()
    with (folder / "results.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "adhesion.k", "seed", "l_st_mean", "status"])
        for k, y in enumerate(levels):
            for seed, m in ((1, ratio), (2, 1.0 / ratio)):
                w.writerow([f"k={k},seed={seed}", k, seed, (y + 1.0) * m - 1.0, "ok"])
        w.writerow(["k=99,seed=1", 99, 1, "", "failed"])
    return folder


def test_a_scatter_proportional_to_the_level_plus_one(tmp_path):
    # the s.d. of ln(l_st + 1) is ln(1.2) sqrt 2 at every point, and the raw s.d. is a fixed
    # fraction of the level + 1: slope 1 at offset 1, flatter at offset 0
    d = write_results(tmp_path / "sweep", [0.0, 0.5, 3.0, 10.0, 40.0, 90.0], 1.2)
    r = run(str(d), "--offsets", "0,1")
    assert r.returncode == 0, r.stderr
    assert "6 points with two or more seeds" in r.stdout, r.stdout
    line = next(l for l in r.stdout.splitlines() if l.split() and l.split()[0] == "1")
    slope, below, above, every = map(float, line.split()[1:])
    assert abs(slope - 1.0) < 1e-6
    s = math.log(1.2) * 2 ** 0.5
    assert abs(below - s) < 1e-3 and abs(above - s) < 1e-3 and abs(every - s) < 1e-3
    zero = next(l for l in r.stdout.splitlines() if l.split() and l.split()[0] == "0")
    assert "non-positive" in zero  # the level-0 point has a seed below zero at offset 0


def test_bad_input_is_one_line(tmp_path):
    r = run(str(tmp_path))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "results.csv" in r.stderr
    d = write_results(tmp_path / "s", [1.0, 2.0, 3.0], 1.1)
    r = run(str(d), "--column", "nope")
    assert r.returncode == 2 and "nope" in r.stderr
    r = run(str(d), "--offsets", "a,b")
    assert r.returncode == 2 and "--offsets" in r.stderr

"""tools/seed_stats, which compares the seeds' time averages of l_st and N (issue 19)."""
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "seed_stats"


def stats(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=60)


def write_run(path, n_scale, t_end=10.0):
    """Write a run file with t = 0..t_end, N = n_scale t, l_st = 2 t."""
    t = np.arange(0.0, t_end + 0.5)
    with h5py.File(path, "w") as h:
        h.create_dataset("series/t", data=t)
        h.create_dataset("series/n_adherent", data=n_scale * t)
        h.create_dataset("series/streamer_length", data=2.0 * t)
    return path


def test_group_statistics_and_the_reference_against_them(tmp_path):
    # over [2, 8] the mean of t is 5: N-bar = 5 s, l-bar = 10 for every run
    a = [write_run(tmp_path / f"a{s}.h5", s) for s in (10, 20, 30)]
    short = write_run(tmp_path / "short.h5", 99, t_end=6.0)
    ref = write_run(tmp_path / "ref.h5", 40)
    r = stats("--window", "2,8", "A=" + ",".join(map(str, a + [short])), "--ref", f"R={ref}")
    assert r.returncode == 0, r.stderr
    # N-bar 50, 100, 150: mean 100, s.d. 50; the short run is listed and left out
    assert "| A | 3 | 10.0 ± 0.0 | 100 ± 50 |" in r.stdout, r.stdout
    assert "short.h5 (incomplete, left out)" in r.stdout
    # the reference's N-bar 200 is (200 - 100) / 50 = +2.0 s.d. above the group
    assert "R against A: l̄_st (the group's s.d. is 0), N̄ +2.0 s.d." in r.stdout, r.stdout
    # one more run of A: 100 +- t(0.975, 2) 50 sqrt(4/3) = 100 +- 248.4, so 200 is inside it
    assert "N̄ -148 to 348: inside" in r.stdout, r.stdout
    far = write_run(tmp_path / "far.h5", 80)  # N-bar 400
    r = stats("--window", "2,8", "A=" + ",".join(map(str, a)), "--ref", f"F={far}")
    assert "F in A's 95 % prediction interval for one more run: l̄_st 10.0 to 10.0: inside, " \
           "N̄ -148 to 348: outside" in r.stdout, r.stdout


def test_welch_t_between_two_groups(tmp_path):
    a = [write_run(tmp_path / f"a{s}.h5", s) for s in (10, 20, 30)]   # N-bar 50, 100, 150
    b = [write_run(tmp_path / f"b{s}.h5", s) for s in (30, 40, 50)]   # 150, 200, 250
    r = stats("--window", "2,8", "A=" + ",".join(map(str, a)), "B=" + ",".join(map(str, b)))
    assert r.returncode == 0, r.stderr
    # (100 - 200) / sqrt(50^2/3 + 50^2/3) = -2.449
    assert "A against B (Welch's t of the means): l̄_st (no scatter), N̄ -2.4" in r.stdout, r.stdout


def test_bad_input_is_one_line_and_status_2(tmp_path):
    a = write_run(tmp_path / "a.h5", 1)
    for args, key in ((["--window", "5,3", f"A={a}"], "--window"),
                      (["--window", "x", f"A={a}"], "--window"),
                      (["--window", "20,30", f"A={a}"], "no output rows"),
                      (["--window", "2,8", "A"], "NAME=RUN.h5"),
                      (["--window", "2,8", f"A={tmp_path / 'missing.h5'}"], "no file")):
        r = stats(*args)
        assert r.returncode == 2 and key in r.stderr and len(r.stderr.splitlines()) == 1, r.stderr

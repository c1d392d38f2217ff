"""pbem sweep (issue 21): SWEEP.toml, --dry-run, the Dask engine end to end, nothing lost.

The slow tests run 4 short box runs (2 cases x 2 seeds, no bodies, 300 steps, ~2 s each) on a 2-worker
LocalCluster and compare results.csv with the same runs made directly (exact equality:
the runs are deterministic and a restart continues bit for bit).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import threading
import time
import tomllib
from pathlib import Path

import pytest

from pbem.cli import main
from pbem.errors import InputError
from pbem.sim import sweep as S
from pbem.scene import dump_toml

BASE = """\
[domain]
box = [20.0, 10.0, 10.0]
flow = [1.0, 0.0, 0.0]
[ewald]
tol = 1e-5
[cells]
radius = 1.0
influx_rate = 4.0
seed = 3
[[cells.place]]
position = [6.0, 5.0, 5.0]
state = "wall"
[[cells.place]]
position = [8.0, 3.0, 4.0]
state = "wall"
[adhesion]
k = 10.0
c = 50.0
r_ad = 3.0
r_det = 6.0
[time]
t_end = 30.0
dt = 0.1
[output]
every = 1.0
checkpoint_every = 5.0
"""

MINIMAL = """\
scene = "base.toml"
seeds = [1, 2]
[vary]
"adhesion.r_ad" = [2.5, 3.5]
"""


def write_sweep(tmp: Path, text: str = MINIMAL, name: str = "sweep.toml") -> Path:
    """Write base.toml and SWEEP.toml into tmp; return the sweep file."""
    (tmp / "base.toml").write_text(BASE)
    p = tmp / name
    p.write_text(text)
    return p


def read_csv(p: Path) -> list[dict]:
    with open(p, newline="") as f:
        return list(csv.DictReader(f))


# ------------------------------------------------------------------------- the file
def test_minimal_file_gives_the_product_times_seeds(tmp_path):
    """The issue's minimal file: 2 values x 2 seeds, named by value and seed, each scene set."""
    sw = S.load_sweep(write_sweep(tmp_path))
    assert [r.name for r in sw.runs] == ["r_ad=2.5,seed=1", "r_ad=2.5,seed=2",
                                         "r_ad=3.5,seed=1", "r_ad=3.5,seed=2"]
    assert sw.keys == ["adhesion.r_ad"]
    assert [(r.scene.adhesion.r_ad, r.scene.cells.seed) for r in sw.runs] == [
        (2.5, 1), (2.5, 2), (3.5, 1), (3.5, 2)]
    assert all(r.scene.adhesion.k == 10.0 and r.scene.time.t_end == 30.0 for r in sw.runs)


def test_grid_cases_overrides_and_bare_dotted_keys(tmp_path):
    """[vary] (bare dotted keys too) x [[case]] union, [override] applied to all, a repeated
    case merged, a column's value from the base where a case does not set it."""
    text = """\
scene = "base.toml"
seeds = [7]
[override]
time.t_end = 10.0
"output.average_from" = 2.0
[vary]
adhesion.k = [10, 100.0]
adhesion.c = [50.0, 1e5]
[[case]]
"adhesion.r_det" = 9.0
[[case]]
"adhesion.k" = 10
"adhesion.c" = 50.0
"""
    sw = S.load_sweep(write_sweep(tmp_path, text))
    names = [r.name for r in sw.runs]
    assert names == ["k=10,c=50,seed=7", "k=10,c=100000,seed=7", "k=100,c=50,seed=7",
                     "k=100,c=100000,seed=7", "r_det=9,seed=7"]
    assert sw.merged == 1  # the second [[case]] is the grid's first point
    assert sw.keys == ["adhesion.k", "adhesion.c", "adhesion.r_det"]
    last = sw.runs[-1]
    assert [sw.value(last, k) for k in sw.keys] == [10.0, 50.0, 9.0]  # k, c from the base
    assert all(r.scene.time.t_end == 10.0 and r.scene.output.average_from == 2.0 for r in sw.runs)


def test_paper_scene_and_toml_round_trip(tmp_path):
    """scene = "paper" with its variant; a run's scene.toml reads back as the same dict."""
    p = tmp_path / "s.toml"
    p.write_text('scene = "paper"\nvariant = "coarse"\nseeds = [1]\n'
                 '[vary]\n"adhesion.r_det" = [6.0, 18.0]\n[override]\n"time.t_end" = 40.0\n')
    sw = S.load_sweep(p)
    assert sw.source == "paper (coarse, staggered, step record)" and len(sw.runs) == 2
    for r in sw.runs:
        assert tomllib.loads(dump_toml(r.raw, "a header\nin two lines")) == r.raw
    assert len(sw.runs[0].scene.bodies) == 6


BAD = {  # SWEEP.toml text -> the key its one-line error names
    "unknown_top": ("colour = 1\n" + MINIMAL, "colour"),
    "no_scene": ('seeds = [1]\n', "scene"),
    "scene_missing": ('scene = "nope.toml"\n', "scene"),
    "variant_without_paper": ('scene = "base.toml"\nvariant = "full"\n', "variant"),
    "step_without_paper": ('scene = "base.toml"\nstep = "fast"\n', "step"),
    "step_unknown": ('scene = "paper"\nstep = "quick"\n', "step"),
    "seeds_empty": ('scene = "base.toml"\nseeds = []\n', "seeds"),
    "seeds_repeat": ('scene = "base.toml"\nseeds = [1, 1]\n', "seeds"),
    "seeds_float": ('scene = "base.toml"\nseeds = [1.5]\n', "seeds"),
    "vary_empty": ('scene = "base.toml"\n[vary]\n"adhesion.r_ad" = []\n', "vary.adhesion.r_ad"),
    "vary_not_list": ('scene = "base.toml"\n[vary]\n"adhesion.r_ad" = 3.0\n', "vary.adhesion.r_ad"),
    "vary_unknown_key": ('scene = "base.toml"\n[vary]\n"adhesion.r_adx" = [1.0]\n',
                         "vary.adhesion.r_adx"),
    "vary_unknown_section": ('scene = "base.toml"\n[vary]\n"glue.k" = [1.0]\n', "vary.glue.k"),
    "vary_bad_value": ('scene = "base.toml"\n[vary]\n"adhesion.k" = [10.0, -1.0]\n',
                       "vary.adhesion.k"),
    "vary_seed": ('scene = "base.toml"\n[vary]\n"cells.seed" = [1, 2]\n', "vary.cells.seed"),
    "case_unknown_key": ('scene = "base.toml"\n[[case]]\n"time.dtt" = 0.1\n', "case[0]"),
    "case_empty": ('scene = "base.toml"\n[[case]]\n', "case[0]"),
    "override_bad": ('scene = "base.toml"\n[override]\n"time.t_end" = "long"\n', "override.time.t_end"),
    "cluster_kind": ('scene = "base.toml"\n[cluster]\nkind = "lsf"\n', "cluster.kind"),
    "cluster_unknown": ('scene = "base.toml"\n[cluster]\nnodes = 3\n', "cluster.nodes"),
    "slurm_no_memory": ('scene = "base.toml"\n[cluster]\nkind = "slurm"\ncores = 4\n', "cluster.memory"),
    "slurm_bad_walltime": ('scene = "base.toml"\n[cluster]\nkind = "slurm"\ncores = 4\n'
                           'memory = "8GB"\nwalltime = "a day"\n', "cluster.walltime"),
    "local_with_queue": ('scene = "base.toml"\n[cluster]\nqueue = "normal"\n', "cluster.queue"),
    "not_toml": ('scene = "base.toml\n', "sweep.toml"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_one_line_naming_the_key(tmp_path, capsys, case):
    """Each bad SWEEP.toml: exit 2, one line on stderr naming the key, no traceback, DIR not made."""
    text, key = BAD[case]
    p = write_sweep(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("pbem: error: ") and err.split(": ")[2].endswith(key), err
    print(err.strip())
    assert not out.exists()


def test_bad_command_line(tmp_path, capsys):
    """--workers 0 and a sweep file that does not exist: one line, exit 2."""
    p = write_sweep(tmp_path)
    assert main(["sweep", str(p), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert main(["sweep", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("pbem: error: --workers") and "none.toml" in err[1]


def test_bad_threads_are_one_line(tmp_path, capsys):
    """--threads 0, and --threads 2 with a scheduler's workers (they set their own): one line
    naming --threads, exit 2, DIR not made."""
    p = write_sweep(tmp_path)
    out = tmp_path / "o"
    assert main(["sweep", str(p), "--out", str(out), "--threads", "0"]) == 2
    assert main(["sweep", str(p), "--out", str(out), "--threads", "2",
                 "--scheduler", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(e.startswith("pbem: error: --threads") for e in err), err
    assert "only with a cluster of this machine" in err[1]
    assert not out.exists()


def test_threads_reach_the_workers_and_the_runs():
    """--threads T: each worker process of the local cluster starts with T numba/BLAS threads
    and a run takes them (at most the worker's own NUMBA_NUM_THREADS); the default stays 1."""
    from distributed import Client

    from pbem.sim import cluster

    assert cluster.thread_env() == cluster.THREAD_ENV
    lc = cluster.local_cluster(1, threads=2)
    try:
        with Client(lc) as client:
            env = next(iter(client.run(lambda: {k: os.environ.get(k) for k in cluster.THREAD_ENV}).values()))
            assert env == {k: "2" for k in cluster.THREAD_ENV}
            got = client.submit(S._run_threads, 2, pure=False).result()
            over = client.submit(S._run_threads, 8, pure=False).result()
            one = client.submit(S._run_threads, 1, pure=False).result()
        assert (got, over, one) == (2, 2, 1)
    finally:
        lc.close()


def test_dry_run_lists_runs_and_cost_and_writes_nothing(tmp_path, capsys):
    """--dry-run: one line per run (steps, cells, cost, state) and the total; no DIR."""
    p = write_sweep(tmp_path)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--dry-run", "--workers", "2"]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert "4 run(s)" in lines[0]
    rows = [ln.split() for ln in lines[2:6]]
    assert [r[0] for r in rows] == ["r_ad=2.5,seed=1", "r_ad=2.5,seed=2", "r_ad=3.5,seed=1",
                                    "r_ad=3.5,seed=2"]
    assert all(r[1] == "300" and r[2] == "82" and r[-1] == "new" for r in rows)
    # 300 steps x 82 cells x 2e-4 s = 4.9 s per run, 19.7 s in all, 9.8 s on 2 workers
    assert "estimated cost: 20 s of one core" in lines[6] and "~10 s on 2 worker(s)" in lines[6]
    assert not out.exists()


def test_only_selects_runs_by_name_and_a_pattern_matching_none_is_one_line(tmp_path, capsys):
    """--only 'r_ad=3.5,*': --dry-run costs the two runs it selects and lists the others as
    not selected; a pattern that matches no run name is one line naming --only, exit 2."""
    p = write_sweep(tmp_path)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--dry-run", "--workers", "1",
                 "--only", "r_ad=3.5,*"]) == 0
    lines = capsys.readouterr().out.splitlines()
    states = {ln.split()[0]: ln.rsplit("  ", 1)[1] for ln in lines[2:6]}  # the last column
    assert states == {"r_ad=2.5,seed=1": "new, not selected (--only)",
                      "r_ad=2.5,seed=2": "new, not selected (--only)",
                      "r_ad=3.5,seed=1": "new", "r_ad=3.5,seed=2": "new"}, lines
    # 2 runs x 4.9 s to run, of 19.7 s in all
    assert "20 s of one core in all, 10 s still to run" in lines[6], lines[6]
    assert main(["sweep", str(p), "--out", str(out), "--only", "r_ad=3,*"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pbem: error: --only: 'r_ad=3,*' matches none") and err.count("\n") == 1
    assert not out.exists()


def test_dry_run_calibrates_the_cost_on_finished_runs(tmp_path, capsys):
    """Two runs finished in one piece at 3x the estimate (and one continued run at 10x, left
    out of the calibration but done): the one run still to do is estimated at 3 x 4.9 s = 15 s."""
    p = write_sweep(tmp_path)
    out = tmp_path / "out"
    sw = S.load_sweep(p)
    S.prepare(sw, out)
    for r, wall, restarted in zip(sw.runs[:3], (3.0, 3.0, 10.0), (False, False, True)):
        d = S.run_dir(out, r)
        est = S.estimate(r.scene)["seconds"]
        (d / S.RESULT_FILE).write_text(json.dumps({"status": "ok", "scene": S.canonical(r.raw),
                                                   "wall_time_s": wall * est, "restarted": restarted}))
        (d / "summary.json").write_text("{}")
    assert main(["sweep", str(p), "--out", str(out), "--dry-run", "--workers", "1"]) == 0
    last = capsys.readouterr().out.splitlines()[-1]
    assert "15 s still to run" in last, last
    assert "3 x the constant of scenes without bodies" in last and "2 finished one-piece run(s)" in last


def test_a_folder_holding_another_sweep_is_refused(tmp_path, capsys):
    """DIR prepared for one base scene refuses a sweep of another (k changed by [override]);
    a t_end change is the same sweep (continued)."""
    p = write_sweep(tmp_path)
    out = tmp_path / "out"
    S.prepare(S.load_sweep(p), out)
    before = sorted(x.name for x in (out / "runs").iterdir())
    q = write_sweep(tmp_path, MINIMAL + '[override]\n"time.t_end" = 80.0\n', "longer.toml")
    S.check_out(S.load_sweep(q), out)  # no error
    q = write_sweep(tmp_path, MINIMAL + '[override]\n"adhesion.k" = 20.0\n', "other.toml")
    assert main(["sweep", str(q), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "different sweep" in err and err.count("\n") == 1
    assert sorted(x.name for x in (out / "runs").iterdir()) == before


def test_unreachable_scheduler_is_one_line_and_dir_untouched(tmp_path, capsys, monkeypatch):
    from pbem.sim import cluster

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT", "1s")
    p = write_sweep(tmp_path)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--scheduler", "tcp://127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pbem: error: --scheduler: cannot reach tcp://127.0.0.1:9") and err.count("\n") == 1
    assert not out.exists()


def test_tables_mean_and_sd_over_seeds(tmp_path):
    """summary.csv: mean and sample s.d. over the ok seeds; a failed seed is counted, not averaged."""
    sw = S.load_sweep(write_sweep(tmp_path, MINIMAL.replace("[1, 2]", "[1, 2, 3]")))
    res = {}
    for i, r in enumerate(sw.runs):
        res[r.name] = {"status": "ok", "l_st_mean": float(i), "N_mean": 2.0 * i, "E": None,
                       "mu_s": 1.0, "dissociations": 0, "breakoffs": 2, "breakoff_cells": 5,
                       "breakoff_max_cells": 4, "wall_time_s": 1.0}
    res[sw.runs[5].name] = {"status": "failed: blow-up"}
    S.write_tables(sw, tmp_path, res)
    rows = read_csv(tmp_path / "results.csv")
    assert list(rows[0]) == ["run", "adhesion.r_ad", "seed", "l_st_mean", "N_mean", "E", "mu_s",
                             "dissociations", "breakoffs", "breakoff_cells",
                             "breakoff_max_cells", "status", "wall_time_s", "peak_rss_mib"]
    assert rows[0]["breakoffs"] == "2" and rows[0]["breakoff_max_cells"] == "4"
    assert rows[5]["status"] == "failed: blow-up" and rows[5]["l_st_mean"] == ""
    summ = read_csv(tmp_path / "summary.csv")
    assert [s["adhesion.r_ad"] for s in summ] == ["2.5", "3.5"]
    assert summ[0]["l_st_mean"] == "1.0" and summ[0]["l_st_mean_sd"] == "1.0"
    assert summ[1]["ok"] == "2" and summ[1]["l_st_mean"] == "3.5"
    assert float(summ[1]["l_st_mean_sd"]) == pytest.approx(0.5 ** 0.5)
    assert summ[0]["E"] == "" and summ[0]["mu_s_sd"] == "0.0"


@pytest.mark.parametrize("kind,expect", [
    ("slurm", ["#SBATCH -p long", "#SBATCH -A proj7", "#SBATCH -n 1", "#SBATCH --cpus-per-task=8",
               "#SBATCH --mem=32G", "#SBATCH -t 12:00:00", "--nworkers 8", "--nthreads 1"]),
    ("pbs", ["#PBS -q long", "#PBS -A proj7", "#PBS -l select=1:ncpus=8:mem=32GB",
             "#PBS -l walltime=12:00:00", "--nworkers 8", "--nthreads 1"]),
])
def test_batch_job_script_has_the_cluster_table(tmp_path, kind, expect):
    """[cluster] kind slurm / pbs: the job script holds cores, memory, walltime, queue, account,
    single-threaded workers and the thread variables (nothing is submitted)."""
    from pbem.sim import cluster

    text = (MINIMAL + f'[cluster]\nkind = "{kind}"\ncores = 8\nmemory = "32GiB"\n'
            'walltime = "12:00:00"\nqueue = "long"\naccount = "proj7"\n'
            'prologue = ["source /opt/pbem/.venv/bin/activate"]\n')
    sw = S.load_sweep(write_sweep(tmp_path, text))
    script = cluster.job_script(sw.cluster)
    for s in expect + ["export NUMBA_NUM_THREADS=1", "export OPENBLAS_NUM_THREADS=1",
                       "source /opt/pbem/.venv/bin/activate"]:
        assert s in script, (s, script)


# ------------------------------------------------------------------------- on Dask (slow)
DIRECT = """\
import json, sys
from pbem.sim import sweep as S
from pbem.sim.run import run_dynamic
sw = S.load_sweep(sys.argv[1])
print(json.dumps({r.name: S.numbers_of(run_dynamic(r.scene, sys.argv[2] / __import__("pathlib").Path(r.name),
                                                   progress=lambda m: None)) for r in sw.runs}))
"""


def test_tasks_are_submitted_costliest_first(monkeypatch):
    """run_tasks submits in order of falling cost (a worker takes its first two tasks as they
    arrive, before priorities count) and gives each its cost as Dask priority."""
    import distributed

    from pbem.sim import cluster

    class Future:
        def __init__(self, key, payload):
            self.key, self.payload, self.status = key, payload, "finished"

        def result(self):
            return {"got": self.payload}

        def release(self):
            pass

    class Client:
        submitted: list = []

        def submit(self, fn, payload, key, pure, retries, priority):
            self.submitted.append((payload["name"], priority))
            return Future(key, payload)

    monkeypatch.setattr(distributed, "as_completed", lambda fs: iter(fs))
    client, done = Client(), []
    tasks = [(n, {"name": n}, cost) for n, cost in (("a", 5.0), ("b", 300.0), ("c", 40.0), ("d", 300.5))]
    cluster.run_tasks(client, lambda p: p, tasks, lambda n, r, e: done.append((n, r, e)))
    assert client.submitted == [("d", 300), ("b", 300), ("c", 40), ("a", 5)]
    assert sorted(n for n, _, _ in done) == ["a", "b", "c", "d"]
    assert all(r == {"got": {"name": n}} and e is None for n, r, e in done)


@pytest.fixture(scope="module")
def direct(tmp_path_factory):
    """The 4 runs of the minimal sweep made directly with run_dynamic, one after the other, in a
    process with a worker's thread settings (cluster.THREAD_ENV: the rheology fits' BLAS sums
    depend on the thread count in the last bit): {name: numbers}."""
    import subprocess
    import sys

    from pbem.sim import cluster

    tmp = tmp_path_factory.mktemp("direct")
    p = write_sweep(tmp)
    r = subprocess.run([sys.executable, "-c", DIRECT, str(p), str(tmp / "runs")], check=True,
                       capture_output=True, text=True, env={**os.environ, **cluster.THREAD_ENV})
    return json.loads(r.stdout)


def assert_same_as_direct(rows: list[dict], direct: dict) -> None:
    assert sorted(r["run"] for r in rows) == sorted(direct)
    for r in rows:
        assert r["status"] == "ok", r
        ref = direct[r["run"]]
        for c in S.NUMBER_COLUMNS:
            assert r[c] == S._cell(ref[c]), (r["run"], c, r[c], ref[c])  # exact: repr of floats
    assert any(direct[n]["E"] is not None for n in direct)  # E and mu_s do reach the table


@pytest.mark.slow
def test_local_cluster_end_to_end_then_rerun_skips(tmp_path, direct, capsys):
    """pbem sweep on a 2-worker LocalCluster: results.csv = the direct runs' numbers exactly,
    summary.csv over the seeds; run again on the same DIR: every run skipped, nothing rewritten."""
    p = write_sweep(tmp_path)
    out = tmp_path / "out"
    t0 = time.perf_counter()
    assert main(["sweep", str(p), "--out", str(out), "--workers", "2"]) == 0
    took = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert "local cluster of 2 single-threaded worker process(es)" in err and "dashboard" in err
    assert "4/4 runs done, 0 failed" in err
    rows = read_csv(out / "results.csv")
    assert_same_as_direct(rows, direct)
    assert [r["adhesion.r_ad"] for r in rows] == ["2.5", "2.5", "3.5", "3.5"]
    assert [r["seed"] for r in rows] == ["1", "2", "1", "2"]
    summ = read_csv(out / "summary.csv")
    assert summ[0]["seeds"] == "2" and summ[0]["ok"] == "2"
    a, b = (float(direct[f"r_ad=2.5,seed={s}"]["l_st_mean"]) for s in (1, 2))
    assert float(summ[0]["l_st_mean"]) == pytest.approx((a + b) / 2, rel=1e-15)
    for r in rows:  # each run's own folder: its scene, outputs, the sweep's record
        d = out / "runs" / r["run"]
        assert tomllib.loads((d / "scene.toml").read_text())["adhesion"]["r_ad"] == float(r["adhesion.r_ad"])
        assert all((d / f).is_file() for f in ("run.h5", "summary.json", "streamer.png", "result.json"))
    mtimes = {f: f.stat().st_mtime_ns for f in out.glob("runs/*/*")}
    t1 = time.perf_counter()
    assert main(["sweep", str(p), "--out", str(out)]) == 0
    assert time.perf_counter() - t1 < 5.0
    assert "all 4 run(s) finished before (skipped)" in capsys.readouterr().err
    assert {f: f.stat().st_mtime_ns for f in out.glob("runs/*/*")} == mtimes
    assert read_csv(out / "results.csv") == rows
    # an [override] of a step control goes to the runs still to finish: finished ones stay done
    q = write_sweep(tmp_path, MINIMAL + '[override]\n"time.tol" = 0.1\n', "tighter.toml")
    assert main(["sweep", str(q), "--out", str(out)]) == 0
    assert "all 4 run(s) finished before (skipped)" in capsys.readouterr().err
    assert {f: f.stat().st_mtime_ns for f in out.glob("runs/*/*")} == mtimes
    # a t_end before the runs' checkpoints cannot continue them: refused, nothing touched
    q = write_sweep(tmp_path, MINIMAL + '[override]\n"time.t_end" = 20.0\n', "shorter.toml")
    assert main(["sweep", str(q), "--out", str(out), "--dry-run"]) == 2
    assert main(["sweep", str(q), "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all("cannot be continued" in e and "time.t_end" in e for e in err), err
    assert {f: f.stat().st_mtime_ns for f in out.glob("runs/*/*")} == mtimes
    print(f"end to end: {took:.1f} s")


@pytest.mark.slow
def test_only_runs_the_selected_run_and_leaves_the_others_pending(tmp_path, direct, capsys):
    """--only one run name: that run finishes with the direct run's numbers, the other three
    are 'pending' in results.csv with nothing of theirs run (no run.h5)."""
    p = write_sweep(tmp_path)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "1",
                 "--only", "r_ad=2.5,seed=2"]) == 0
    err = capsys.readouterr().err
    assert "1/1 runs done" in err and "3 unfinished run(s) not selected by --only" in err
    rows = {r["run"]: r for r in read_csv(out / "results.csv")}
    for c in S.NUMBER_COLUMNS:
        assert rows["r_ad=2.5,seed=2"][c] == S._cell(direct["r_ad=2.5,seed=2"][c]), c
    assert [rows[n]["status"] for n in sorted(rows)] == ["pending", "ok", "pending", "pending"]
    # the worker's peak memory, MiB: numpy, numba and the run's arrays, well under the machine's
    assert 50.0 < float(rows["r_ad=2.5,seed=2"]["peak_rss_mib"]) < 4096.0
    assert sorted(x.parent.name for x in out.glob("runs/*/run.h5")) == ["r_ad=2.5,seed=2"]


@pytest.mark.slow
def test_a_failing_case_is_reported_and_the_others_finish(tmp_path, direct):
    """A case that blows up (time.speed_limit below the flow speed) is 'failed: <its line>' in
    results.csv; the sweep's other runs finish with the direct runs' numbers; status 1."""
    text = ('scene = "base.toml"\nseeds = [1]\n[[case]]\n"adhesion.r_ad" = 2.5\n'
            '[[case]]\n"adhesion.r_ad" = 3.5\n"time.speed_limit" = 0.5\n'
            '[[case]]\n"adhesion.r_ad" = 3.5\n')
    p = write_sweep(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "2"]) == 1
    rows = {r["run"]: r for r in read_csv(out / "results.csv")}
    bad = rows["r_ad=3.5,speed_limit=0.5,seed=1"]
    assert bad["status"].startswith("failed: blow-up in the step from t = 0") and "speed_limit" in bad["status"]
    assert "\n" not in bad["status"] and bad["l_st_mean"] == ""
    assert_same_as_direct([rows["r_ad=2.5,seed=1"], rows["r_ad=3.5,seed=1"]],
                          {k: direct[k] for k in ("r_ad=2.5,seed=1", "r_ad=3.5,seed=1")})


def test_a_second_local_cluster_takes_another_dashboard_port_without_a_warning():
    """Port 8787 taken (another sweep on the machine): the cluster starts, its dashboard is on
    another port, and Dask's multi-line "Port 8787 is already in use" warning is not shown."""
    import socket
    import warnings

    from distributed import Client

    from pbem.sim import cluster

    held = socket.socket()
    try:
        held.bind(("127.0.0.1", 8787))
        held.listen(1)
    except OSError:  # already taken by something else: the case under test
        held.close()
        held = None
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            lc = cluster.local_cluster(1)
        try:
            with Client(lc) as client:
                assert ":8787/" not in client.dashboard_link
        finally:
            lc.close()
        assert not [w for w in caught if "already in use" in str(w.message)]
    finally:
        if held is not None:
            held.close()


@pytest.mark.slow  # ~35 s: the cluster's close waits for workers that lost their scheduler
def test_closing_in_the_worst_order_prints_nothing_from_the_workers(capfd):
    """The scheduler closed before its workers (the race behind a heartbeat's CommClosedError
    traceback at a stop): after quiet_workers the workers print nothing. (Without it, this
    order makes the worker log "distributed.core - INFO - Received 'close-stream'".)"""
    import time as _time

    from distributed import Client

    from pbem.sim import cluster

    lc = cluster.local_cluster(1)
    client = Client(lc)
    cluster.quiet_workers(client)
    client.close()
    lc.sync(lc.scheduler.close)
    _time.sleep(2.0)
    lc.close()
    err = capfd.readouterr().err
    assert "distributed." not in err and "Traceback" not in err, err


@pytest.mark.slow
def test_a_killed_worker_loses_nothing(tmp_path, direct):
    """kill -9 of a worker process while it runs a run: Dask reschedules the task, which
    continues from the run's own checkpoint; every run ends with the undisturbed numbers."""
    from distributed import Client

    from pbem.sim import cluster
    from pbem.sim.run import RUN_FILE

    p = write_sweep(tmp_path)
    out = tmp_path / "out"
    # numba's thread count stays this process's own (Dask's pre-spawn variables, OMP_NUM_THREADS
    # and the like, are written into this process's environ by the nannies, which live here,
    # before each spawn: by design, and read by nothing that already runs)
    before = os.environ.get("NUMBA_NUM_THREADS")
    lc = cluster.local_cluster(2)
    client = Client(lc)
    try:
        assert set(client.run(lambda: os.environ.get("NUMBA_NUM_THREADS")).values()) == {"1"}
        # and not in this process, whose numba runs with its own threads (CI sets none)
        assert os.environ.get("NUMBA_NUM_THREADS") == before
        box = {}
        th = threading.Thread(target=lambda: box.update(
            res=S.run_sweep(S.load_sweep(p), out, scheduler=lc.scheduler_address,
                            log=lambda m: None)))
        th.start()
        victim = None
        deadline = time.time() + 60
        while victim is None and time.time() < deadline:
            time.sleep(0.2)
            # a run past its first checkpoint (written before run_dynamic says "stepping"), so
            # that the killed task must continue from it however loaded the machine is
            started = [d for d in out.glob("runs/*") if (d / RUN_FILE).exists()
                       and (d / "run.log").exists() and "stepping t =" in (d / "run.log").read_text()
                       and not (d / "summary.json").exists()]
            if not started:
                continue
            time.sleep(0.6)  # some steps and checkpoints into the run
            busy = {w: keys for w, keys in client.processing().items() if keys}
            pids = client.run(os.getpid)
            ready = {d.name for d in started}
            for w, keys in busy.items():
                name = next(iter(keys)).split("pbem-run-", 1)[1].rsplit("-", 1)[0]
                if name in ready and not (out / "runs" / name / "summary.json").exists():
                    victim = (name, pids[w])
                    break
        assert victim is not None, "no run in progress to kill"
        os.kill(victim[1], signal.SIGKILL)
        th.join(timeout=120)
        assert not th.is_alive()
        # the respawned worker ignores SIGINT as the first ones do (cluster.dask_setup), so
        # a Ctrl-C at the terminal stays the driver's
        client.wait_for_workers(2, timeout=60)
        ign = client.run(lambda: signal.getsignal(signal.SIGINT) == signal.SIG_IGN)
        assert victim[1] not in client.run(os.getpid).values() and set(ign.values()) == {True}, ign
    finally:
        client.close()
        lc.close()
    assert os.environ.get("NUMBA_NUM_THREADS") == before  # the respawn too
    rows = read_csv(out / "results.csv")
    assert_same_as_direct(rows, direct)
    res = json.loads((out / "runs" / victim[0] / "result.json").read_text())
    assert res["restarted"] and res["note"] == ""  # continued from its own checkpoint
    from pbem.output.runfile import read_root_attrs

    restarts = json.loads(read_root_attrs(out / "runs" / victim[0] / RUN_FILE)["restarts"])
    assert len(restarts) == 1 and restarts[0]["changed"] == {}
    print(f"killed the worker of {victim[0]}; it continued from t = {restarts[0]['t']}")


def wait_until_stepping(proc, out: Path, timeout: float = 120.0) -> None:
    """Wait until a run of the sweep process proc in out has started stepping; else kill it and fail."""
    from pbem.sim.run import RUN_FILE

    deadline = time.time() + timeout
    while time.time() < deadline:
        time.sleep(0.2)
        if any((d / RUN_FILE).exists() and (d / "run.log").exists()
               and "stepping t =" in (d / "run.log").read_text() for d in out.glob("runs/*")):
            return
    proc.kill()
    pytest.fail(f"no run started stepping within {timeout:.0f} s")


@pytest.mark.slow
def test_ctrl_c_at_a_terminal_stops_the_running_run_at_its_step_and_does_not_hang(tmp_path):
    """SIGINT to the driver's whole process group (Ctrl-C at a terminal, which reaches the
    LocalCluster's workers too): status 130 within seconds, not STOP_WAIT; the stepping run's
    checkpoint is at or past its last series row."""
    import os
    import subprocess
    import sys

    from pbem.output.runfile import read_checkpoint, read_series
    from pbem.sim.run import RUN_FILE

    p = write_sweep(tmp_path)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "pbem.cli", "sweep", str(p), "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                            start_new_session=True)
    wait_until_stepping(proc, out)
    time.sleep(0.5)
    t0 = time.time()
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and err.splitlines()[-1] == "pbem: interrupted", err
    assert time.time() - t0 < 60, err  # not the 300 s of STOP_WAIT
    assert "Traceback" not in err, err
    stopped = [d for d in out.glob("runs/*") if (d / "run.log").exists()
               and "sweep: stopped at t =" in (d / "run.log").read_text()]
    assert len(stopped) == 1, err
    step = int(read_checkpoint(stopped[0] / RUN_FILE)[1]["step"])
    assert step * 0.1 >= read_series(stopped[0] / RUN_FILE)["t"][-1] - 1e-9


@pytest.mark.slow
def test_sigterm_stops_the_driver_as_ctrl_c_and_a_rerun_finishes(tmp_path, direct):
    """SIGTERM to `pbem sweep` (kill, a batch job's end) while a run steps: the running run
    stops after its current step with a checkpoint there (nothing after its last grid
    checkpoint is lost), status 130, the cluster closed; the same command again continues
    that run from its checkpoint and every run ends with the undisturbed numbers."""
    import subprocess
    import sys

    from pbem.output.runfile import read_checkpoint, read_series
    from pbem.sim.run import RUN_FILE

    p = write_sweep(tmp_path)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "pbem.cli", "sweep", str(p), "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    wait_until_stepping(proc, out)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    lines = [ln for ln in err.splitlines() if ln.startswith("pbem:")]
    assert proc.returncode == 130 and lines[-1] == "pbem: interrupted", err
    assert "Traceback" not in err, err
    assert "sweep: stopping: each run stops after its current step" in err, err
    stopped = [d for d in out.glob("runs/*") if (d / "run.log").exists()
               and "sweep: stopped at t =" in (d / "run.log").read_text()]
    assert len(stopped) == 1, err  # one worker: the run that was stepping
    assert f"sweep: {stopped[0].name}: stopped at t = " in err, err
    step = int(read_checkpoint(stopped[0] / RUN_FILE)[1]["step"])
    assert step * 0.1 >= read_series(stopped[0] / RUN_FILE)["t"][-1] - 1e-9  # no row past it
    assert not (out / S.STOP_FILE).exists()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "4/4 runs done, 0 failed" in r.stderr, r.stderr  # the lock was let go
    assert_same_as_direct(read_csv(out / "results.csv"), direct)

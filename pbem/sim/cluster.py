"""The Dask layer of `pbem sweep`: a LocalCluster, an existing scheduler or a batch-system
cluster (dask-jobqueue), and the runs submitted to it. The only module that imports
distributed and dask_jobqueue; Dask does all the scheduling, retries and rescheduling.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import time
import uuid
from typing import Any, Callable, Iterator

from pbem.errors import InputError

# one thread per worker process, set before it starts (numba reads NUMBA_NUM_THREADS at import)
THREAD_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "MKL_NUM_THREADS": "1"}

RETRIES = 1          # a task that raised is run once more (it continues from its checkpoint)
CONNECT_TIMEOUT = "10s"
STOP_WAIT = 300.0    # s a stopping sweep waits for its runs to checkpoint after their current step


def thread_env(threads: int = 1) -> dict[str, str]:
    """Return THREAD_ENV with `threads` threads per worker process (pbem sweep --threads)."""
    return {k: str(int(threads)) for k in THREAD_ENV}


def local_cores() -> int:
    """Return the number of cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def local_cluster(workers: int, memory: str | None = None, log: Callable[[str], None] = print,
                  threads: int = 1):
    """Return a LocalCluster of `workers` worker processes of one Dask thread each, whose runs
    use `threads` numba/BLAS threads (thread_env set in each; default 1)."""
    from distributed import LocalCluster

    # env, not distributed.nanny.pre-spawn-environ: the nannies of a LocalCluster live in this
    # process and write pre-spawn variables into its os.environ, where numba, already running
    # with this process's threads, then refuses another NUMBA_NUM_THREADS; env is set in each
    # worker process before it runs anything (numba is imported by the first task)
    # the worker processes ignore SIGINT: a Ctrl-C at a terminal reaches the whole process
    # group, and the driver alone handles it (its runs stop at their step, run_tasks); a
    # worker would die printing a traceback. An ignored signal stays ignored in a spawned
    # process, which covers the workers while they start; the preload (dask_setup) covers a
    # worker the nanny respawns after a crash, which this process's handler no longer reaches.
    import signal
    import threading

    main = threading.current_thread() is threading.main_thread()
    before = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        with _any_dashboard_port():
            return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                env=thread_env(threads), memory_limit=memory or "auto",
                                dashboard_address=":8787", silence_logs=40, preload=[__name__])
    finally:
        if main:
            signal.signal(signal.SIGINT, before)


@contextlib.contextmanager
def _any_dashboard_port() -> Iterator[None]:
    """Start a scheduler without Dask's warning when the dashboard's port is taken.

    A second sweep on the machine finds 8787 taken: Dask then serves the dashboard on another
    port and says so in a multi-line warning; connect's log line names the port it got.
    """
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"Port \d+ is already in use", category=UserWarning)
        yield


def batch_cluster(spec: dict[str, Any]):
    """Return a dask-jobqueue SLURMCluster or PBSCluster for [cluster] (no job submitted yet).

    Each job holds `processes` (default `cores`) single-threaded worker processes; the job
    script exports THREAD_ENV, then runs the `prologue` lines (e.g. activating pbem's venv).
    """
    import dask_jobqueue

    cls = {"slurm": dask_jobqueue.SLURMCluster, "pbs": dask_jobqueue.PBSCluster}[spec["kind"]]
    kw = {"cores": spec["cores"], "processes": spec.get("processes", spec["cores"]),
          "memory": spec["memory"], "job_name": "pbem-sweep",
          "job_script_prologue": [f"export {k}={v}" for k, v in THREAD_ENV.items()]
                                 + list(spec.get("prologue", [])),
          "python": sys.executable}
    for k in ("walltime", "queue", "account", "interface"):
        if k in spec:
            kw[k] = spec[k]
    try:
        with _any_dashboard_port():
            return cls(**kw)
    except ValueError as e:
        raise InputError("cluster", f"{spec['kind']}: {e}") from None


def job_script(spec: dict[str, Any]) -> str:
    """Return the batch job script a [cluster] of kind slurm or pbs submits (nothing submitted)."""
    c = batch_cluster(spec)
    try:
        return c.job_script()
    finally:
        c.close()


def _dashboard(client) -> str:
    """Return the dashboard's address, or why there is none."""
    import importlib.util

    info = client.scheduler_info()
    if "dashboard" not in info.get("services", {}):
        return "none"
    if importlib.util.find_spec("bokeh") is None:  # the scheduler's pages need it
        return f"{client.dashboard_link} (its pages need bokeh: pip install 'bokeh>=3.1')"
    return client.dashboard_link


@contextlib.contextmanager
def connect(spec: dict[str, Any], *, scheduler: str | None, workers: int | None, n_runs: int,
            log: Callable[[str], None], threads: int = 1) -> Iterator[Any]:
    """Yield a distributed.Client: to `scheduler`, else to a new cluster of kind spec["kind"]
    (local: `workers` or one per `threads` cores, at most n_runs; slurm/pbs: spec["jobs"] jobs,
    default enough for n_runs); the cluster is closed afterwards. threads (local only): numba and
    BLAS threads of each run."""
    from distributed import Client

    if threads < 1:
        raise InputError("--threads", f"must be >= 1, got {threads}")
    if threads > 1 and (scheduler is not None or spec["kind"] != "local"):
        raise InputError("--threads", "only with a cluster of this machine (the workers of a "
                                      "scheduler or a batch job set their own threads)")
    cluster = None
    if scheduler is not None:
        if workers is not None:
            raise InputError("--workers", "only with a cluster of this machine (not with --scheduler)")
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as e:
            raise InputError("--scheduler", f"cannot reach {scheduler}: {_first(e)}") from None
        info = client.scheduler_info()
        ws = info.get("workers", {})
        nthreads = sorted({w.get("nthreads", 1) for w in ws.values()})
        log(f"sweep: scheduler {scheduler}, {len(ws)} worker(s); dashboard {_dashboard(client)}")
        if nthreads and nthreads[-1] > 1:
            log(f"sweep: warning: workers with {nthreads[-1]} threads run several runs in one "
                "process; start them with --nthreads 1 (and NUMBA_NUM_THREADS=1)")
    elif spec["kind"] == "local":
        n = workers if workers is not None else spec.get(
            "workers", max(1, min(local_cores() // threads, n_runs)))
        if n < 1:
            raise InputError("--workers", f"must be >= 1, got {n}")
        cluster = local_cluster(n, spec.get("memory"), log, threads)
        client = Client(cluster)
        each = "single-threaded worker process(es)" if threads == 1 else \
            f"worker process(es) whose runs take {threads} threads each"
        log(f"sweep: local cluster of {n} {each} ({local_cores()} cores); "
            f"dashboard {_dashboard(client)}")
        if n * threads > local_cores():
            log(f"sweep: warning: {n} worker(s) x {threads} thread(s) is more than the "
                f"{local_cores()} cores: the runs will share them")
    else:
        if workers is not None:
            raise InputError("--workers", f"not with [cluster] kind = {spec['kind']!r} "
                                          "(cluster.jobs sets the jobs)")
        cluster = batch_cluster(spec)
        per_job = spec.get("processes", spec["cores"])
        jobs = spec.get("jobs", max(1, math.ceil(n_runs / per_job)))
        cluster.scale(jobs=jobs)
        client = Client(cluster)
        log(f"sweep: {spec['kind']} cluster, {jobs} job(s) of {per_job} worker(s) submitted; "
            f"dashboard {_dashboard(client)}")
    try:
        yield client
    finally:
        if cluster is not None:
            quiet_workers(client)
        client.close()
        if cluster is not None:
            cluster.close()


def _quiet() -> None:
    logging.getLogger("distributed").setLevel(logging.CRITICAL)


def quiet_workers(client) -> None:
    """Silence Dask's logs in the workers of a cluster about to be closed (this sweep's own).

    The runs have ended by then. Closing races a worker's heartbeat against the closing
    scheduler, and a lost race logs a CommClosedError traceback (seen once at a SIGTERM stop,
    2026-12-24), which says nothing about the runs. A worker that cannot be reached is skipped.
    """
    with contextlib.suppress(Exception):
        client.run(_quiet, on_error="ignore")


def run_tasks(client, fn: Callable[[dict], dict], tasks: list[tuple[str, dict, float]],
              on_done: Callable[[str, dict | None, BaseException | None], None],
              on_stop: Callable[[], None] | None = None) -> bool | None:
    """Submit fn(payload) for each (name, payload, cost) (costliest first, RETRIES retries each)
    and call on_done(name, result, None) or on_done(name, None, error) as each one ends.

    Return None when every task ended. On Ctrl-C (or SIGTERM made one) with on_stop: call
    on_stop (which tells the tasks to end soon), go on collecting for up to STOP_WAIT s or
    until no worker is left (a Ctrl-C at a terminal reaches a LocalCluster's workers too), and
    return whether all ended; a second Ctrl-C raises at once.
    """
    from distributed import as_completed

    futures = []
    tag = uuid.uuid4().hex[:8]  # keys unique on a shared scheduler
    names = {}
    # submitted in that order too: a worker takes its first tasks (Dask's worker-saturation,
    # two per single-threaded worker) as they arrive, before a later task's priority counts
    for name, payload, cost in sorted(tasks, key=lambda t: -t[2]):
        f = client.submit(fn, payload, key=f"pbem-run-{name}-{tag}", pure=False,
                          retries=RETRIES, priority=int(min(cost, 1e9)))
        names[f.key] = name
        futures.append(f)
    ready = as_completed(futures)

    def collect(f) -> None:
        name = names[f.key]
        if f.status == "finished":
            on_done(name, f.result(), None)
        else:
            on_done(name, None, f.exception())
        f.release()

    try:
        for f in ready:
            collect(f)
        return None
    except KeyboardInterrupt:
        if on_stop is None:
            raise
    on_stop()
    deadline = time.monotonic() + STOP_WAIT
    while ready.count() and time.monotonic() < deadline:
        batch = ready.next_batch(block=False)
        for f in batch:
            collect(f)
        if not batch:
            if not client.scheduler_info().get("workers"):
                break
            time.sleep(0.5)
    return not ready.count()


def describe_error(err: BaseException | None) -> str:
    """Return a task's error as one line (a worker that kept dying: KilledWorker)."""
    from distributed import KilledWorker

    if isinstance(err, KilledWorker):
        return ("its worker died each time it ran it (KilledWorker); its run.h5 keeps the last "
                "checkpoint and a new pbem sweep continues it")
    if err is None:
        return "unknown error"
    return f"{type(err).__name__}: {_first(err)}"


def _first(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return (msg[0] if msg else type(e).__name__)[:300]


def dask_setup(worker) -> None:
    """Dask preload (local_cluster's `preload`): a worker process ignores SIGINT, the first ones
    and any its nanny respawns after a crash (a Ctrl-C at a terminal is the driver's)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)

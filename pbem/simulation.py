"""A time-dependent cell run: set-up, the step loop, output, checkpoints and restart.

The loop is deterministic given the scene and the checkpoint, so a run resumed with
--restart from its last checkpoint reproduces the run that was never stopped bit for bit
(on one rank; tests/test_dynamics.py).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import cells as C
from .dynamics import CoupledFlow, Dynamics, RunState, initial_state
from .errors import InputError, Interrupted
from .scene import Scene

RUN_FILE = "run.h5"


# what a restart may change: the end time, and the step control (a new trajectory from the
# checkpoint on, recorded in run.h5's `restarts`); anything else is another run
RESTART_MAY_CHANGE = ("t_end", "tol", "cluster_radius", "locate_events")


def scene_key(scene: Scene) -> str:
    """Return the scene as canonical JSON without the [time] keys a restart may change."""
    raw = json.loads(json.dumps(scene.raw, default=str))
    for k in RESTART_MAY_CHANGE:
        raw.get("time", {}).pop(k, None)
    return json.dumps(raw, sort_keys=True)


def _time_controls(scene: Scene) -> dict:
    """Return the step-control values a restart may change (RESTART_MAY_CHANGE but t_end)."""
    return {k: getattr(scene.time, k) for k in RESTART_MAY_CHANGE if k != "t_end"}


# ---------------------------------------------------------------------------- set-up
class PointSums:
    """Pick and keep the point-sum objects (direct or Ewald mesh) by problem size.

    pointsums.make_point_sum decides; the Ewald-mesh objects (whose grid depends on the
    sizes) are kept per power-of-two size class so set-up is paid once per class.
    """

    def __init__(self, green, tol: float):
        self.green, self.tol = green, tol
        self._cache: dict[Any, Any] = {}

    def __call__(self, n_src: int, n_tgt: int):
        """Return the point-sum object to use for n_src sources and n_tgt targets."""
        from . import pointsums as ps

        g = self.green
        direct = (not g.periodic) or (float(n_src) * n_tgt < ps.CROSSOVER_PAIRS
                                      and g.table.tol <= self.tol)
        if direct:
            key = "direct"
            if key not in self._cache:
                self._cache[key] = ps.DirectSum(g)
            return self._cache[key]
        key = ("mesh", int(round(math.log2(max(n_src, 1)))), int(round(math.log2(max(n_tgt, 1)))))
        if key not in self._cache:
            self._cache[key] = ps.EwaldMeshSum(g.box, self.tol, n_src_hint=n_src, n_tgt_hint=n_tgt)
        return self._cache[key]

    def describe(self) -> dict:
        return {str(k): v.describe() for k, v in self._cache.items()}


def build_flow(scene: Scene, prefix: str = "", progress: Callable[[str], None] | None = None,
               mesh_dir: Path | None = None):
    """Return (solver or None, CoupledFlow) for a scene: factored wall operator, sums, wall flow."""
    from .api import build_green, log

    progress = progress or log
    tol = scene.ewald.tol if (scene.ewald and scene.ewald.tol) else 1e-6
    solver = None
    wallflow = None
    if scene.bodies:
        from .api import WallSolver
        from .wallflow import WallFlow

        solver = WallSolver(scene, prefix=prefix, mesh_dir=mesh_dir, progress=progress,
                            condition=False)
        if solver.info.get("rank", 0) != 0:
            progress = lambda msg: None  # noqa: E731 - one voice under mpiexec
        green = solver.green
        sums = PointSums(green, tol)
        wtol = solver.quad.wall_sum_tol
        n_q = 3 * solver.mesh.n_elements
        wallflow = WallFlow(solver.mesh, green, solver.quad, PointSums(green, wtol)(n_q, 1000),
                            local_ratio=solver.quad.wall_local_ratio)
        base = response = None
        if green.periodic:
            from .pointsums import EwaldMeshSum

            # the base traction never changes: its grid is spread and transformed once
            base = EwaldMeshSum(green.box, wtol, n_src_hint=n_q, n_tgt_hint=1000,
                                fixed_sources=True)
            # the response to the cells changes every stage, and is a small part of the flow
            response = EwaldMeshSum(green.box, solver.quad.response_sum_tol, n_src_hint=n_q,
                                    n_tgt_hint=1000)
        t0 = time.perf_counter()
        wallflow.set_base(solver.traction0, base)
        wallflow.response_sum = response
        progress(f"wall flow at cells: {n_q} far-field sources, base flow prepared in "
                 f"{time.perf_counter() - t0:.1f} s (wall_sum_tol {wtol:g}, response_sum_tol "
                 f"{solver.quad.response_sum_tol:g})")
    else:
        green = build_green(scene)
        sums = PointSums(green, tol)
    blobs = None
    if solver is not None and solver.quad.cell_blob > 0:
        from .blobs import BlobCoupling

        blobs = BlobCoupling(solver.mesh, solver.quad.cell_blob * scene.mesh_size, scene.box)
    node_sums = PointSums(green, solver.quad.response_sum_tol) if solver is not None else None
    return solver, CoupledFlow(scene, solver, wallflow, sums, blobs, node_sums)


def wall_cells(scene: Scene, flow: CoupledFlow, progress: Callable[[str], None],
               cache_dir: Path) -> tuple[np.ndarray | None, str]:
    """Return (positions (k, 3) of the wall-adherent cells, where they came from)."""
    cs = scene.cells
    if cs.wall_adherent_file is not None:
        p = read_cell_file(cs.wall_adherent_file)
        return p, str(cs.wall_adherent_file)
    if not cs.wall_adherent:
        return None, "none"
    key = {k: scene.raw.get(k) for k in ("domain", "ewald", "mesh", "quadrature", "bodies")}
    key["cells"] = {"radius": cs.radius, "influx_rate": cs.influx_rate, "seed": cs.seed,
                    "wall_adherent": cs.wall_adherent}
    key["r_ad_wall"] = scene.adhesion.r_ad_wall
    key["time"] = [cs.wall_adherent_dt or scene.time.dt, scene.time.scheme]
    h = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:20]
    path = cache_dir / f"wallcells-{h}.csv"
    if path.is_file():
        progress(f"wall-adherent cells: {path} (cached)")
        return read_cell_file(path), str(path)
    p = generate_wall_cells(scene, flow, progress)
    cache_dir.mkdir(parents=True, exist_ok=True)
    write_cell_file(path, p, f"{cs.wall_adherent} wall-adherent cells (Appendix A.1), scene "
                             f"hash {h}")
    return p, str(path)


def generate_wall_cells(scene: Scene, flow: CoupledFlow, progress) -> np.ndarray:
    """Run the Appendix A.1 procedure: flowing cells stick within r_ad_wall of a wall, no bonds."""
    n_target = scene.cells.wall_adherent
    dt = scene.cells.wall_adherent_dt or scene.time.dt
    dyn = Dynamics(scene, flow, wall_adhesion=True, dt=dt)
    st = RunState(0, C.CellSet(), C.BondSet(),
                  np.random.default_rng([scene.cells.seed, 1]))  # its own stream
    dyn.influx(st)
    t_max = 50.0 * scene.box[0] / max(abs(scene.flow[0]), 1e-12)
    n_max = int(math.ceil(t_max / dt))
    progress(f"wall-adherent cells: Appendix A.1 pre-run until {n_target} stick "
             f"(r_ad_wall = {scene.adhesion.r_ad_wall:g})")
    bar = Progress(progress, n_target, "A.1")  # progress counts stuck cells
    while st.step < n_max:
        dyn.advance(st)
        st.step += 1
        dyn.events(st)
        n_wall = int((st.cells.state == C.WALL).sum())
        bar.update(min(n_wall, n_target), f"t={st.step * dt:.1f} wall {n_wall}/{n_target} "
                                          f"cells {st.cells.n}")
        if n_wall >= n_target:
            break
    bar.close()
    wall = st.cells.state == C.WALL
    if wall.sum() < n_target:
        raise InputError("cells.wall_adherent", f"only {int(wall.sum())} of {n_target} cells "
                                                f"stuck to a wall by t = {t_max:g}")
    return st.cells.pos[np.flatnonzero(wall)[:n_target]]


def read_cell_file(path: Path) -> np.ndarray:
    """Read cell centres (k, 3) from a text file of x y z rows ('#' comments, commas allowed)."""
    try:
        txt = Path(path).read_text().replace(",", " ")
        rows = [ln.split("#")[0].split() for ln in txt.splitlines()]
        p = np.array([[float(v) for v in r] for r in rows if r], float).reshape(-1, 3)
    except (ValueError, OSError) as e:
        raise InputError("cells.wall_adherent_file", f"{path}: not rows of x y z ({e})") from None
    return p


def write_cell_file(path: Path, p: np.ndarray, comment: str) -> None:
    """Write cell centres (k, 3) as a CSV that read_cell_file reads back exactly."""
    from .io import write_text

    lines = [f"# {comment}", "# x, y, z (units of a)"]
    lines += [f"{x!r}, {y!r}, {z!r}" for x, y, z in np.asarray(p, float)]
    write_text(Path(path), "\n".join(lines) + "\n")


# ---------------------------------------------------------------------------- progress
class StopRequest:
    """Catch SIGINT and SIGTERM during the step loop so the run ends after a whole step.

    The first signal only sets `signum`; the loop then writes a checkpoint and raises
    Interrupted. A second one restores the previous handlers and raises KeyboardInterrupt at
    once (the last checkpoint written stays valid: checkpoints are replaced atomically).
    Outside the main thread (no handlers possible) it never requests a stop.
    """

    SIGNALS = ("SIGINT", "SIGTERM")

    def __init__(self):
        self.signum = 0
        self._old = {}

    def __enter__(self) -> "StopRequest":
        import threading

        if threading.current_thread() is threading.main_thread():
            for name in self.SIGNALS:
                sig = getattr(signal, name)
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum:
            self._restore()
            raise KeyboardInterrupt
        self.signum = signum

    def _restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}

    def __exit__(self, *exc) -> None:
        self._restore()


ETA_WINDOW = 600.0  # s of wall time the progress line's rate is measured over


def duration(s: float) -> str:
    """Return s seconds as '42 s', '17 min' or '3.4 h' ('?' when not finite)."""
    if not math.isfinite(s):
        return "?"
    if s < 120.0:
        return f"{s:.0f} s"
    if s < 7200.0:
        return f"{s / 60.0:.0f} min"
    return f"{s / 3600.0:.1f} h"


class Progress:
    """A progress bar on a terminal, plain log lines every 30 s otherwise."""

    def __init__(self, progress: Callable[[str], None], total: int, what: str,
                 start: int = 0, stream=None, per_unit: float | None = None):
        """per_unit: counts per unit of simulated time (steps: 1/dt); then the line also
        gives the wall time per unit of simulated time, at the recent rate."""
        self.progress, self.total, self.what = progress, max(total, 1), what
        self.per_unit = per_unit
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = self.last = time.perf_counter()
        self.start = start
        self.every = 0.5 if self.tty else 30.0
        self.samples: deque[tuple[float, int]] = deque([(self.t0, start)])  # (time, done)

    def update(self, done: int, text: str) -> None:
        now = time.perf_counter()
        if now - self.last < self.every and done < self.total:
            return
        self.last = now
        frac = done / self.total
        # the rate over the last ETA_WINDOW s: a run whose cost per step changes (a slow patch,
        # more cells) is not judged by its start
        while len(self.samples) > 1 and now - self.samples[1][0] >= ETA_WINDOW:
            self.samples.popleft()
        t_ref, d_ref = self.samples[0]
        self.samples.append((now, done))
        rate = (done - d_ref) / max(now - t_ref, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        tail = f"ETA {duration(eta)}"
        if self.per_unit and rate > 0:
            tail = f"{duration(self.per_unit / rate)} per unit time, {tail}"
        if self.tty:
            w = 24
            bar = "#" * int(w * frac) + "-" * (w - int(w * frac))
            self.stream.write(f"\r{self.what} [{bar}] {100 * frac:5.1f}% {text} {tail}   ")
            self.stream.flush()
        else:
            self.progress(f"{self.what} {100 * frac:.1f}% {text}, {tail}")

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


# ---------------------------------------------------------------------------- the run
def check_restart(scene: Scene, restart: Path, out: Path) -> tuple[Path, bool, dict, dict]:
    """Validate a restart request; return (run file to write, in place?, arrays, attrs). Writes nothing."""
    from .runio import read_checkpoint, read_root_attrs

    if not restart.is_file():
        raise InputError("--restart", f"{restart}: file not found")
    root = read_root_attrs(restart)
    arrays, attrs = read_checkpoint(restart)
    if root.get("scene_key") != scene_key(scene):
        raise InputError("--restart", f"{restart} was written for a different scene (only "
                                      "time.t_end, time.tol, time.cluster_radius and "
                                      "time.locate_events may change on a restart)")
    t_ck = int(attrs["step"]) * scene.time.dt
    if t_ck > scene.time.t_end + 1e-9:
        raise InputError("time.t_end", f"{scene.time.t_end:g} is before the checkpoint at "
                                       f"t = {t_ck:g}")
    target = out / RUN_FILE
    in_place = target.exists() and os.path.samefile(target, restart)
    if target.exists() and not in_place:
        raise InputError("--out", f"{target} exists and is not the restart file; choose a new "
                                  "folder")
    return target, in_place, arrays, attrs


def run_dynamic(scene: Scene, out: Path, *, restart: Path | None = None, prefix: str = "",
                progress: Callable[[str], None] | None = None, built=None) -> dict:
    """Run the cells of a scene to time.t_end; write run.h5/.xdmf, summary.json, streamer.png.

    built: (solver, flow) of build_flow for a scene with the same walls and sums (only
    [time], [adhesion], [cells] or [output] differ), reused and left to the caller to destroy.
    """
    from .api import default_mesh_dir, log
    from .runio import RunFile, plot_run, write_xdmf

    progress = progress or log
    target = out / RUN_FILE
    ck = None
    if restart is not None:
        target, in_place, arrays, attrs = check_restart(scene, Path(restart), out)
        ck = (arrays, attrs)
    elif target.exists():
        raise InputError("--out", f"{target} exists: choose a new folder, or continue it with "
                                  f"--restart {target}")
    t_setup = time.perf_counter()
    solver, flow = built if built is not None else build_flow(scene, prefix=prefix, progress=progress)
    owned = solver if built is None else None  # destroyed here
    flow.timers.clear()  # this run's own timings and counts, also when the flow is reused
    flow.counts.clear()
    rank0 = solver is None or solver.info.get("rank", 0) == 0
    if not rank0:
        progress = lambda msg: None  # noqa: E731 - one voice under mpiexec
    try:
        dyn = Dynamics(scene, flow, warn=progress)
        if ck is None:
            wpos, wsrc = wall_cells(scene, flow, progress, default_mesh_dir())
            st = initial_state(scene, wpos, dyn)
        else:
            st = RunState.from_arrays(*ck)
            wsrc = "checkpoint"
        setup_s = time.perf_counter() - t_setup
        rf = _open_run_file(scene, target, restart, st, rank0)
        agree = None
        if solver is not None and solver.op is not None and solver.op.ranks > 1:
            from .operator import any_rank

            agree = lambda flag: any_rank(flag, solver.op.comm)  # noqa: E731 - all ranks stop together
        try:
            summary = _loop(scene, dyn, st, rf, progress, fresh=ck is None, agree=agree)
        except Interrupted:
            if rf is not None:
                rf.close()
                rf = None
                write_xdmf(target)  # ParaView plays what was written before the stop
            raise
        finally:
            if rf is not None:
                rf.close()
        if rank0:
            write_xdmf(target)
            plot = plot_run(out)
            summary = _summary(scene, solver, flow, dyn, summary, target, setup_s, wsrc)
            from .io import write_json

            write_json(out / "summary.json", summary)
            if ck is None and wpos is not None:
                write_cell_file(out / "wall_cells.csv", wpos, f"wall-adherent cells ({wsrc})")
            progress(f"wrote {target}, {target.with_suffix('.xdmf')}, {plot} and "
                     f"{out / 'summary.json'}")
        return summary
    finally:
        if owned is not None:
            owned.destroy()


def _open_run_file(scene: Scene, target: Path, restart, st: RunState, rank0: bool):
    """Create run.h5 (fresh), or continue the restart file truncated to its checkpoint."""
    from .runio import RunFile

    if not rank0:
        return None
    target.parent.mkdir(parents=True, exist_ok=True)
    if restart is None:
        import pbem

        return RunFile.create(target, {"pbem_version": pbem.__version__,
                                       "scene_toml": json.dumps(scene.raw, default=str),
                                       "scene_key": scene_key(scene),
                                       "seed": scene.cells.seed})
    restart = Path(restart)
    if not (target.exists() and os.path.samefile(target, restart)):
        tmp = target.with_name(target.name + ".tmp")
        shutil.copyfile(restart, tmp)
        tmp.replace(target)
    rf = RunFile.open_for_restart(target)
    rf.truncate_after(st.step * scene.time.dt)
    _record_restart(rf, scene, round(st.step * scene.time.dt, 9))  # no float noise in the log
    return rf


def _record_restart(rf, scene: Scene, t: float) -> None:
    """Append {t, step control before -> after} to run.h5's `restarts`; keep the scene current."""
    from .scene import parse_scene

    attrs = rf.root_attrs()
    before = _time_controls(parse_scene(json.loads(attrs["scene_toml"])))
    now = _time_controls(scene)
    log = json.loads(attrs["restarts"]) if "restarts" in attrs else []
    log = [r for r in log if r["t"] < t - 1e-9]  # restarts after the checkpoint were undone
    log.append({"t": t, "changed": {k: [before[k], now[k]] for k in now if before[k] != now[k]}})
    rf.set_root_attrs({"restarts": json.dumps(log),
                       "scene_toml": json.dumps(scene.raw, default=str)})
    rf.flush()


def _loop(scene: Scene, dyn: Dynamics, st: RunState, rf, progress, fresh: bool,
          agree: Callable[[bool], bool] | None = None) -> dict:
    """Step to t_end, writing series rows and snapshots every output.every, checkpoints.

    SIGINT or SIGTERM ends the loop after the current step with a checkpoint there
    (Interrupted); `agree` makes every MPI rank stop at the same step.
    """
    dt = scene.time.dt
    n_end = scene.time.n_steps
    n_out = scene.output.every_steps(dt)
    n_ck = scene.output.checkpoint_steps(dt)

    def output():
        if rf is None:
            return
        rf.append_series(dyn.metrics(st))
        ec, eb = dyn.snapshot_extras(st)
        rf.write_snapshot(st.step * dt, st.cells.ids, st.cells.pos, st.cells.state,
                          st.bonds.pairs, extra_cells=ec, extra_bonds=eb)

    def checkpoint():
        if rf is not None:
            rf.write_checkpoint(*st.arrays())
            rf.flush()

    if fresh:
        output()
        checkpoint()
    bar = Progress(progress, n_end, "run", start=st.step, per_unit=1.0 / dt)
    t0 = time.perf_counter()
    n0 = st.step
    max_cells = st.cells.n
    with StopRequest() as stop:
        if n_end > st.step:  # after the handlers are in place: a signal from now on is caught
            progress(f"stepping t = {st.step * dt:g} -> {n_end * dt:g} ({n_end - st.step} steps "
                     f"of {dt:g}); Ctrl-C or SIGTERM stops after the current step with a "
                     "checkpoint")
        while st.step < n_end:
            dyn.advance(st)
            st.step += 1
            dyn.events(st)
            max_cells = max(max_cells, st.cells.n)
            if st.step % n_out == 0:
                output()
            on_grid = st.step % n_ck == 0 or st.step == n_end
            if on_grid:
                checkpoint()
            if agree(bool(stop.signum)) if agree is not None else stop.signum:
                if not on_grid:
                    checkpoint()
                bar.close()
                raise Interrupted(stop.signum or signal.SIGTERM, st.step * dt,
                                  rf.path if rf is not None else "")
            m = dyn.metrics(st) if bar.tty or st.step % 50 == 0 else None
            if m is not None:
                bar.update(st.step, f"t={st.step * dt:.2f} cells {st.cells.n} bonds {st.bonds.m} "
                                    f"N {m['n_adherent']} l_st {m['streamer_length']:.1f}"
                                    + (f" dt/{1 << st.level}" if st.level else ""))
    bar.close()
    wall_s = time.perf_counter() - t0
    return {"steps": st.step - n0, "loop_s": wall_s, "max_cells": max_cells,
            "final": dyn.metrics(st)}


def _summary(scene, solver, flow, dyn, loop: dict, target: Path, setup_s: float, wsrc: str) -> dict:
    """Return summary.json: the static solve's fields plus `streamer` and `dynamics`."""
    from .api import summary_dict
    from .metrics import streamer_summary
    from .runio import read_series

    s = summary_dict(solver.solution()) if solver is not None else {
        "pbem_version": __import__("pbem").__version__, "bodies": [], "box": scene.box,
        "flow": list(scene.flow)}
    s["streamer"] = streamer_summary(read_series(target), scene.output.average_from,
                                     scene.time.t_end, dyn.x_face)
    steps = max(loop["steps"], 1)
    tm = {k: v for k, v in flow.timers.items()}
    tm.update({k: v for k, v in dyn.timers.items()})
    substeps = tm.pop("substeps", float(steps))
    s["dynamics"] = {
        "scheme": scene.time.scheme, "dt": scene.time.dt, "t_end": scene.time.t_end,
        "steps_this_run": loop["steps"], "loop_s": loop["loop_s"], "setup_s": setup_s,
        "per_step_s": loop["loop_s"] / steps,
        "per_step_breakdown_s": {k: v / steps for k, v in sorted(tm.items())},
        "mean_bond_substeps": substeps / steps,  # > 1: the multirate rk2 step was active
        "tol": scene.time.tol,  # adaptive rk2: sub-steps dt / 2^l (Dynamics.advance)
        "mean_substeps": dyn.counts.get("steps", steps) / steps,
        "rejected_substeps": int(dyn.counts.get("rejected", 0)),
        "solves": int(flow.counts.get("solves", 0)), "stages": int(flow.counts.get("stages", 0)),
        "max_cells": loop["max_cells"], "final": loop["final"], "wall_cells_from": wsrc,
        "point_sums": flow.sums.describe() if flow.sums else None,
        "node_point_sums": (flow.node_sums.describe()
                            if flow.node_sums is not None and flow.node_sums is not flow.sums else None),
        "wall_flow": flow.wallflow.describe() if flow.wallflow is not None else None,
        "cell_wall_blob_radius": flow.blobs.eps if flow.blobs is not None else None,
        "influx_density_per_area": (scene.cells.influx_rate / (scene.box[1] * scene.box[2])
                                    if scene.box else None),
    }
    return s

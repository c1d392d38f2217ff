"""A time-dependent cell run: set-up, the step loop, output, checkpoints and restart.

The loop is deterministic given the scene and the checkpoint, so a run resumed with
--restart from its last checkpoint reproduces the run that was never stopped bit for bit
(on one rank; tests/test_dynamics.py).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import time
from pathlib import Path
from typing import Callable

from pbem.cells.dynamics import Dynamics
from pbem.cells.flow import build_flow
from pbem.cells.state import RunState, initial_state
from pbem.errors import BlowUp, InputError, Interrupted
from pbem.scene import Scene
from pbem.sim.progress import Progress, StopRequest
from pbem.sim.series import Extremes, series_row, snapshot_fields
from pbem.sim.wallcells import wall_cells, write_cell_file

RUN_FILE = "run.h5"


# what a restart may change: the end time, and the step control (a new trajectory from the
# checkpoint on, recorded in run.h5's `restarts`); anything else is another run
# (and the memoised near-wall correction's cube and the Ewald sums' window, accuracy knobs of
# the same kind)
RESTART_MAY_CHANGE = ("time.t_end", "time.dt", "time.scheme", "time.tol", "time.cluster_radius", "time.cluster_radius_max",
                      "time.cluster_margin", "time.cluster_screen", "time.compression_explicit",
                      "time.locate_events", "time.swept_bonds", "time.gain_adapt", "time.local", "time.local_stages",
                      "time.tracer_substeps",
                      "quadrature.cell_reuse", "quadrature.ewald_window")


def scene_key(scene: Scene | dict) -> str:
    """Return the scene (or its raw TOML dict) as canonical JSON without the keys a restart may change."""
    raw = json.loads(json.dumps(scene if isinstance(scene, dict) else scene.raw, default=str))
    for k in RESTART_MAY_CHANGE:
        table, key = k.split(".")
        raw.get(table, {}).pop(key, None)
        if table in raw and not raw[table]:
            del raw[table]
    return json.dumps(raw, sort_keys=True)


def _time_controls(scene: Scene) -> dict:
    """Return the step-control values a restart may change (RESTART_MAY_CHANGE but t_end), by short key."""
    objs = {"time": scene.time, "quadrature": scene.quad}
    return {k.split(".")[1]: getattr(objs[k.split(".")[0]], k.split(".")[1])
            for k in RESTART_MAY_CHANGE if k != "time.t_end"}



def rheology_summary(series: dict, window) -> dict:
    """Return summary.json's `rheology`: E* and mu_s* over the averaging window (output.rheology)
    with the default readings (the spring's strain, the dashpot's rate), without the per-row
    data; {"error": why} when the window has fewer than 3 rows to fit."""
    from pbem.output.rheology import (DEFAULT_RATE, DEFAULT_STRAIN, RATE_READINGS,
                                      STRAIN_READINGS, rheology)

    ecol, rcol = STRAIN_READINGS[DEFAULT_STRAIN][0], RATE_READINGS[DEFAULT_RATE][0]
    for col in ("stress", ecol, rcol):
        if col not in series:
            return {"error": f"the series has no {col} column"}
    try:
        r = rheology(series["t"], series["stress"], series[ecol], series["streamer_cubes"],
                     window, series[rcol])
    except ValueError as e:
        return {"error": str(e)}
    r.pop("data")
    return r


# ---------------------------------------------------------------------------- the run
def check_restart(scene: Scene, restart: Path, out: Path) -> tuple[Path, bool, dict, dict]:
    """Validate a restart request; return (run file to write, in place?, arrays, attrs). Writes nothing."""
    from pbem.output.runfile import read_checkpoint, read_root_attrs

    if not restart.is_file():
        raise InputError("--restart", f"{restart}: file not found")
    root = read_root_attrs(restart)
    arrays, attrs = read_checkpoint(restart)
    # the key from the file's scene, not its stored scene_key: files written when fewer
    # [time] keys could change on a restart hold a key with those keys in it
    was_key = scene_key(json.loads(root["scene_toml"])) if "scene_toml" in root else root.get("scene_key")
    if was_key != scene_key(scene):
        keys = ", ".join(RESTART_MAY_CHANGE)
        raise InputError("--restart", f"{restart} was written for a different scene (only "
                                      f"{keys} may change on a restart)")
    from pbem.scene import parse_scene

    was = parse_scene(json.loads(root["scene_toml"])).time
    t_ck = was.at(int(attrs["step"]))
    if scene.time.dt != was.dt:  # the checkpoint's step counted in the new dt
        k = t_ck / scene.time.dt
        if abs(k - round(k)) > 1e-6:
            raise InputError("time.dt", f"{scene.time.dt:g}: the checkpoint at t = {t_ck:g} is "
                                        "not on its grid (t / dt must be a whole number)")
        attrs = {**attrs, "step": int(round(k)), "level": 0, "streak": 0, "wait": 1, "grown": 0}
        # the lowered gains recover over steps of the old dt: start them afresh too
        arrays = {k: v for k, v in arrays.items() if not k.startswith("gain_")}
    if t_ck > scene.time.t_end + 1e-9:
        raise InputError("time.t_end", f"{scene.time.t_end:g} is before the checkpoint at "
                                       f"t = {t_ck:g}")
    target = out / RUN_FILE
    in_place = target.exists() and os.path.samefile(target, restart)
    if target.exists() and not in_place:
        raise InputError("--out", f"{target} exists and is not the restart file; choose a new "
                                  "folder")
    return target, in_place, arrays, attrs


def peak_rss_mib() -> float:
    """Return this process's peak resident set size so far, in MiB (Linux: ru_maxrss in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_dynamic(scene: Scene, out: Path, *, restart: Path | None = None, prefix: str = "",
                progress: Callable[[str], None] | None = None, built=None,
                stop_file: Path | None = None) -> dict:
    """Run the cells of a scene to time.t_end; write run.h5/.xdmf, summary.json, streamer.png.

    built: (solver, flow) of build_flow for a scene with the same walls and sums (only
    [time], [adhesion], [cells] or [output] differ), reused and left to the caller to destroy.
    stop_file: once this file exists the run stops after its current step with a checkpoint
    there (Interrupted, as on SIGTERM); a sweep's way to stop the runs in its workers.
    """
    from pbem.bem.solver import default_mesh_dir, log, on_root
    from pbem.output.matplotlib import plot_run
    from pbem.output.runfile import write_xdmf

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
    rank0 = on_root(solver)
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
            from pbem.bem.petsc import any_rank

            agree = lambda flag: any_rank(flag, solver.op.comm)  # noqa: E731 - all ranks stop together
        try:
            summary = _loop(scene, dyn, st, rf, progress, fresh=ck is None, agree=agree,
                            stop_file=stop_file)
        except BlowUp as e:
            if rf is not None:
                e.run_file = str(rf.path)
                rf.close()
                rf = None
                write_xdmf(target)
            raise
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
            from pbem.output.files import write_json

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
    from pbem.output.runfile import RunFile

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
    rf.truncate_after(scene.time.at(st.step))
    _record_restart(rf, scene, round(scene.time.at(st.step), 9))  # no float noise in the log
    return rf


def _record_restart(rf, scene: Scene, t: float) -> None:
    """Append {t, step control before -> after} to run.h5's `restarts`; keep the scene current."""
    from pbem.scene import parse_scene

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
          agree: Callable[[bool], bool] | None = None, stop_file: Path | None = None) -> dict:
    """Step to t_end, writing series rows and snapshots every output.every, checkpoints.

    SIGINT or SIGTERM, or stop_file appearing, ends the loop after the current step with a
    checkpoint there (Interrupted); `agree` makes every MPI rank stop at the same step.
    """
    dt = scene.time.dt
    n_end = scene.time.n_steps
    n_out = scene.output.every_steps(dt)
    n_ck = scene.output.checkpoint_steps(dt)

    ext = Extremes()

    def output():
        ext.row(scene.time.at(st.step), st, scene.cells.radius, scene.box)
        if rf is None:
            return
        rf.append_series(series_row(st, dyn))
        ec, eb = snapshot_fields(st, scene.adhesion, scene.box,
                                 dyn.integrator.velocity_of(st.cells.ids))
        rf.write_snapshot(scene.time.at(st.step), st.cells.ids, st.cells.pos, st.cells.state,
                          st.bonds.pairs, extra_cells=ec, extra_bonds=eb)

    last_ck = [st.step]  # the run file's latest checkpoint (the restart's own on a restart)

    def checkpoint():
        if rf is not None:
            rf.write_checkpoint(*st.arrays())
            rf.flush()
        last_ck[0] = st.step

    if fresh:
        output()
        checkpoint()
    bar = Progress(progress, n_end, "run", start=st.step, per_unit=1.0 / dt)
    t0 = time.perf_counter()
    n0 = st.step
    max_cells = st.cells.n
    with StopRequest(stop_file) as stop:
        if n_end > st.step:  # after the handlers are in place: a signal from now on is caught
            progress(f"stepping t = {scene.time.at(st.step):g} -> {scene.time.at(n_end):g} ({n_end - st.step} steps "
                     f"of {dt:g}); Ctrl-C or SIGTERM stops after the current step with a "
                     "checkpoint")
        while st.step < n_end:
            try:
                dyn.integrator.advance(st)
            except BlowUp as e:  # nothing of this step is written; the last checkpoint stays
                bar.close()
                e.t_checkpoint = scene.time.at(last_ck[0])
                raise
            st.step += 1
            ext.step(scene.time.at(st.step), dyn.integrator.last_max_speed)
            ev = dyn.events(st)
            if rf is not None and ev.get("breakoffs"):
                rf.append_breakoffs(ev["breakoffs"])  # pieces that lost the wall this step
            max_cells = max(max_cells, st.cells.n)
            if st.step % n_out == 0:
                output()
            on_grid = st.step % n_ck == 0 or st.step == n_end
            if on_grid:
                checkpoint()
            asked = stop.requested()
            if agree(asked) if agree is not None else asked:
                if not on_grid:
                    checkpoint()
                bar.close()
                raise Interrupted(stop.signum or signal.SIGTERM, scene.time.at(st.step),
                                  rf.path if rf is not None else "")
            m = series_row(st, dyn) if bar.tty or st.step % 50 == 0 else None
            if m is not None:
                bar.update(st.step, f"t={scene.time.at(st.step):.2f} cells {st.cells.n} bonds {st.bonds.m} "
                                    f"N {m['n_adherent']} l_st {m['streamer_length']:.1f}"
                                    + (f" dt/{1 << st.level}" if st.level else ""))
    bar.close()
    wall_s = time.perf_counter() - t0
    from pbem.cells import model as C
    from pbem.output.metrics import reference_face

    face = reference_face(dyn.bodies.x_face, st.cells.pos, st.cells.state, C.WALL)
    return {"steps": st.step - n0, "face": face, "loop_s": wall_s, "max_cells": max_cells,
            "final": series_row(st, dyn), "extremes": ext.summary(),
            "n_pushed": st.n_pushed}


def _summary(scene, solver, flow, dyn, loop: dict, target: Path, setup_s: float, wsrc: str) -> dict:
    """Return summary.json: the static solve's fields plus `streamer` and `dynamics`."""
    from pbem.bem.solver import summary_dict
    from pbem.output.metrics import streamer_summary
    from pbem.output.runfile import breakoffs_from, read_breakoffs, read_series

    s = summary_dict(solver.solution()) if solver is not None else {
        "pbem_version": __import__("pbem").__version__, "bodies": [], "box": scene.box,
        "flow": list(scene.flow)}
    ser = read_series(target)
    s["streamer"] = streamer_summary(ser, scene.output.average_from, scene.time.t_end,
                                     dyn.bodies.x_face, breakoffs=read_breakoffs(target),
                                     l_outlet=scene.box[0] - loop["face"] if scene.box else None,
                                     breakoffs_from=breakoffs_from(target))
    s["rheology"] = rheology_summary(ser, (scene.output.average_from, scene.time.t_end))
    steps = max(loop["steps"], 1)
    tm = {k: v for k, v in flow.timers.items()}
    tm.update({k: v for k, v in dyn.timers.items()})
    substeps = tm.pop("substeps", float(steps))
    local_evals = tm.pop("local_evals", 0.0)
    tracer_substeps = tm.pop("tracer_substeps", 0.0)
    s["dynamics"] = {
        "scheme": scene.time.scheme, "dt": scene.time.dt, "t_end": scene.time.t_end,
        "steps_this_run": loop["steps"], "loop_s": loop["loop_s"], "setup_s": setup_s,
        # the process's peak resident memory so far (MiB; in a sweep's worker, over its runs)
        "peak_rss_mib": peak_rss_mib(),
        "per_step_s": loop["loop_s"] / steps,
        "per_step_breakdown_s": {k: v / steps for k, v in sorted(tm.items())},
        "mean_bond_substeps": substeps / steps,  # > 1: the multirate rk2 step was active
        # its local part (time.local): rate evaluations per step, 2 per Heun sub-step
        "local": scene.time.local, "mean_local_evals": local_evals / steps,
        "tol": scene.time.tol,  # adaptive rk2: sub-steps dt / 2^l (cells.step.Integrator.advance)
        "mean_substeps": dyn.integrator.counts.get("steps", steps) / steps,
        "rejected_substeps": int(dyn.integrator.counts.get("rejected", 0)),
        # time.gain_adapt, this run: the sub-steps over tol tried again with the gains of the
        # cells behind them halved, the halvings kept (cells) and those undone (cells)
        "gain_adapt": scene.time.gain_adapt,
        "gain_trials": int(dyn.integrator.counts.get("gain_trials", 0)),
        "gains_lowered": int(dyn.integrator.counts.get("gain_lowered", 0)),
        "gains_refused": int(dyn.integrator.counts.get("gain_refused", 0)),
        # free cells' own sub-steps (time.tracer_substeps), summed over the tries that took them
        "tracer_substeps": scene.time.tracer_substeps, "tracer_substeps_taken": int(tracer_substeps),
        # cells moved out of a body at a stage or a step's result, this run (the implicit
        # schemes; rk2's bond sub-steps push without counting): n_pushed is between steps
        "stage_pushes": int(dyn.integrator.counts.get("pushed", 0)),
        "solves": int(flow.counts.get("solves", 0)), "stages": int(flow.counts.get("stages", 0)),
        "max_cells": loop["max_cells"], "final": loop["final"], "wall_cells_from": wsrc,
        # this run's (since its start or restart): speeds over every step, the rest at output rows
        "extremes": loop["extremes"], "n_pushed": loop["n_pushed"],  # out of the bodies, all time
        "point_sums": flow.sums.describe() if flow.sums else None,
        "node_point_sums": (flow.node_sums.describe()
                            if flow.node_sums is not None and flow.node_sums is not flow.sums else None),
        "wall_flow": flow.wallflow.describe() if flow.wallflow is not None else None,
        "cell_wall_blob_radius": flow.blobs.eps if flow.blobs is not None else None,
        "influx_density_per_area": (scene.cells.influx_rate / (scene.box[1] * scene.box[2])
                                    if scene.box else None),
    }
    return s

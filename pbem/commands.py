"""The library side of each command: validate everything first, compute, then write."""

from __future__ import annotations

import math
import sys
import json
from pathlib import Path

import numpy as np

from pbem.errors import BlowUp, InputError, Interrupted, SolverError


def _init_petsc(petsc_args: list[str]) -> None:
    from pbem.bem.petsc import init_petsc

    init_petsc(petsc_args)


def _init_petsc_for(scene, petsc_args: list[str]) -> None:
    """Start PETSc with the options when the scene has walls to solve; else say they are unused."""
    from pbem.bem.solver import log

    if scene.bodies:
        _init_petsc(petsc_args)
    elif petsc_args:
        log("no bodies: PETSc options ignored")


def run(scene_path: str, out: str, petsc_args: list[str], prefix: str = "",
        slice_z: float | None = None, slice_spacing: float | None = None,
        restart: str | None = None) -> int:
    """Solve a scene and write summary.json and fields.h5/.xdmf into out (cells: run.h5)."""
    import math

    from pbem.bem.solver import log, on_root, solve_scene
    from pbem.output.files import prepare_out
    from pbem.scene import load_scene

    scene = load_scene(scene_path)
    if scene.dynamic:
        return _run_dynamic(scene, out, petsc_args, prefix, slice_z, restart)
    if restart is not None:
        raise InputError("--restart", "only for cell runs (scenes with [time])")
    if slice_spacing is not None and not (math.isfinite(slice_spacing) and slice_spacing > 0):
        raise InputError("--slice-spacing", f"must be > 0, got {slice_spacing}")
    if slice_z is not None and not math.isfinite(slice_z):
        raise InputError("--slice", f"must be a number, got {slice_z}")
    outp = prepare_out(out)
    _init_petsc_for(scene, petsc_args)
    try:
        sol = solve_scene(scene, prefix=prefix)
    except SolverError as e:
        print(f"pbem: solver failed: {e}", file=sys.stderr)
        return 1
    write_outputs(sol, outp)
    if slice_z is not None:
        _slice(sol, outp, slice_z, slice_spacing)
    if on_root(sol):
        _print_forces(sol)
        log(f"wrote {outp / 'summary.json'}" + (f" and {outp / 'fields.xdmf'}" if sol.mesh else ""))
    return 0


def _run_dynamic(scene, out: str, petsc_args, prefix: str, slice_z, restart) -> int:
    """Run the cells of a scene in time (run.h5, run.xdmf, summary.json, streamer.png)."""
    from pbem.output.files import prepare_out
    from pbem.sim.run import check_restart, run_dynamic, RUN_FILE

    if slice_z is not None:
        raise InputError("--slice", "not available for cell runs yet (scenes with [time])")
    outp = Path(out)
    if restart is not None:
        check_restart(scene, Path(restart), outp)  # before anything is created
    elif (outp / RUN_FILE).exists():
        raise InputError("--out", f"{outp / RUN_FILE} exists: choose a new folder, or continue "
                                  f"it with --restart {outp / RUN_FILE}")
    outp = prepare_out(out)
    _init_petsc_for(scene, petsc_args)
    try:
        s = run_dynamic(scene, outp, restart=Path(restart) if restart else None, prefix=prefix)
    except SolverError as e:
        print(f"pbem: solver failed: {e}", file=sys.stderr)
        return 1
    except BlowUp as e:
        if e.run_file:  # rank 0 speaks
            kept = (f"the checkpoint at t = {e.t_checkpoint:g}" if e.t_checkpoint is not None
                    else "no checkpoint")
            print(f"pbem: {e}; {e.run_file} keeps {kept} (try a smaller time.dt or time.tol)",
                  file=sys.stderr)
        return e.status
    except Interrupted as e:
        if e.run_file:  # rank 0 speaks
            print(f"pbem: {e}, after writing a checkpoint there; continue with "
                  f"--restart {e.run_file}", file=sys.stderr)
        return e.status
    st = s.get("streamer", {})
    d = s.get("dynamics", {})
    if st:
        def g(v):
            return "n/a" if v is None else f"{v:.3g}"

        print(f"streamer: mean length {g(st['mean_length'])} a, mean adherent cells "
              f"{g(st['mean_adherent'])} over t in [{st['window'][0]:g}, {st['window'][1]:g}] "
              f"({st['rows_averaged']} rows); {d['steps_this_run']} steps, "
              f"{d['per_step_s'] * 1e3:.1f} ms per step")
    return 0


def streamer_line(h5: Path) -> str:
    """Return one line of the streamer's time averages and dissociations so far (partial runs too)."""
    from pbem.output.runfile import scene_of
    from pbem.output.metrics import streamer_summary
    from pbem.output.runfile import read_breakoffs, read_series
    from pbem.cells.walls import downstream_face

    scene = scene_of(h5)
    ser = read_series(h5)
    t = ser.get("t", [])
    reached = float(t[-1]) if len(t) else 0.0
    st = streamer_summary(ser, scene.output.average_from, scene.time.t_end,
                          downstream_face(scene.bodies, scene.box))
    if not st["rows_averaged"]:
        return (f"streamer: no rows yet in the averaging window t* >= {scene.output.average_from:g} "
                f"(output.average_from); the run is at t* = {reached:g} of {scene.time.t_end:g}")
    dis = st["dissociations"]
    bo = read_breakoffs(h5)
    return (f"streamer: mean length {st['mean_length']:.3g} a, mean adherent cells "
            f"{st['mean_adherent']:.4g} over t* in [{st['window'][0]:g}, {st['window'][1]:g}] "
            f"({st['rows_averaged']} rows); {dis['count']} dissociation(s); {len(bo)} "
            f"break-off(s) of {sum(b['cells'] for b in bo)} cells; the run is at "
            f"t* = {reached:g} of {scene.time.t_end:g}")


def plot(run_dir: str, snapshots: str | None = None, scatter: str | None = None) -> int:
    """Draw DIR/streamer.png from DIR/run.h5 (and snapshot pictures at the given times); a
    sweep's folder (sweep.json or results.csv): its figures (plot_sweep)."""
    from pbem.bem.solver import log
    from pbem.output.matplotlib import plot_run
    from pbem.output.sweeps import is_sweep_dir

    d = Path(run_dir)
    if not (d / "run.h5").is_file() and is_sweep_dir(d):
        if snapshots:
            raise InputError("--snapshots", f"only for a cell run's folder; {d} is a sweep's")
        return plot_sweep(d, parse_scatter(scatter))
    if scatter:
        raise InputError("--scatter", "only for a sweep's folder (its statements)")
    if not (d / "run.h5").is_file():
        raise InputError("DIR", f"{d / 'run.h5'} not found (not the output folder of a cell run, "
                                "nor of a sweep: no sweep.json or results.csv)")
    times = []
    if snapshots:
        try:
            times = [float(v) for v in snapshots.split(",") if v.strip()]
        except ValueError:
            raise InputError("--snapshots", f"must be numbers like 120,240,400, got {snapshots!r}") from None
    p = plot_run(d)
    log(f"wrote {p}")
    log(streamer_line(d / "run.h5"))
    if times:
        from pbem.output.matplotlib import plot_snapshot

        for t in times:
            log(f"wrote {plot_snapshot(d, t)}")
    return 0


def rheology(run_dir: str, window: str | None = None, strain: str = "spring",
             rate: str = "dashpot", min_cubes: int = 1, fit: str = "origin") -> int:
    """Write DIR/rheology.json and DIR/rheology.png: E* and mu_s* of the streamer (Appendix A.2)
    with the strain and rate readings named (output.rheology.STRAIN_READINGS, RATE_READINGS)."""
    from pbem.bem.solver import log
    from pbem.output.rheology import FITS, RATE_READINGS, STRAIN_READINGS

    d = Path(run_dir)
    if not (d / "run.h5").is_file():
        raise InputError("DIR", f"{d / 'run.h5'} not found (not the output folder of a cell run)")
    win = None
    if window is not None:
        try:
            win = tuple(float(v) for v in window.split(","))
        except ValueError:
            win = ()
        if len(win) != 2 or not win[0] < win[1]:
            raise InputError("--window", f"must be T0,T1 with T0 < T1, got {window!r}")
    if strain not in STRAIN_READINGS:
        raise InputError("--strain", f"must be one of {', '.join(STRAIN_READINGS)}, got {strain!r}")
    if rate not in RATE_READINGS:
        raise InputError("--rate", f"must be one of {', '.join(RATE_READINGS)}, got {rate!r}")
    if isinstance(min_cubes, bool) or not isinstance(min_cubes, int) or min_cubes < 1:
        raise InputError("--min-cubes", f"must be a whole number >= 1, got {min_cubes!r}")
    if fit not in FITS:
        raise InputError("--fit", f"must be one of {', '.join(FITS)}, got {fit!r}")
    res = rheology_of(d / "run.h5", win, strain, rate, min_cubes, fit)
    (d / "rheology.json").write_text(json.dumps(res, indent=1) + "\n")
    from pbem.output.matplotlib import plot_rheology

    plot_rheology(res, d / "rheology.png")
    log(f"wrote {d / 'rheology.json'} and {d / 'rheology.png'}")
    log(f"rheology ({strain} strain, {rate} rate, {fit} fit): E* = {res['E']:.4g} ± {res['E_se']:.2g} "
        f"({res['SI']['E_Pa']:.3g} Pa, R² {res['fit_strain']['r2']:.2f}), "
        f"mu_s* = {res['mu_s']:.4g} ± {res['mu_s_se']:.2g} ({res['SI']['mu_s_Pa_s']:.3g} Pa s, "
        f"R² {res['fit_strain_rate']['r2']:.2f}), over {res['points']} output rows in t* "
        f"[{res['window'][0]:g}, {res['window'][1]:g}] ({res['source']})")
    return 0


def rheology_of(h5: Path, window=None, strain: str = "spring", rate: str = "dashpot",
                min_cubes: int = 1, fit: str = "origin") -> dict:
    """Return output.rheology.rheology of a run file with the named readings: from /series when
    it has their columns, else from the snapshots (InputError, one line, when there is nothing
    to fit)."""
    from pbem.output.rheology import RATE_READINGS, STRAIN_READINGS, rheology as fit_rows
    from pbem.output.runfile import read_series

    ser = read_series(h5)
    ecol, rcol = STRAIN_READINGS[strain][0], RATE_READINGS[rate][0]
    approx = 0
    # a file without the velocity rate has no velocities in its snapshots either: rows' differences
    if "stress" in ser and ecol in ser and (rcol in ser or rate == "velocity"):
        t, sig, eps, cubes = ser["t"], ser["stress"], ser[ecol], ser["streamer_cubes"]
        r = ser.get(rcol)
        source = f"the series' columns stress, {ecol}" + (f" and {rcol}" if r is not None else "")
    else:
        t, cols, stored = _snapshot_rheology(h5, window)
        # where a snapshot cannot give a value exactly (no r0, no velocities), the run's own
        # series value at that time, when it has one, is exact
        at = _rows_at(ser["t"], t)
        inexact = np.zeros(len(t), bool)
        for col in (ecol, rcol):
            exact = stored & np.isfinite(cols[col])
            if col in ser:
                sv = np.where(at >= 0, ser[col][np.maximum(at, 0)], np.nan)
                use = ~exact & np.isfinite(sv)
                cols[col][use] = sv[use]
                exact |= use
            inexact |= ~exact & np.isfinite(cols[col])
        sig, eps, cubes, r = cols["stress"], cols[ecol], cols["streamer_cubes"], cols[rcol]
        if not np.isfinite(r).any():
            r = None
        approx = int((inexact & (cubes >= min_cubes)).sum())
        lack = [c for c in ("stress", ecol, rcol) if c not in ser]
        source = f"{len(t)} snapshots (the series has no {' or '.join(lack)} column)"
    try:
        res = fit_rows(t, sig, eps, cubes, window, r, strain, rate, min_cubes, fit)
    except ValueError as e:
        key = "--min-cubes" if min_cubes > 1 else "--window" if window is not None else "DIR"
        raise InputError(key, f"{h5}: {e}") from None
    res["source"] = source
    if approx:
        res["readings"]["natural_length"] = (
            f"not stored in {approx} of the snapshot rows with streamer cubes (files older than "
            f"rest and dashpot): there r0 + the dashpot's extension (length - tension / k) stands "
            f"for r0, so the strain of either reading is the spring's over r0 + dX2 and the "
            f"dashpot's rate is over r0 + dX2 (mu_s from the velocity rate is not meaningful)")
    return res


def _rows_at(t: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """Return the index of the series row at each time ts (-1 where the series has none within 1e-6)."""
    t, ts = np.asarray(t, float), np.asarray(ts, float)
    if len(t) == 0:
        return np.full(len(ts), -1)
    i = np.minimum(np.searchsorted(t, ts - 1e-6), len(t) - 1)  # the first row at or after ts
    return np.where(np.abs(t[i] - ts) <= 1e-6, i, -1)


def _snapshot_rheology(h5: Path, window) -> tuple[np.ndarray, dict, np.ndarray]:
    """Return (t (s,), {column: (s,)}, r0 stored (s,) bool) of the run file's snapshots in the window
    (output.rheology.snapshot_rheology; NaN for strain_rate where a snapshot has no velocities)."""
    from pbem.cells.model import WALL
    from pbem.cells.walls import downstream_face
    from pbem.output.metrics import reference_face
    from pbem.output.rheology import COLUMNS, snapshot_rheology
    from pbem.output.runfile import read_snapshot, scene_of, snapshot_times

    scene = scene_of(h5)
    x0 = downstream_face(scene.bodies, scene.box)
    ks, ts = snapshot_times(h5)
    if window is not None:
        sel = (ts >= window[0] - 1e-9) & (ts <= window[1] + 1e-9)
        ks, ts = ks[sel], ts[sel]
    vals, stored = [], []
    for k in ks:
        snap = read_snapshot(h5, int(k))
        face = reference_face(x0, snap.positions, snap.states, WALL)
        v, s = snapshot_rheology(snap, scene.adhesion.k, scene.adhesion.c, face, scene.box)
        vals.append(v)
        stored.append(s)
    cols = {c: np.array([v.get(c, np.nan) for v in vals], float) for c in COLUMNS}
    cols["streamer_cubes"] = cols["streamer_cubes"].astype(np.int64)
    return ts, cols, np.array(stored, bool)


def compact(src: str, dst: str, every: float) -> int:
    """Write a compressed, restartable copy of a run file keeping the snapshots every `every` in t."""
    from pbem.bem.solver import log
    from pbem.output.runfile import scene_of
    from pbem.output.runfile import copy_run, read_checkpoint

    if not every > 0:
        raise InputError("--every", f"must be > 0, got {every:g}")
    s = Path(src)
    _, attrs = read_checkpoint(s, key="RUN.h5")
    scene = scene_of(s)
    t_ck = scene.time.at(int(attrs["step"]))
    tol = 1e-6 * every

    def keep(t: float) -> bool:
        return abs(t - every * round(t / every)) <= tol

    got = copy_run(s, Path(dst), keep, t_ck)
    log(f"wrote {dst}: series, the checkpoint at t = {t_ck:g} and {got['snapshots']} of "
        f"{got['of']} snapshots ({got['bytes'] / 2**20:.1f} MiB); continue it with "
        f"pbem run SCENE --out DIR --restart {dst}")
    return 0


def _slice(sol, outp: Path, z0: float, spacing: float | None) -> None:
    """Evaluate the velocity on the plane z = z0 and write slice.h5/.xdmf/.png (rank 0)."""
    import time

    from pbem.bem.solver import log, on_root, plane_grid
    from pbem.output.files import write_slice
    from pbem.output.matplotlib import plot_slice

    if not on_root(sol):
        return
    if sol.mesh is None:
        log("no bodies: the velocity is the background flow everywhere; no slice written")
        return
    t0 = time.perf_counter()
    x, y, pts = plane_grid(sol, z0, spacing)
    u = sol.velocity(pts).reshape(len(y), len(x), 3)
    write_slice(outp, x, y, z0, u)
    plot_slice(outp, x, y, z0, u)
    log(f"slice z = {z0:g}: {len(x)} x {len(y)} points in {time.perf_counter() - t0:.1f} s "
        f"-> {outp / 'slice.png'}")


def _print_forces(sol) -> None:
    t = sol.info["timings"]
    print(f"{'body':<16} {'kind':<8} {'Fx':>12} {'Fy':>12} {'Fz':>12}   (force of the fluid, mu a U)")
    for b, f in zip(sol.scene.bodies, sol.forces):
        print(f"{b.name:<16} {b.kind:<8} {f[0]:12.6g} {f[1]:12.6g} {f[2]:12.6g}")
    op = sol.info.get("operator")
    if op:
        print(f"operator n={op['n']} {op['mat_type']} cond~{op['condition_estimate']:.3g}; "
              f"mesh {t['mesh_s']:.2f} s, assemble {t['assemble_s']:.2f} s, factor "
              f"{t['factor_s']:.2f} s, solve {t['solve_s']:.3f} s, total {t['total_s']:.2f} s")


def mesh(scene_path: str, out: str) -> int:
    """Mesh a scene's bodies; write out/mesh.vtu (ParaView) and out/mesh.json."""
    import time

    import meshio
    import numpy as np

    from pbem.bem.solver import build_mesh, log
    from pbem.output.files import display_mesh, prepare_out, write_json
    from pbem.scene import load_scene

    scene = load_scene(scene_path)
    if not scene.bodies:
        raise InputError("bodies", "the scene has no bodies to mesh")
    outp = prepare_out(out)
    stats: dict = {}
    t0 = time.perf_counter()
    m = build_mesh(scene, stats=stats)
    dt = time.perf_counter() - t0
    pts, tri, _ = display_mesh(m)
    tmp = outp / ".mesh.tmp.vtu"
    meshio.write(tmp, meshio.Mesh(pts, [("triangle", tri)], cell_data={"body": [m.body]}))
    tmp.replace(outp / "mesh.vtu")
    q = _quality(m)
    info = {"nodes": m.n_nodes, "elements": m.n_elements, "mesh_s": dt,
            "bodies": [{"name": n, "elements": int(np.sum(m.body == i)), "closed": bool(c)}
                       for i, (n, c) in enumerate(zip(m.body_names, m.body_closed))],
            "min_angle_deg": q[0], "mean_edge": q[1], "max_edge": q[2], **stats}
    write_json(outp / "mesh.json", info)
    print(f"{m.n_nodes} nodes, {m.n_elements} triangles, min angle {q[0]:.1f} deg, "
          f"edges mean {q[1]:.3g} max {q[2]:.3g}; {dt:.2f} s")
    log(f"wrote {outp / 'mesh.vtu'}")
    return 0


def _quality(m):
    import numpy as np

    v = m.verts
    e = [v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]]
    L = np.stack([np.linalg.norm(x, axis=1) for x in e], axis=1)
    ang = []
    for k in range(3):
        a, b = -e[(k + 2) % 3], e[k]
        c = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        ang.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
    return float(np.min(ang)), float(L.mean()), float(L.max())


def converge(scene_path: str, vary: str, out: str, petsc_args: list[str],
             reference: str = "auto") -> int:
    """Solve a scene for several values of one key; write convergence.csv and .png."""
    from pbem.sim.converge import run_convergence
    from pbem.output.files import prepare_out
    from pbem.scene import load_scene

    scene = load_scene(scene_path)
    if "=" not in vary:
        raise InputError("--vary", "must be KEY=V1,V2,... (e.g. mesh.size=2,1.4,1)")
    key, vals = vary.split("=", 1)
    from pbem.scene import override, parse_value

    values = [parse_value(v.strip()) for v in vals.split(",") if v.strip()]
    if len(values) < 2:
        raise InputError("--vary", "needs at least two values")
    scenes = [override(scene, key, v) for v in values]  # validates every value before any run
    if scene.dynamic:
        from pbem.sim.converge import run_cell_convergence

        outp = Path(out)
        if (outp / "runs").exists():
            raise InputError("--out", f"{outp / 'runs'} exists: choose a new folder "
                                      "(the cell runs are not overwritten)")
        outp = prepare_out(out)
        _init_petsc_for(scene, petsc_args)
        return run_cell_convergence(scenes, key, values, outp)
    if not scene.bodies:
        raise InputError("bodies", "the scene has no bodies: there is nothing to converge")
    outp = prepare_out(out)
    _init_petsc(petsc_args)
    return run_convergence(scenes, key, values, outp, reference=reference)


def sweep(sweep_path: str, out: str, dry_run: bool = False, scheduler: str | None = None,
          workers: int | None = None, only: list[str] | None = None, threads: int = 1) -> int:
    """Run a sweep (or print its runs and cost), only the runs matching `only`'s globs when
    given; return 0 when every run is ok, 1 when one failed."""
    from pbem.bem.solver import log
    from pbem.sim.cluster import local_cores
    from pbem.sim.sweep import dry_run_text, load_sweep, run_sweep, select

    if workers is not None and workers < 1:
        raise InputError("--workers", f"must be >= 1, got {workers}")
    if threads < 1:
        raise InputError("--threads", f"must be >= 1, got {threads}")
    sw = load_sweep(sweep_path)
    chosen = select(sw, only)
    outp = Path(out)
    if dry_run:
        n = workers or sw.cluster.get("workers") or (
            max(1, local_cores() // threads) if sw.cluster["kind"] == "local" and scheduler is None
            else sw.cluster.get("jobs", 1) * sw.cluster.get("processes", sw.cluster.get("cores", 1)))
        print(dry_run_text(sw, outp, n, chosen))
        return 0
    res = run_sweep(sw, outp, scheduler=scheduler, workers=workers, only=chosen, threads=threads)
    bad = [n for n, r in res.items() if r.get("status") != "ok"]
    if bad:
        log(f"sweep: {len(bad)} of {len(sw.runs)} run(s) failed: {', '.join(bad[:5])}"
            + (", ..." if len(bad) > 5 else "") + f" (status in {outp / 'results.csv'})")
        return 1
    return 0


def write_outputs(sol, out: Path, extra: dict | None = None) -> None:
    """Write summary.json and fields.h5/.xdmf (rank 0 only)."""
    from pbem.bem.solver import on_root, summary_dict
    from pbem.output.files import write_fields, write_json

    if not on_root(sol):
        return
    s = summary_dict(sol)
    if extra:
        s.update(extra)
    if sol.mesh is not None:
        write_fields(out, sol.mesh, sol.traction)
    write_json(out / "summary.json", s)


def parse_scatter(text: str | None) -> dict[str, float]:
    """Return {column: s.d.} from 'l_st_mean=40%,N_mean=7%,E=33%' (InputError naming --scatter):
    each a relative s.d. (of l_st_mean + 1a for l_st; statements.LOG_OFFSET), as a fraction."""
    from pbem.output.statements import COLUMNS, scale_label

    out: dict[str, float] = {}
    for part in (text or "").split(","):
        if not part.strip():
            continue
        col, eq, val = part.partition("=")
        col, val = col.strip(), val.strip()
        if not eq or col not in COLUMNS:
            raise InputError("--scatter", f"want COLUMN=SD with COLUMN one of {', '.join(COLUMNS)}, "
                                          f"got {part.strip()!r}")
        if not val.endswith("%"):
            raise InputError("--scatter", f"{col}: want a relative s.d. such as {col}=33% (the s.d. "
                                          f"of {scale_label(col)}: every column is compared on a log "
                                          f"scale), got {val!r}")
        try:
            sd = float(val[:-1]) / 100.0
        except ValueError:
            raise InputError("--scatter", f"{col}: not a number: {val!r}") from None
        if not (sd > 0 and math.isfinite(sd)):
            raise InputError("--scatter", f"{col}: want a positive s.d., got {val!r}")
        out[col] = sd
    return out


def statements(d: Path, t, base: dict, ph: dict, scatter: dict | None = None) -> None:
    """Write DIR/statements.md: the paper's statements on the sweep's trends, checked (pbem.output.statements)."""
    import time

    from pbem.bem.solver import log
    from pbem.output import statements as S
    from pbem.output.files import write_text

    verdicts = S.check(t, base, scatter)
    tv = S.threshold_verdict(ph)
    if tv is not None:
        verdicts.append(tv)
    if not verdicts:
        return  # none of the paper's statements is about what this sweep varies
    write_text(d / "statements.md", S.markdown(verdicts, time.strftime("%Y-%m-%d")))  # atomic
    count: dict[str, int] = {}
    for v in verdicts:
        count[v.verdict] = count.get(v.verdict, 0) + 1
    log(f"wrote {d / 'statements.md'} (the paper's statements on these trends: "
        + ", ".join(f"{n} {k}" for k, n in count.items()) + ")")


def plot_sweep(d: Path, scatter: dict | None = None) -> int:
    """Draw a sweep folder's figures (Figs 4-6, 7a with DIR/phase.json) from DIR/results.csv;
    one line per file written and per figure skipped."""
    from pbem.bem.solver import log
    from pbem.output import sweeps as W
    from pbem.output.files import write_json
    from pbem.output.matplotlib import plot_phase, plot_sweep_figure

    t = W.read_results(d)  # InputError (one line) when missing, empty or without an ok run
    base = W.read_base(d)
    if t.left_out:
        log(f"plot: {len(t.seed)} of {t.total} runs of {d / 'results.csv'} are ok; left out: "
            + ", ".join(f"{n} {s}" for s, n in t.left_out.items()))
    for spec in W.FIGURES:
        pl = W.plan(t, base, spec)
        if pl.skip:
            log(f"skipped {pl.figure} ({pl.stem}.png): {pl.skip}")
            continue
        p = plot_sweep_figure(pl, d / f"{pl.stem}.png", scatter)
        held = f"{',' if pl.line else ''} at {W.describe(pl.fixed)}" if pl.fixed else ""
        log(f"wrote {p} ({pl.figure}: {', '.join(x.column for x in pl.panels)} against {pl.x}"
            + (f", a line per {pl.line}" if pl.line else "") + f"{held}; {pl.runs} runs"
            + (f"; {pl.dropped} line(s) of a single {pl.x} value left out" if pl.dropped else "")
            + ")")
    stem, figure = W.PHASE_FIGURE
    ph = W.phase(t, base)
    if "skip" in ph:
        log(f"skipped {figure} ({stem}.png, phase.json): {ph['skip']}")
        statements(d, t, base, ph, scatter)
        return 0
    p = plot_phase(ph, d / f"{stem}.png")
    write_json(d / "phase.json", ph)
    fit = (f"threshold influx ~ c*^p, p = {ph['p']:.3f}"
           + (f" ± {ph['p_se']:.2g}" if ph["p_se"] is not None else "") if ph["p"] is not None
           else "no power-law fit (fewer than 2 boundary points)")
    log(f"wrote {p} and {d / 'phase.json'} ({figure}: {len(ph['points'])} (c*, influx) points, "
        f"{len(ph['boundary'])} boundary point(s), {len(ph['skipped'])} c* value(s) without a "
        f"crossing of l_st* = {ph['threshold']:g}; {fit})")
    statements(d, t, base, ph, scatter)
    return 0

"""`pbem sweep`: a campaign of cell runs - the SWEEP.toml file, the list of runs, one run in a
worker (continued from its own last checkpoint), the results tables.

Dask does the scheduling (pbem.sim.cluster, the only module that imports it); this module
knows nothing of it: `run_one` is a plain function of one run's task dictionary.
"""

from __future__ import annotations

import contextlib
import csv
import fnmatch
import io
import itertools
import json
import math
import os
import re
import signal
import statistics
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from pbem.errors import BlowUp, InputError, SolverError
from pbem.scene import Scene, dump_toml, override, parse_scene

SWEEP_KEYS = {"scene", "variant", "layout", "step", "seeds", "vary", "case", "override", "cluster"}
CLUSTER_KINDS = ("local", "slurm", "pbs")
CLUSTER_KEYS = {"kind", "workers", "jobs", "cores", "processes", "memory", "walltime", "queue",
                "account", "interface", "prologue"}
SECTIONS = ("domain", "ewald", "mesh", "quadrature", "cells", "adhesion", "time", "output")
RESULT_FILE = "result.json"   # a run's own record of its outcome (DIR/runs/<name>/)
STATE_FILE = "sweep.json"     # DIR/sweep.json: the sweep's identity and its runs
STOP_FILE = ".sweep.stop"     # DIR/.sweep.stop: made by a stopping sweep; its runs checkpoint and stop
STOPPED = "stopped"           # run_one's status of a run stopped that way (results.csv: pending)
# rough cost model of --dry-run: seconds of one core per step and cell (see estimate())
COST_PER_CELL_STEP = {False: 2e-4,   # no bodies: the tests' 20x10x10 box with streamers, 88 cells
                                     # (60 bonded): 16-25 ms per step on the loaded machine;
                                     # 2.7 ms at 40 cells and few bonds unloaded (7e-5)
                      True: 3.6e-4}  # bodies: the coarse paper scene's quick start
                                     # (600 steps, ~800 cells, 174 s; README)


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: its folder name, the case's values, its seed and its scene (TOML dict)."""

    name: str
    values: dict[str, Any]   # the keys this case sets -> value (file order)
    seed: int
    raw: dict[str, Any] = field(repr=False)
    scene: Scene = field(repr=False, compare=False)


@dataclass
class Sweep:
    """A parsed SWEEP.toml: the base scene (after [override]), the result columns and the runs."""

    path: Path
    source: str                  # the scene file, or "paper (variant, layout, step S)"
    base: Scene
    keys: list[str]              # the varied keys: one results column each
    runs: list[RunSpec]
    cluster: dict[str, Any]
    merged: int = 0              # cases that repeated an earlier case's scene (dropped)
    text: str = ""               # the file as given (copied to DIR/sweep.toml)

    def value(self, run: RunSpec, key: str) -> Any:
        """Return the run's value of a results column: its case's, else the base scene's."""
        if key in run.values:
            return run.values[key]
        return effective_value(self.base, key)


# ----------------------------------------------------------------------------- reading
def load_sweep(path: str | Path) -> Sweep:
    """Read and validate SWEEP.toml (every key, and every case's scene); write nothing."""
    p = Path(path)
    if not p.is_file():
        raise InputError(str(path), "sweep file not found")
    try:
        text = p.read_text()
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(str(path), f"not valid TOML ({e})") from None
    except UnicodeDecodeError:
        raise InputError(str(path), "not a text file") from None
    sw = parse_sweep(raw, p.parent)
    sw.path, sw.text = p, text
    return sw


def _flat(d: dict, what: str) -> dict[str, Any]:
    """Return {"section.key": value} of a table written with quoted ("time.t_end") or bare
    dotted keys (time.t_end, which TOML nests as {time: {t_end: ...}})."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and "." not in k:
            for k2, v2 in v.items():
                out[f"{k}.{k2}"] = v2
        else:
            out[k] = v
    for k in out:
        parts = k.split(".")
        if len(parts) != 2 or parts[0] not in SECTIONS or not parts[1]:
            raise InputError(f"{what}.{k}", "must be SECTION.KEY with SECTION one of "
                                            f"{', '.join(SECTIONS)} (e.g. adhesion.r_ad)")
        if k == "cells.seed":
            raise InputError(f"{what}.{k}", "the seeds are given by seeds = [...]")
    return out


def _base_scene(raw: dict, base_dir: Path) -> tuple[dict, str, Path]:
    """Return (the base scene's TOML dict, its description, the folder its paths are relative to)."""
    from pbem.presets import PAPER_STEPS, paper_scene_toml

    if "scene" not in raw:
        raise InputError("scene", 'missing: a scene file (relative to SWEEP.toml) or "paper"')
    name = raw["scene"]
    if not isinstance(name, str) or not name:
        raise InputError("scene", f'must be a file name or "paper", got {name!r}')
    if name == "paper":
        variant = raw.get("variant", "coarse")
        layout = raw.get("layout", "staggered")
        if variant not in ("coarse", "full"):
            raise InputError("variant", f"must be 'coarse' or 'full', got {variant!r}")
        if layout not in ("staggered", "aligned"):
            raise InputError("layout", f"must be 'staggered' or 'aligned', got {layout!r}")
        step = raw.get("step", "record")
        if step not in PAPER_STEPS:
            raise InputError("step", f"must be one of {', '.join(PAPER_STEPS)}, got {step!r}")
        return (tomllib.loads(paper_scene_toml(layout=layout, variant=variant, step=step)),
                f"paper ({variant}, {layout}, step {step})", base_dir)
    for k in ("variant", "layout", "step"):
        if k in raw:
            raise InputError(k, 'only with scene = "paper"')
    p = Path(name) if Path(name).is_absolute() else base_dir / name
    if not p.is_file():
        raise InputError("scene", f"scene file not found: {p}")
    try:
        return tomllib.loads(p.read_text()), str(p), p.parent
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputError("scene", f"{p}: not valid TOML ({e})") from None


def _absolute_paths(raw: dict, base_dir: Path) -> dict:
    """Make the scene's file names (cells.wall_adherent_file, bodies[].file) absolute, in place,
    so that a run's scene.toml is valid from its own folder."""
    ce = raw.get("cells")
    if isinstance(ce, dict) and isinstance(ce.get("wall_adherent_file"), str) and ce["wall_adherent_file"]:
        ce["wall_adherent_file"] = str((base_dir / ce["wall_adherent_file"]).resolve())
    for b in raw.get("bodies", []) if isinstance(raw.get("bodies"), list) else []:
        if isinstance(b, dict) and isinstance(b.get("file"), str) and b["file"]:
            b["file"] = str((base_dir / b["file"]).resolve())
    return raw


def _seeds(raw: dict, base: Scene) -> list[int]:
    """Return the validated seeds (default: the base scene's cells.seed)."""
    if "seeds" not in raw:
        return [base.cells.seed]
    s = raw["seeds"]
    if not isinstance(s, list) or not s:
        raise InputError("seeds", f"must be a non-empty list of whole numbers, got {s!r}")
    for v in s:
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise InputError("seeds", f"must be whole numbers >= 0, got {v!r}")
    if len(set(s)) != len(s):
        raise InputError("seeds", f"repeats a seed: {s}")
    return list(s)


def _cluster(raw: dict) -> dict[str, Any]:
    """Return the validated [cluster] table (kind "local" when absent)."""
    c = raw.get("cluster", {})
    if not isinstance(c, dict):
        raise InputError("cluster", f"must be a table, got {c!r}")
    for k in c:
        if k not in CLUSTER_KEYS:
            raise InputError(f"cluster.{k}", f"unknown key (allowed: {', '.join(sorted(CLUSTER_KEYS))})")
    kind = c.get("kind", "local")
    if kind not in CLUSTER_KINDS:
        raise InputError("cluster.kind", f"must be one of {', '.join(CLUSTER_KINDS)}, got {kind!r}")
    out = {"kind": kind}
    for k in ("workers", "jobs", "cores", "processes"):
        if k in c:
            v = c[k]
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"cluster.{k}", f"must be a whole number >= 1, got {v!r}")
            out[k] = v
    for k in ("memory", "walltime", "queue", "account", "interface"):
        if k in c:
            if not isinstance(c[k], str) or not c[k]:
                raise InputError(f"cluster.{k}", f"must be a non-empty string, got {c[k]!r}")
            out[k] = c[k]
    if "memory" in out and not re.fullmatch(r"\d+(\.\d+)?\s*([kKMGTP]i?B|B)", out["memory"]):
        raise InputError("cluster.memory", f"must be like \"16GB\" or \"4GiB\", got {out['memory']!r}")
    if "walltime" in out and not re.fullmatch(r"(\d+-)?\d+(:\d\d){0,2}", out["walltime"]):
        raise InputError("cluster.walltime", f"must be like \"24:00:00\", got {out['walltime']!r}")
    if "prologue" in c:
        pr = c["prologue"]
        if not isinstance(pr, list) or not all(isinstance(x, str) for x in pr):
            raise InputError("cluster.prologue", f"must be a list of shell lines, got {pr!r}")
        out["prologue"] = list(pr)
    batch_only = ("jobs", "cores", "processes", "walltime", "queue", "account", "prologue")
    if kind == "local":
        for k in batch_only:
            if k in out:
                raise InputError(f"cluster.{k}", 'only for kind = "slurm" or "pbs"')
    else:
        if "workers" in out:
            raise InputError("cluster.workers", f'only for kind = "local" (a {kind} job has '
                                                "cluster.processes workers, cluster.jobs jobs)")
        for k in ("cores", "memory"):
            if k not in out:
                raise InputError(f"cluster.{k}", f'missing: a {kind} cluster needs cores and memory '
                                                 "per job")
        if out.get("processes", out["cores"]) > out["cores"]:
            raise InputError("cluster.processes", f"{out['processes']} is more than cluster.cores = "
                                                  f"{out['cores']} (one core per worker process)")
    return out


def parse_sweep(raw: dict, base_dir: str | Path = ".") -> Sweep:
    """Validate a parsed SWEEP.toml (base_dir: its folder) and return the Sweep with every run.

    Every case's scene is parsed (the base scene overridden once per case), so an unknown or
    invalid key anywhere is an InputError naming it before anything runs.
    """
    base_dir = Path(base_dir)
    for k in raw:
        if k not in SWEEP_KEYS:
            raise InputError(k, f"unknown key (allowed: {', '.join(sorted(SWEEP_KEYS))})")
    braw, source, scene_dir = _base_scene(raw, base_dir)
    braw = _absolute_paths(braw, scene_dir)
    try:
        base = parse_scene(braw, base_dir=scene_dir)
    except InputError as e:
        raise InputError("scene", f"{source}: {e.key}: {e.message}") from None
    if not base.dynamic:
        raise InputError("scene", f"{source} has no [time]: a sweep runs cell scenes")
    ov = raw.get("override", {})
    if not isinstance(ov, dict):
        raise InputError("override", f"must be a table, got {ov!r}")
    for k, v in _flat(ov, "override").items():
        try:
            base = override(base, k, v)
        except InputError as e:
            raise InputError(f"override.{k}", e.message if e.key == k else f"{e.key}: {e.message}") from None

    # the cases: the product of [vary]'s lists, then the [[case]] list
    vary = raw.get("vary", {})
    if not isinstance(vary, dict):
        raise InputError("vary", f"must be a table of value lists, got {vary!r}")
    vary = _flat(vary, "vary")
    for k, vals in vary.items():
        if not isinstance(vals, list) or not vals:
            raise InputError(f"vary.{k}", f"must be a non-empty list of values, got {vals!r}")
    cases: list[tuple[str, dict]] = []
    if vary:
        for combo in itertools.product(*vary.values()):
            cases.append(("vary", dict(zip(vary, combo))))
    explicit = raw.get("case", [])
    if not isinstance(explicit, list) or not all(isinstance(c, dict) for c in explicit):
        raise InputError("case", "must be an array of tables ([[case]] with SECTION.KEY = value)")
    for i, c in enumerate(explicit):
        cc = _flat(c, f"case[{i}]")
        if not cc:
            raise InputError(f"case[{i}]", "is empty: give the keys this case sets")
        cases.append((f"case[{i}]", cc))
    if not cases:
        cases = [("scene", {})]  # no [vary], no [[case]]: the base scene once per seed
    keys: list[str] = []
    for _, c in cases:
        keys += [k for k in c if k not in keys]
    short = _short_names(keys)
    seeds = _seeds(raw, base)

    runs: list[RunSpec] = []
    seen: dict[str, str] = {}   # canonical scene -> run name
    names: dict[str, str] = {}  # run name -> canonical scene
    merged = 0
    for where, values in cases:
        sc = base
        for k, v in values.items():
            try:
                sc = override(sc, k, v)
            except InputError as e:
                label = case_label(values, short) or "the base scene"
                raise InputError(where if where != "vary" else f"vary.{k}",
                                 f"the case {label}: {e.key}: {e.message}") from None
        for seed in seeds:
            r = override(sc, "cells.seed", seed)
            name = run_name(values, seed, short)
            canon = canonical(r.raw)
            if canon in seen:
                merged += 1
                continue
            if name in names:
                raise InputError(where, f"two different cases get the run name {name!r}: give "
                                        "values that differ in how they are written")
            seen[canon], names[name] = name, canon
            runs.append(RunSpec(name, dict(values), seed, r.raw, r))
    return Sweep(Path(base_dir) / "SWEEP.toml", source, base, keys, runs, _cluster(raw), merged // len(seeds))


def effective_value(scene: Scene, key: str) -> Any:
    """Return a scene's value of SECTION.KEY: as written in it, else the parsed default ('' if none)."""
    sec, k = key.split(".")
    tab = scene.raw.get(sec)
    if isinstance(tab, dict) and k in tab:
        return tab[k]
    obj = {"cells": scene.cells, "adhesion": scene.adhesion, "time": scene.time,
           "output": scene.output, "quadrature": scene.quad}.get(sec)
    v = getattr(obj, k, None) if obj is not None else None
    if v is None and key == "mesh.size":
        v = scene.mesh_size
    return "" if v is None else v


def canonical(raw: dict) -> str:
    """Return a scene's TOML dict as canonical JSON (the identity of a run's scene)."""
    return json.dumps(raw, sort_keys=True, default=str)


# ----------------------------------------------------------------------------- names
def _short_names(keys: list[str]) -> dict[str, str]:
    """Return each key's name in run names: the part after the section, unless two keys share it."""
    tails = [k.split(".", 1)[1] for k in keys]
    return {k: (t if tails.count(t) == 1 else k) for k, t in zip(keys, tails)}


def format_value(v: Any) -> str:
    """Return a value as written in run names and CSV cells: 2.5, 1000 (not 1000.0), 1e-05, 20x10x10."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        s = repr(v)
        return s[:-2] if s.endswith(".0") else s
    if isinstance(v, list):
        return "x".join(format_value(x) for x in v)
    return str(v)


def case_label(values: dict, short: dict[str, str]) -> str:
    """Return 'r_ad=2.5,r_det=12' for a case's values (file order)."""
    return ",".join(f"{short.get(k, k)}={format_value(v)}" for k, v in values.items())


def run_name(values: dict, seed: int, short: dict[str, str]) -> str:
    """Return a run's folder name: its case's values and its seed, e.g. 'r_ad=2.5,seed=1'."""
    label = case_label(values, short)
    name = f"{label},seed={seed}" if label else f"seed={seed}"
    return re.sub(r"[^A-Za-z0-9._=,+-]", "-", name)


# ----------------------------------------------------------------------------- cost
def estimate(scene: Scene) -> dict[str, float]:
    """Return a run's rough cost: steps, cells (a guess of the mean count) and seconds of one core.

    seconds = steps x cells x COST_PER_CELL_STEP[bodies?]; cells = placed + wall-adherent +
    the free cells in transit (influx_rate x box length / |flow x|). Within a factor of ~3 on
    the scenes it was calibrated on; a growing streamer (thousands of cells late in a paper
    run) and adaptive sub-steps make it an underestimate, and the first run on a machine adds
    numba's compilation (~30 s) and meshing.
    """
    steps = scene.time.n_steps
    c = scene.cells
    cells = len(c.place) + c.wall_adherent
    if scene.box is not None and c.influx_rate > 0:
        cells += c.influx_rate * scene.box[0] / max(abs(scene.flow[0]), 1e-12)
    cells = max(cells, 1.0)
    return {"steps": steps, "cells": cells,
            "seconds": steps * cells * COST_PER_CELL_STEP[bool(scene.bodies)]}


# ----------------------------------------------------------------------------- the folder
def select(sweep: Sweep, patterns: list[str] | None) -> set[str] | None:
    """Return the names of the runs matching one of the --only patterns (shell globs on the
    run names, e.g. "r_ad=*,seed=2"), or None (every run) without patterns."""
    if not patterns:
        return None
    names = [r.name for r in sweep.runs]
    chosen: set[str] = set()
    for pat in patterns:
        hit = fnmatch.filter(names, pat)
        if not hit:
            raise InputError("--only", f"{pat!r} matches none of the sweep's {len(names)} run "
                                       f"names (e.g. {names[0]!r})")
        chosen.update(hit)
    return chosen


def run_dir(out: Path, run: RunSpec) -> Path:
    """Return DIR/runs/<name>/."""
    return out / "runs" / run.name


def finished(rundir: Path, raw: dict) -> dict | None:
    """Return the stored result of a run that finished ok with this scene, else None.

    The same scene but for the step controls a restart may change (pbem.sim.run.RESTART_MAY_CHANGE,
    t_end apart) is this scene: an [override] of an accuracy knob such as time.tol or
    time.gain_adapt goes to the runs still to finish, and a finished run is not continued to
    the end it already has. A later t_end continues it.
    """
    rf = rundir / RESULT_FILE
    if not (rf.is_file() and (rundir / "summary.json").is_file()):
        return None
    try:
        res = json.loads(rf.read_text())
    except (OSError, ValueError):
        return None
    if res.get("status") != "ok":
        return None
    if res.get("scene") != canonical(raw) and not _same_but_step(res.get("scene"), raw):
        return None
    return res


def _same_but_step(stored, raw: dict) -> bool:
    """Return whether a result's stored scene (canonical JSON) is raw's scene but for the step controls, t_end equal."""
    from pbem.sim.run import scene_key

    try:
        was = json.loads(stored)
    except (TypeError, ValueError):
        return False
    if not isinstance(was, dict):
        return False
    return (scene_key(was) == scene_key(raw)
            and was.get("time", {}).get("t_end") == raw.get("time", {}).get("t_end"))


def _readable_checkpoint(h5: Path) -> bool:
    """Return True when run.h5 opens and holds a complete checkpoint."""
    from pbem.output.runfile import read_checkpoint, read_root_attrs

    try:
        read_root_attrs(h5)
        read_checkpoint(h5)
    except (InputError, OSError, KeyError, ValueError):
        return False
    return True


def run_state(out: Path, run: RunSpec) -> str:
    """Return what a sweep does with a run: 'done' (skipped), 'continue' (from its run.h5), 'new'.

    Raises InputError when the run's folder holds a run.h5 this run cannot continue (another
    scene, or a checkpoint after the new t_end): nothing is overwritten.
    """
    from pbem.sim.run import RUN_FILE, check_restart

    d = run_dir(out, run)
    if finished(d, run.raw) is not None:
        return "done"
    h5 = d / RUN_FILE
    if not h5.exists():
        return "new"
    if not _readable_checkpoint(h5):
        return "new"  # run_one moves the broken file aside and starts again
    try:
        check_restart(run.scene, h5, d)
    except InputError as e:
        raise InputError("--out", f"{h5} cannot be continued by this sweep's run {run.name} "
                                  f"({e.key}: {e.message}); choose a new folder") from None
    return "continue"


def check_out(sweep: Sweep, out: Path) -> None:
    """Refuse an output folder that holds something else than this sweep (InputError, one line)."""
    from pbem.sim.run import scene_key

    if out.exists() and not out.is_dir():
        raise InputError("--out", f"{out} exists and is not a directory")
    st = out / STATE_FILE
    if st.is_file():
        try:
            was = json.loads(st.read_text())
        except (OSError, ValueError):
            raise InputError("--out", f"{st} is unreadable: choose a new folder") from None
        if was.get("base") != scene_key(sweep.base):
            raise InputError("--out", f"{out} holds a different sweep (another base scene, or "
                                      f"[override] of keys a restart cannot change; its file is "
                                      f"{out / 'sweep.toml'}): choose a new folder")
    elif out.is_dir() and any(p.name != ".sweep.lock" for p in out.iterdir()):
        raise InputError("--out", f"{out} is not empty and holds no sweep ({STATE_FILE}): "
                                  "choose a new folder")


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Let SIGTERM (kill, a batch job's end) stop the sweep as Ctrl-C does (the cluster closed, each run at its checkpoint)."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers belong to the main thread; a driver in a thread keeps its own
        return

    def on_term(signum, frame):
        raise KeyboardInterrupt

    before = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


@contextlib.contextmanager
def folder_lock(out: Path) -> Iterator[None]:
    """Hold DIR/.sweep.lock (flock) while a sweep works in DIR; a second pbem sweep there is refused.

    A DIR this call created is removed again when the sweep stops with nothing in it but the lock."""
    import fcntl
    import shutil

    from pbem.output.files import prepare_out

    created = not out.exists()
    out = prepare_out(out)
    lock = out / ".sweep.lock"
    ok = False
    with open(lock, "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise InputError("--out", f"another pbem sweep is working in {out}") from None
        try:
            yield
            ok = True
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
            if created and not ok and [p.name for p in out.iterdir()] == [lock.name]:
                shutil.rmtree(out)


def prepare(sweep: Sweep, out: Path) -> dict[str, str]:
    """Validate DIR, then write DIR/sweep.json, DIR/sweep.toml and each unfinished run's
    scene.toml; return {run name: 'done' | 'continue' | 'new'}."""
    from pbem.output.files import prepare_out, write_json, write_text
    from pbem.sim.run import scene_key

    check_out(sweep, out)
    states = {r.name: run_state(out, r) for r in sweep.runs}  # every check before any write
    out = prepare_out(out)
    write_json(out / STATE_FILE, {"base": scene_key(sweep.base), "source": sweep.source,
                                  "keys": sweep.keys,
                                  "runs": [{"name": r.name, "values": r.values, "seed": r.seed}
                                           for r in sweep.runs]})
    write_text(out / "sweep.toml", sweep.text or "")
    for r in sweep.runs:
        if states[r.name] != "done":
            d = run_dir(out, r)
            d.mkdir(parents=True, exist_ok=True)
            write_text(d / "scene.toml", dump_toml(r.raw, f"run {r.name} of the sweep {sweep.path}\n"
                                                          f"base scene: {sweep.source}"))
    return states


# ----------------------------------------------------------------------------- one run
def task_of(out: Path, run: RunSpec, mesh_dir: Path, threads: int = 1) -> dict[str, Any]:
    """Return the task dictionary run_one takes (plain data: it travels to a Dask worker)."""
    return {"name": run.name, "dir": str(run_dir(out, run).resolve()), "raw": run.raw,
            "mesh_dir": str(Path(mesh_dir).resolve()),
            "stop_file": str((Path(out) / STOP_FILE).resolve()), "threads": int(threads)}


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return (msg[0] if msg else type(e).__name__)[:300]


def numbers_of(summary: dict) -> dict[str, Any]:
    """Return a run's results columns from its summary.json: l_st_mean (a), N_mean, E, mu_s
    (None when the rheology fit had no data), dissociations (count of l_st's falls), the
    break-offs: their count, cells in all and largest piece (cells), and the process's peak
    memory peak_rss_mib (MiB; not a NUMBER_COLUMN: it is not a result of the physics)."""
    st = summary.get("streamer", {})
    rh = summary.get("rheology", {}) or {}
    bo = st.get("breakoff_stats") or {}
    return {"l_st_mean": st.get("mean_length"), "N_mean": st.get("mean_adherent"),
            "E": rh.get("E"), "mu_s": rh.get("mu_s"),
            "dissociations": (st.get("dissociations") or {}).get("count"),
            "breakoffs": bo.get("count"), "breakoff_cells": bo.get("cells"),
            "breakoff_max_cells": bo.get("max_cells"),
            "peak_rss_mib": (summary.get("dynamics") or {}).get("peak_rss_mib")}


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    """Run one run of a sweep to its t_end in task["dir"], continuing its own run.h5 when there
    is one; return its result (status 'ok' or 'failed: <one line>', numbers, wall_time_s).

    Bad input, a blow-up and a failed solver are results (a retry would fail the same way);
    anything else raises, so that Dask retries the task, which continues from the checkpoint.
    Once task["stop_file"] exists (a stopping sweep) the run stops after its current step
    with a checkpoint there, status STOPPED; a run not yet started does not start.
    """
    from pbem.errors import Interrupted
    from pbem.output.files import write_json
    from pbem.sim.run import RUN_FILE, run_dynamic

    t0 = time.perf_counter()
    d = Path(task["dir"])
    raw = task["raw"]
    os.environ["PBEM_MESH_DIR"] = task["mesh_dir"]
    done = finished(d, raw)
    if done is not None:
        return {**done, "skipped": True}
    stop_file = task.get("stop_file")
    if stop_file is not None and os.path.exists(stop_file):
        return {"name": task["name"], "status": STOPPED, "wall_time_s": 0.0, "t": None}
    threads = _run_threads(task.get("threads", 1))
    d.mkdir(parents=True, exist_ok=True)
    h5 = d / RUN_FILE
    note = ""
    with open(d / "run.log", "a") as logf:
        def progress(msg: str) -> None:
            logf.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}\n")
            logf.flush()

        restart = None
        if h5.exists():
            if _readable_checkpoint(h5):
                restart = h5
                progress(f"sweep: continuing {h5} from its last checkpoint")
            else:
                aside = h5.with_name(f"{h5.name}.unreadable-{int(time.time())}")
                h5.replace(aside)
                note = f"run.h5 was unreadable (moved to {aside.name}), started again"
                progress(f"sweep: {note}")
        status, numbers = "ok", {}
        try:
            scene = parse_scene(raw, base_dir=d)
            if scene.bodies:
                from pbem.bem.petsc import init_petsc

                init_petsc([])
            s = run_dynamic(scene, d, restart=restart, progress=progress,
                            stop_file=Path(stop_file) if stop_file is not None else None)
            numbers = numbers_of(s)
        except Interrupted as e:  # the sweep stops: this run is pending, at its checkpoint
            progress(f"sweep: stopped at t = {e.t:g} with a checkpoint there")
            return {"name": task["name"], "status": STOPPED, "t": e.t,
                    "wall_time_s": time.perf_counter() - t0}
        except InputError as e:
            status = f"failed: {e.key}: {e.message}"
        except BlowUp as e:
            status = f"failed: {e}"
        except SolverError as e:
            status = f"failed: solver: {_one_line(e)}"
        if status != "ok":
            progress(f"sweep: {status}")
    res = {"name": task["name"], "status": status, **numbers,
           "wall_time_s": time.perf_counter() - t0, "restarted": restart is not None,
           "note": note, "threads": threads}
    write_json(d / RESULT_FILE, {**res, "scene": canonical(raw)})
    return res


def _run_threads(threads: int = 1) -> int:
    """Run this run on `threads` numba threads (default 1: a worker is one core, and the runs'
    bits do not depend on the machine), at most the worker's NUMBA_NUM_THREADS; return it."""
    try:
        import numba

        n = max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS))
        numba.set_num_threads(n)
        return n
    except (ImportError, ValueError):
        return 1


# ----------------------------------------------------------------------------- results
NUMBER_COLUMNS = ("l_st_mean", "N_mean", "E", "mu_s", "dissociations", "breakoffs",
                  "breakoff_cells", "breakoff_max_cells")


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return format_value(v)


def results_rows(sweep: Sweep, results: dict[str, dict]) -> tuple[list[str], list[list[str]]]:
    """Return (header, rows) of results.csv: one row per run, in the sweep's order."""
    header = ["run", *sweep.keys, "seed", *NUMBER_COLUMNS, "status", "wall_time_s", "peak_rss_mib"]
    rows = []
    for r in sweep.runs:
        res = results.get(r.name, {"status": "pending"})
        rows.append([r.name, *(_cell(sweep.value(r, k)) for k in sweep.keys), str(r.seed),
                     *(_cell(res.get(c)) for c in NUMBER_COLUMNS), res.get("status", "pending"),
                     _cell(res.get("wall_time_s")), _cell(res.get("peak_rss_mib"))])
    return header, rows


def summary_rows(sweep: Sweep, results: dict[str, dict]) -> tuple[list[str], list[list[str]]]:
    """Return (header, rows) of summary.csv: per case, the mean and sample s.d. over its ok seeds."""
    import numpy as np

    cols = ("l_st_mean", "N_mean", "E", "mu_s")
    header = [*sweep.keys, "seeds", "ok"]
    for c in cols:
        header += [c, f"{c}_sd"]
    groups: dict[tuple, list[RunSpec]] = {}
    for r in sweep.runs:
        groups.setdefault(tuple(_cell(sweep.value(r, k)) for k in sweep.keys), []).append(r)
    rows = []
    for key, runs in groups.items():
        ok = [results[r.name] for r in runs if results.get(r.name, {}).get("status") == "ok"]
        row = [*key, str(len(runs)), str(len(ok))]
        for c in cols:
            v = np.array([x[c] for x in ok if x.get(c) is not None], float)
            row += [_cell(float(v.mean())) if len(v) else "",
                    _cell(float(v.std(ddof=1))) if len(v) > 1 else ""]
        rows.append(row)
    return header, rows


def write_tables(sweep: Sweep, out: Path, results: dict[str, dict]) -> None:
    """Write DIR/results.csv and DIR/summary.csv (atomically)."""
    from pbem.output.files import write_text

    for name, (header, rows) in (("results.csv", results_rows(sweep, results)),
                                 ("summary.csv", summary_rows(sweep, results))):
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)
        write_text(out / name, buf.getvalue())


# ----------------------------------------------------------------------------- the campaign
def dry_run_text(sweep: Sweep, out: Path, workers: int, only: set[str] | None = None) -> str:
    """Return --dry-run's listing: each run with its steps, cells, estimated cost and state
    (an unfinished run that --only leaves out is listed as 'not selected', not costed)."""
    from pbem.sim.progress import duration

    check_out(sweep, out)  # a folder holding another sweep is refused here too
    w = max(len(r.name) for r in sweep.runs)
    lines = [f"sweep {sweep.path}: base scene {sweep.source}; {len(sweep.runs)} run(s)"
             + (f" ({sweep.merged} repeated case(s) merged)" if sweep.merged else "")
             + f", into {out}/runs/",
             f"  {'run':<{w}}  {'steps':>9}  {'cells~':>7}  {'cost~':>8}  state"]
    est = {r.name: estimate(r.scene) for r in sweep.runs}
    states = {r.name: run_state(out, r) for r in sweep.runs}
    # the constant calibrated on this sweep's own finished runs (one-piece runs only: a
    # continued run's wall time is its last piece's), when there are any
    ratios = []
    for r in sweep.runs:
        res = finished(run_dir(out, r), r.raw) if states[r.name] == "done" else None
        if res and not res.get("restarted") and (res.get("wall_time_s") or 0) > 0:
            ratios.append(float(res["wall_time_s"]) * res.get("threads", 1) / est[r.name]["seconds"])
    scale = float(statistics.median(ratios)) if ratios else 1.0
    total, todo = 0.0, 0.0
    for r in sweep.runs:
        e, st = est[r.name], states[r.name]
        sec = e["seconds"] * scale
        total += sec
        if st != "done" and only is not None and r.name not in only:
            st = f"{st}, not selected (--only)"
        else:
            todo += 0.0 if st == "done" else sec
        lines.append(f"  {r.name:<{w}}  {e['steps']:>9}  {e['cells']:>7.0f}  "
                     f"{duration(sec):>8}  {st}")
    bodies = bool(sweep.base.bodies)
    k = COST_PER_CELL_STEP[bodies]
    how = (f"steps x cells x {k * scale:.3g} s: {scale:.2g} x the constant of scenes "
           f"{'with' if bodies else 'without'} bodies, the median over this sweep's "
           f"{len(ratios)} finished one-piece run(s) (from {min(ratios):.2g} to {max(ratios):.2g} x)"
           if ratios else
           f"steps x cells x {k:g} s, the constant of scenes {'with' if bodies else 'without'} "
           "bodies; rough: within a factor ~3, an underestimate for growing streamers")
    lines.append(f"estimated cost: {duration(total)} of one core in all, {duration(todo)} still to "
                 f"run; ~{duration(todo / max(workers, 1))} on {workers} worker(s) ({how})")
    return "\n".join(lines)


def run_sweep(sweep: Sweep, out: Path, *, scheduler: str | None = None, workers: int | None = None,
              log: Callable[[str], None] | None = None, only: set[str] | None = None,
              threads: int = 1) -> dict[str, dict]:
    """Run every unfinished run of the sweep (of `only`'s names, when given) on Dask; write
    results.csv and summary.csv as runs finish (a run left out is 'pending'); return
    {run name: result} of the finished and the run ones. threads: numba/BLAS threads per run
    (a cluster of this machine only)."""
    from pbem.bem.solver import default_mesh_dir, log as default_log
    from pbem.sim import cluster

    log = log or default_log
    out = Path(out)
    check_out(sweep, out)
    with sigterm_as_interrupt(), folder_lock(out):
        states = {r.name: run_state(out, r) for r in sweep.runs}  # read only; raises on a conflict

        def wanted(r: RunSpec) -> bool:
            return states[r.name] != "done" and (only is None or r.name in only)

        todo = [r for r in sweep.runs if wanted(r)]
        left = sum(states[r.name] != "done" for r in sweep.runs) - len(todo)
        left_note = f"; {left} unfinished run(s) not selected by --only" if left else ""
        if not todo:
            prepare(sweep, out)
            results = {r.name: {**finished(run_dir(out, r), r.raw), "skipped": True}
                       for r in sweep.runs if states[r.name] == "done"}
            write_tables(sweep, out, results)
            log(f"sweep: all {len(sweep.runs) - left} {'selected ' if only is not None else ''}"
                f"run(s) finished before (skipped){left_note}; wrote "
                f"{out / 'results.csv'} and {out / 'summary.csv'}")
            return results
        # the cluster first: a scheduler that cannot be reached leaves DIR as it was
        with cluster.connect(sweep.cluster, scheduler=scheduler, workers=workers,
                             n_runs=len(todo), log=log, threads=threads) as client:
            states = prepare(sweep, out)
            results: dict[str, dict] = {}
            for r in sweep.runs:
                if states[r.name] == "done":
                    results[r.name] = {**finished(run_dir(out, r), r.raw), "skipped": True}
            todo = [r for r in sweep.runs if wanted(r)]
            write_tables(sweep, out, results)
            log(f"sweep: {len(sweep.runs)} run(s): {len(results)} finished before (skipped), "
                f"{sum(states[r.name] == 'continue' for r in todo)} to continue from their "
                f"checkpoints, {sum(states[r.name] == 'new' for r in todo)} new{left_note}")
            mesh_dir = default_mesh_dir()
            tasks = [(r.name, task_of(out, r, mesh_dir, threads), estimate(r.scene)["seconds"])
                     for r in todo]
            t0 = time.perf_counter()
            failed = [0]

            def on_done(name: str, res: dict | None, err: BaseException | None) -> None:
                if res is not None and res.get("status") == STOPPED:  # pending, at its checkpoint
                    if res.get("t") is not None:
                        log(f"sweep: {name}: stopped at t = {res['t']:g} with a checkpoint there")
                    return
                if res is None:
                    res = {"name": name, "status": f"failed: {cluster.describe_error(err)}"}
                results[name] = res
                if res["status"] != "ok":
                    failed[0] += 1
                write_tables(sweep, out, results)
                took = res.get("wall_time_s")
                log(f"sweep: {len(results)}/{len(sweep.runs) - left} runs done, {failed[0]} failed, "
                    f"{time.perf_counter() - t0:.0f} s; {name}: {res['status']}"
                    + (f" in {took:.1f} s" if took is not None else "")
                    + (" (continued from its checkpoint)" if res.get("restarted") else ""))

            stop = out / STOP_FILE
            stop.unlink(missing_ok=True)  # a stop of an earlier sweep here

            def on_stop() -> None:
                stop.touch()
                log(f"sweep: stopping: each run stops after its current step with a checkpoint "
                    f"there (up to {cluster.STOP_WAIT:.0f} s; Ctrl-C again stops at once, each "
                    f"run at its last checkpoint)")

            drained = cluster.run_tasks(client, run_one, tasks, on_done, on_stop=on_stop)
            if drained is not None:  # stopped: the tables hold what finished
                write_tables(sweep, out, results)
                if drained:
                    stop.unlink(missing_ok=True)
                else:
                    log(f"sweep: some runs did not report back (their workers stopped too, or "
                        f"they did not stop within {cluster.STOP_WAIT:.0f} s); each continues "
                        f"from its last checkpoint ({stop} stays until the next pbem sweep here)")
                raise KeyboardInterrupt
        log(f"sweep: wrote {out / 'results.csv'} and {out / 'summary.csv'}")
        return results

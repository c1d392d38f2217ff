"""Error against run time for one accuracy knob (pbem converge).

Static scenes: the body forces against an analytic reference or the most accurate run.
Cell runs (scenes with [time]): the cells' final positions against the most accurate run.
"""

from __future__ import annotations

import csv
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from pbem.cells.periodic import separation
from pbem.output.matplotlib import plot_convergence
from pbem.scene import Scene, override

# 1/K for a simple cubic array of spheres (Hasimoto 1959, Sangani & Acrivos 1982),
# valid for small volume fraction phi: drag = 6 pi mu a U K, U the cell-averaged velocity.
HASIMOTO = (1.0, -1.7601, 1.0, -1.5593)  # coefficients of phi^0, phi^(1/3), phi, phi^2
HASIMOTO_MAX_PHI = 0.01


def hasimoto_K(phi: float) -> float:
    """Return the drag factor K(phi) of a dilute simple cubic sphere array."""
    c = HASIMOTO
    return 1.0 / (c[0] + c[1] * phi ** (1 / 3) + c[2] * phi + c[3] * phi ** 2)


def analytic_forces(scene: Scene) -> tuple[np.ndarray, str] | None:
    """Return (forces (n_bodies, 3), name) of an analytic reference, when the scene has one."""
    if len(scene.bodies) != 1 or scene.bodies[0].kind != "sphere":
        return None
    a = scene.bodies[0].radius
    U = np.asarray(scene.flow, float)
    if scene.box is None:
        return (6 * math.pi * a * U)[None, :], "Stokes drag 6 pi mu a U"
    L = scene.box
    if max(L) - min(L) > 1e-12 * max(L):
        return None
    phi = 4 / 3 * math.pi * a ** 3 / L[0] ** 3
    if phi > HASIMOTO_MAX_PHI:
        return None
    return (6 * math.pi * a * U * hasimoto_K(phi))[None, :], f"Hasimoto series, phi={phi:.3g}"


def _most_accurate_index(key: str, values: list[Any]) -> int:
    """Return the index of the most accurate value of a knob (finest mesh, tightest tol)."""
    v = [float(x) for x in values]
    return int(np.argmax(v)) if key.endswith("images") else int(np.argmin(v))


def observed_order(x: np.ndarray, err: np.ndarray) -> float:
    """Return the slope of log(err) against log(x) (least squares)."""
    ok = (err > 0) & np.isfinite(err)
    if ok.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(x[ok]), np.log(err[ok]), 1)[0])


def run_convergence(scenes: list[Scene], key: str, values: list[Any], out: Path,
                    reference: str = "auto") -> int:
    """Solve each scene, compare forces with the reference, write CSV and PNG; return 0."""
    from pbem.bem.solver import log, on_root, solve_scene, summary_dict
    from pbem.output.files import write_json

    # warm-up: the first solve in a process pays for loading compiled kernels and PETSc
    solve_scene(scenes[0], progress=lambda m: None)
    runs = []
    for s, v in zip(scenes, values):
        log(f"converge: {key} = {v}")
        sol = solve_scene(s)
        runs.append((v, sol))
        rd = out / "runs" / f"{key}={v}"
        rd.mkdir(parents=True, exist_ok=True)
        if on_root(sol):
            write_json(rd / "summary.json", summary_dict(sol))
    # an analytic reference measures the discretisation error, so it serves mesh knobs; for
    # ewald.* the mesh error would swamp the Ewald error, so those compare with the finest run
    ana = analytic_forces(scenes[-1]) if (reference == "auto" and key.startswith("mesh.")) else None
    if ana is not None:
        ref, ref_name = ana
        ref_idx = None
    else:
        ref_idx = _most_accurate_index(key, values)
        ref = runs[ref_idx][1].forces
        ref_name = f"finest run ({key} = {values[ref_idx]})"
    scale = max(float(np.max(np.linalg.norm(ref, axis=1))), 1e-300)
    rows = []
    for i, (v, sol) in enumerate(runs):
        err = float(np.max(np.linalg.norm(sol.forces - ref, axis=1)) / scale) if i != ref_idx else None
        t = sol.info["timings"]
        rows.append({"value": v, "nodes": sol.mesh.n_nodes, "elements": sol.mesh.n_elements,
                     "error": err, "time_s": t["total_s"], "assemble_s": t["assemble_s"],
                     "factor_s": t["factor_s"], "solve_s": t["solve_s"],
                     "F0": [float(x) for x in sol.forces[0]]})
    xs = np.array([float(r["value"]) for r in rows if r["error"] is not None])
    es = np.array([r["error"] for r in rows if r["error"] is not None])
    order = observed_order(xs, es)
    if not on_root(runs[0][1]):
        return 0
    with open(out / ".convergence.csv.tmp", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([key, "nodes", "elements", "rel_error", "time_s", "assemble_s", "factor_s",
                     "solve_s", "F0_x", "F0_y", "F0_z"])
        for r in rows:
            w.writerow([r["value"], r["nodes"], r["elements"],
                        "" if r["error"] is None else f"{r['error']:.6e}",
                        f"{r['time_s']:.4f}", f"{r['assemble_s']:.4f}", f"{r['factor_s']:.4f}",
                        f"{r['solve_s']:.4f}", *[f"{x:.10g}" for x in r["F0"]]])
    (out / ".convergence.csv.tmp").replace(out / "convergence.csv")
    write_json(out / "convergence.json", {"key": key, "reference": ref_name,
                                          "reference_forces": ref, "observed_order": order,
                                          "rows": rows})
    plot_convergence(rows, key, ref_name, order, out / "convergence.png")
    print(f"{key:>12} {'nodes':>7} {'rel.error':>11} {'time (s)':>9}")
    for r in rows:
        e = "reference" if r["error"] is None else f"{r['error']:.3e}"
        print(f"{r['value']!s:>12} {r['nodes']:>7} {e:>11} {r['time_s']:9.2f}")
    print(f"reference: {ref_name}; observed order of the error in {key}: {order:.2f}")
    log(f"wrote {out / 'convergence.csv'} and {out / 'convergence.png'}")
    return 0


CELL_SECTIONS = ("time", "adhesion", "cells", "output")  # scene sections build_flow does not read


def final_cells(run_h5: Path) -> tuple[float, np.ndarray, np.ndarray, int]:
    """Return (t, ids (n,), positions (n, 3), bonds) of a cell run's last snapshot."""
    import h5py

    from pbem.output.runfile import read_snapshot

    with h5py.File(run_h5, "r") as f:
        k = max(int(x) for x in f["snapshots"])
    snap = read_snapshot(run_h5, k)
    return (snap.t, snap.ids.astype(np.int64), snap.positions.astype(float),
            len(np.asarray(snap.bonds).reshape(-1, 2)))


def position_error(ids, pos, ref_ids, ref_pos, box) -> tuple[float, int]:
    """Return (largest |x - x_ref| over the cells in both (a), how many cells are in one only).

    Minimum image in y and z for a box (cells do not wrap in x).
    """
    common, ia, ib = np.intersect1d(ids, ref_ids, return_indices=True)
    d = separation(ref_pos[ib], pos[ia], box)
    err = float(np.sqrt((d ** 2).sum(axis=1)).max()) if len(common) else float("nan")
    return err, len(ids) + len(ref_ids) - 2 * len(common)


def run_cell_convergence(scenes: list[Scene], key: str, values: list[Any], out: Path) -> int:
    """Run each cell scene to t_end, compare the final positions with the most accurate run;
    write convergence.csv/.json/.png; return 0.

    The runs share their seed, so their influx is the same; where bond events (a bond that
    forms or breaks in one run and not in another) or cells leaving differ, the comparison
    measures that, not the knob's error, and the line says so.
    """
    from pbem.bem.solver import log
    from pbem.output.files import write_json
    from pbem.cells.flow import build_flow
    from pbem.sim.run import run_dynamic

    # a knob of the cells or the stepping leaves the walls and sums as they are: build them
    # once (each run's time is then its stepping); other knobs rebuild them per run
    shared = key.split(".", 1)[0] in CELL_SECTIONS
    built = build_flow(scenes[0], progress=lambda m: None) if shared else None
    try:
        # warm-up: one step of the first scene, so that no run pays for loading compiled kernels
        s0 = scenes[0]
        dt = s0.time.dt
        warm = s0
        for k, v in (("time.t_end", dt), ("output.every", dt), ("output.checkpoint_every", dt),
                     ("output.average_from", 0.0)):
            warm = override(warm, k, v)
        with tempfile.TemporaryDirectory() as tmp:
            run_dynamic(warm, Path(tmp), progress=lambda m: None, built=built)
        runs = []
        for s, v in zip(scenes, values):
            log(f"converge: {key} = {v}")
            rd = out / "runs" / f"{key}={v}"
            rd.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            summ = run_dynamic(s, rd, progress=lambda m: None, built=built)
            runs.append((v, time.perf_counter() - t0, summ, final_cells(rd / "run.h5")))
    finally:
        if built is not None and built[0] is not None:
            built[0].destroy()
    ref_idx = _most_accurate_index(key, values)
    _, ref_ids, ref_pos, ref_bonds = runs[ref_idx][3]
    ref_name = f"most accurate run ({key} = {values[ref_idx]})"
    rows = []
    for i, (v, wall_s, summ, (t, ids, pos, nb)) in enumerate(runs):
        err, unmatched = (None, 0) if i == ref_idx else position_error(ids, pos, ref_ids, ref_pos,
                                                                       scenes[i].box)
        d = summ.get("dynamics", {})
        rows.append({"value": v, "t": t, "cells": len(ids), "bonds": nb, "error": err,
                     "unmatched_cells": unmatched, "bonds_differ": nb != ref_bonds,
                     "time_s": wall_s, "loop_s": d.get("loop_s"),
                     "substeps": d.get("mean_substeps")})
    xs = np.array([float(r["value"]) for r in rows if r["error"] is not None])
    es = np.array([r["error"] for r in rows if r["error"] is not None])
    order = observed_order(xs, es)
    with open(out / ".convergence.csv.tmp", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([key, "cells", "bonds", "position_error_a", "time_s", "loop_s",
                    "mean_substeps", "unmatched_cells", "bonds_differ"])
        for r in rows:
            w.writerow([r["value"], r["cells"], r["bonds"],
                        "" if r["error"] is None else f"{r['error']:.6e}",
                        f"{r['time_s']:.4f}", f"{r['loop_s']:.4f}", f"{r['substeps']:.3f}",
                        r["unmatched_cells"], int(r["bonds_differ"])])
    (out / ".convergence.csv.tmp").replace(out / "convergence.csv")
    write_json(out / "convergence.json", {"key": key, "reference": ref_name,
                                          "observed_order": order, "rows": rows,
                                          "error": "largest |x - x_ref| of the cells at t_end, a"})
    plot_convergence(rows, key, ref_name, order, out / "convergence.png",
          ylabel="largest cell position error at t_end (a)")
    print(f"{key:>12} {'cells':>6} {'bonds':>6} {'error (a)':>11} {'time (s)':>9}")
    for r in rows:
        e = "reference" if r["error"] is None else f"{r['error']:.3e}"
        flag = "  (bond events or cells differ from the reference)" if (
            r["unmatched_cells"] or r["bonds_differ"]) else ""
        print(f"{r['value']!s:>12} {r['cells']:>6} {r['bonds']:>6} {e:>11} {r['time_s']:9.2f}{flag}")
    print(f"reference: {ref_name}; observed order of the error in {key}: {order:.2f}")
    log(f"wrote {out / 'convergence.csv'} and {out / 'convergence.png'}")
    return 0



"""Error against run time for one accuracy knob (pbem converge)."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from .scene import Scene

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
    from .api import log, solve_scene, summary_dict
    from .io import write_json

    # warm-up: the first solve in a process pays for loading compiled kernels and PETSc
    solve_scene(scenes[0], progress=lambda m: None)
    runs = []
    for s, v in zip(scenes, values):
        log(f"converge: {key} = {v}")
        sol = solve_scene(s)
        runs.append((v, sol))
        rd = out / "runs" / f"{key}={v}"
        rd.mkdir(parents=True, exist_ok=True)
        if sol.info.get("rank", 0) == 0:
            write_json(rd / "summary.json", summary_dict(sol))
    rank = runs[0][1].info.get("rank", 0)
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
    if rank != 0:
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
    _plot(rows, key, ref_name, order, out / "convergence.png")
    print(f"{key:>12} {'nodes':>7} {'rel.error':>11} {'time (s)':>9}")
    for r in rows:
        e = "reference" if r["error"] is None else f"{r['error']:.3e}"
        print(f"{r['value']!s:>12} {r['nodes']:>7} {e:>11} {r['time_s']:9.2f}")
    print(f"reference: {ref_name}; observed order of the error in {key}: {order:.2f}")
    log(f"wrote {out / 'convergence.csv'} and {out / 'convergence.png'}")
    return 0


def _plot(rows, key, ref_name, order, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    pts = [(r["time_s"], r["error"], r["value"]) for r in rows if r["error"]]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9.5, 4.0), dpi=110)
    if pts:
        t, e, v = zip(*pts)
        ax.loglog(t, e, "o-")
        for ti, ei, vi in pts:
            ax.annotate(f"{vi}", (ti, ei), textcoords="offset points", xytext=(5, 5), fontsize=8)
        x = np.array([float(vi) for vi in v])
        bx.loglog(x, e, "o-", label="measured")
        if np.isfinite(order) and len(x) > 1:
            c = np.polyfit(np.log(x), np.log(np.array(e)), 1)
            xx = np.geomspace(x.min(), x.max(), 20)
            bx.loglog(xx, np.exp(np.polyval(c, np.log(xx))), "--", label=f"fit: order {order:.2f}")
        bx.legend(fontsize=8)
        bx.set_xticks(x)
        bx.set_xticklabels([f"{vi}" for vi in v], fontsize=8)
        ax.set_xticks(t)
        ax.set_xticklabels([f"{ti:.3g}" for ti in t], fontsize=8)
    for a in (ax, bx):
        a.grid(True, which="both", alpha=0.3)
        for axis in (a.xaxis, a.yaxis):
            axis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("run time (s)")
    ax.set_ylabel("relative error of the body forces")
    ax.set_title("error against run time", fontsize=10)
    bx.set_xlabel(key)
    bx.set_title(f"error against {key}", fontsize=10)
    fig.suptitle(f"reference: {ref_name}", fontsize=9)
    fig.tight_layout()
    tmp = path.with_name("." + path.name)
    fig.savefig(tmp, format="png")
    plt.close(fig)
    tmp.replace(path)

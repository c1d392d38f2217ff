"""Time of one coupled time step (two flow evaluations) against the number of cells, with its breakdown.

Usage: .venv/bin/python benchmarks/dynamics_step.py [--variant full|coarse]
                                                   [--cells 100,250,500,1000,2000]
                                                   [--bonded 0.2] [--steps 3] [--json FILE]
                                                   [--min-gap 2.0]
                                                   [--set time.scheme=ros2 --set time.dt=0.2 ...]

Scene: the paper's pillars (`pbem scene paper --variant ...`) with 100 wall cells on the
pillar faces (1a from the wall), a fraction --bonded of the cells in streamers grown from
them (chains of cells 2.5a apart, so each has 1-2 bonds at r_ad = 3), the rest free and
uniform in the fluid; with --min-gap G each streamer and free cell at least G (a) from the
cells placed before it (default 0: overlaps allowed, as in the results before 2026-12-24). Per step: wall solves (2 LU solves when any cell carries force),
cell-wall sums (cells' Stokeslets at the wall nodes, wall velocity at the cells), cell-cell
sums, bonds (forces, formation/breaking, connectivity). The baseline is one LU solve of the
same factored operator, timed in the same run (the machine is noisy: read the ratio), and
the step's own wall solves: step/solves is the step over the solves it took (2 LU solves a
try), timed in the same steps, so the machine's load weighs on both; it moves less between
runs than step/2LU. Target (issues 3, 19): per step <= 2x the time of the LU solves alone (2
per step). --set
KEY=VALUE overrides the scene (repeatable), e.g. the scheme, its dt, quadrature.cell_reuse.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def place_cells(scene, n_cells: int, frac_bonded: float, rng,
                min_gap: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Return (positions (n, 3), state codes (n,)): 100 wall cells, streamers, free cells.

    min_gap > 0 (a): streamer and free cells are placed at least min_gap from every cell
    placed before them (periodic distance), so that no pair starts overlapping.
    """
    from pbem.cells import model as C
    from pbem.cells.walls import nearest_wall

    box = np.array(scene.box)

    def clear(y) -> bool:
        if min_gap <= 0 or not pos:
            return True
        d = np.asarray(pos) - y
        d -= box * np.round(d / box)
        return bool((d * d).sum(axis=1).min() >= min_gap * min_gap)

    pillars = [b for b in scene.bodies if b.kind == "pillar"]
    pos, st = [], []
    for i in range(100):  # wall cells on random pillar faces, centre 1a from the face
        b = pillars[i % len(pillars)]
        h = b.side / 2 + 1.0
        face = rng.integers(4)
        s = rng.uniform(-b.side / 2, b.side / 2)
        off = [(h, s), (-h, s), (s, h), (s, -h)][face]
        pos.append([b.center[0] + off[0], (b.center[1] + off[1]) % box[1], rng.uniform(0, box[2])])
        st.append(C.WALL)
    n_b = int(frac_bonded * n_cells)
    k = 0
    while k < n_b:  # chains grown from wall cells, steps of 2.5a outward-ish
        x = np.array(pos[rng.integers(100)], float)
        for _ in range(rng.integers(3, 12)):
            for _try in range(20):
                y = x + 2.5 * _unit(rng)
                y[1:] %= box[1:]
                if (nearest_wall(pillars, y, scene.box)[0][0] >= 1.0 and 0 <= y[0] < box[0]
                        and clear(y)):
                    break
            else:
                if min_gap > 0:
                    break  # boxed in: start another chain
            pos.append(y)
            st.append(C.BONDED)
            x = y
            k += 1
            if k >= n_b:
                break
    while len(pos) < 100 + n_cells:
        y = rng.uniform(0, 1, 3) * box
        if nearest_wall(pillars, y, scene.box)[0][0] >= 1.0 and clear(y):
            pos.append(y)
            st.append(C.FREE)
    return np.array(pos), np.array(st, np.int8)


def paper_scene(variant: str, tag: str, sets: list[str] = ()):
    """Return the paper's scene (`pbem scene paper --variant`) with KEY=VALUE overrides, via /tmp/pbem_bench_TAG.toml."""
    from pbem.presets import paper_scene_toml
    from pbem.scene import load_scene, override, parse_value

    tmp = Path(f"/tmp/pbem_bench_{tag}.toml")
    tmp.write_text(paper_scene_toml(variant=variant))
    scene = load_scene(tmp)
    for kv in sets:
        k, v = kv.split("=", 1)
        scene = override(scene, k, parse_value(v))
    return scene


def step_sum_cases(variant: str, n_cells: int, tag: str):
    """Return (box (3,), cell positions (n,3), cases) for the three spectral Ewald sums of a coupled step.

    cases: (name, sources, tol, fixed sources, targets hinted) with the hints build_flow and
    PointSums give: the walls' response traction at the cells, the base grid (prepared), the
    cells at the cells; the cells placed as this benchmark places them (rng seed 7, 2a apart).
    """
    from pbem.bem.pointsums import point_sum_tol
    from pbem.bem.solver import build_green, build_mesh
    from pbem.bem.wallflow import WallFlow

    scene = paper_scene(variant, tag)
    mesh = build_mesh(scene)
    q = scene.quad
    wf = WallFlow(mesh, build_green(scene), q, None, local_ratio=q.wall_local_ratio)
    src, _ = wf.sources(np.zeros((mesh.n_nodes, 3)))
    pos, _ = place_cells(scene, n_cells, 0.2, np.random.default_rng(7), 2.0)
    cases = [("response traction at the cells", src, q.response_sum_tol, False, 1000),
             ("base grid at the cells", src, q.wall_sum_tol, True, 1000),
             ("cells at the cells", pos, point_sum_tol(scene), False, len(pos))]
    return np.array(scene.box), pos, cases


def _unit(rng):
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="full", choices=["full", "coarse"])
    ap.add_argument("--cells", default="100,250,500,1000,2000")
    ap.add_argument("--bonded", type=float, default=0.2)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--min-gap", type=float, default=0.0,
                    help="place streamer and free cells at least this far (a) from the others")
    ap.add_argument("--json", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()

    from pbem.cells import model as C
    from pbem.cells.dynamics import Dynamics
    from pbem.cells.state import RunState
    from pbem.bem.petsc import init_petsc
    from pbem.cells.flow import build_flow

    init_petsc([])
    scene = paper_scene(args.variant, "dyn", args.set)
    t0 = time.perf_counter()
    solver, flow = build_flow(scene, progress=lambda m: None)
    setup = time.perf_counter() - t0
    rng = np.random.default_rng(7)
    n3 = 3 * solver.mesh.n_nodes
    lu = []
    for _ in range(5):
        r = rng.standard_normal((solver.mesh.n_nodes, 3))
        ta = time.perf_counter()
        solver.solve(r)
        lu.append(time.perf_counter() - ta)
    t_lu = float(np.median(lu))
    cpu = subprocess.run(["sh", "-c", "grep -m1 'model name' /proc/cpuinfo | cut -d: -f2"],
                         capture_output=True, text=True).stdout.strip()
    print(f"# dynamics_step.py  {time.strftime('%Y-%m-%d %H:%M')}  {platform.node()}  "
          f"{os.cpu_count()} cores  {cpu}")
    print(f"# paper scene, variant {args.variant}: {solver.mesh.n_nodes} nodes (n = {n3}); "
          f"set-up (mesh, assembly, LU, sums) {setup:.1f} s; one LU solve {t_lu * 1e3:.1f} ms "
          f"(median of 5)")
    print(f"# {args.steps} {scene.time.scheme} steps (dt {scene.time.dt:g}) per row after one warm-up "
          f"step; times per step in ms{'; ' + ', '.join(args.set) if args.set else ''}")
    hdr = (f"{'cells':>6} {'bonded':>6} {'bonds':>6} {'step':>8} {'solve':>8} {'cellwall':>8} {'(nodes':>6} {'local':>5} {'far':>5} {'=base':>5} {'+resp)':>6} {'blob':>6} "
           f"{'cellcell':>8} {'bonds':>7} {'other':>7} {'bondsub':>8} {'tries':>5} {'step/2LU':>8} {'step/solves':>11}")
    print(hdr)
    rows = []
    for n in [int(v) for v in args.cells.split(",")]:
        pos, states = place_cells(scene, n, args.bonded, rng, args.min_gap)
        cs = C.CellSet()
        cs.add(pos, states)
        st = RunState(0, cs, C.BondSet(), np.random.default_rng(1))
        pairs, rest = C.new_bonds(cs, st.bonds, scene.adhesion.r_ad, scene.box)
        st.bonds.add(pairs, rest)
        C.update_states(cs, st.bonds)
        dyn = Dynamics(scene, flow)
        dyn.integrator.advance(st)  # warm-up (numba compile on the first row)
        flow.timers.clear()
        dyn.integrator.timers.clear()  # (dyn.timers is a merged copy)
        dyn.step_events.timers.clear()
        tries0 = dyn.integrator.counts.get("steps", 0)
        ta = time.perf_counter()
        for _ in range(args.steps):
            dyn.integrator.advance(st)
            st.step += 1
            dyn.events(st)
        per = (time.perf_counter() - ta) / args.steps
        tm = {k: v / args.steps for k, v in {**flow.timers, **dyn.timers}.items()}
        # counts, not times: the bond sub-steps, and the local part's evaluations and the
        # tracers' sub-steps (time.local = "rkc")
        counts = {k: tm.pop(k) for k in list(tm) if not k.endswith("_s")}
        subs = counts.get("substeps", 1.0)
        tries = (dyn.integrator.counts.get("steps", tries0 + args.steps) - tries0) / args.steps
        # cell_wall_{nodes,local,far}_s split cell_wall_s (cells -> nodes; the wall flow's local
        # correction and its far part), so they stay out of the sum
        sub = {k: tm.pop(k, 0.0) for k in ("cell_wall_nodes_s", "cell_wall_local_s", "cell_wall_far_s",
                                          "cell_wall_far_base_s", "cell_wall_far_response_s")}
        other = per - sum(tm.values())
        tm.update(sub)
        row = {"cells": n, "bonded": int((cs.state == C.BONDED).sum()), "bonds": st.bonds.m,
               "step_s": per, "lu_solve_s": t_lu, **tm, "other_s": other, "substeps": subs,
               "flow_substeps": tries, **{f"count_{k}": v for k, v in counts.items()},
               "ratio_to_2lu": per / (2 * t_lu),
               "ratio_to_solves": per / tm["wall_solve_s"] if tm.get("wall_solve_s", 0) > 0 else float("nan")}
        rows.append(row)
        print(f"{n:6d} {row['bonded']:6d} {row['bonds']:6d} {per * 1e3:8.1f} "
              f"{tm.get('wall_solve_s', 0) * 1e3:8.1f} {tm.get('cell_wall_s', 0) * 1e3:8.1f} "
              f"({tm['cell_wall_nodes_s'] * 1e3:5.1f} {tm['cell_wall_local_s'] * 1e3:5.1f} "
              f"{tm['cell_wall_far_s'] * 1e3:5.1f} {tm['cell_wall_far_base_s'] * 1e3:5.1f} "
              f"{tm['cell_wall_far_response_s'] * 1e3:6.1f}) "
              f"{tm.get('cell_wall_blob_s', 0) * 1e3:6.1f} "
              f"{tm.get('cell_cell_s', 0) * 1e3:8.1f} {(tm.get('bonds_s', 0) + tm.get('implicit_s', 0)) * 1e3:7.1f} "
              f"{other * 1e3:7.1f} {subs:8.1f} {tries:5.2f} {row['ratio_to_2lu']:8.2f} {row['ratio_to_solves']:11.2f}",
              flush=True)
    solver.destroy()
    if args.json:
        Path(args.json).write_text(json.dumps({"variant": args.variant, "rows": rows,
                                               "lu_solve_s": t_lu}, indent=1))


if __name__ == "__main__":
    main()

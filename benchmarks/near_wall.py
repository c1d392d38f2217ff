"""The cells' near-wall correction against its radius (quadrature.wall_local_ratio): time and error.

Usage: .venv/bin/python benchmarks/near_wall.py [--variant full|coarse] [--cells 4000]
                                               [--ratios 1.5,2,2.5,3,4] [--ref 6] [--reps 5]

The wall flow at the cells is the far rule's point sum plus a local correction on the elements
within wall_local_ratio diameters of a cell (bem.wallflow.WallFlow). At the cells of
benchmarks/dynamics_step.py (place_cells, rng seed 7, 2a apart; the free and bonded cells, whose
velocity a step evaluates) and for the scene's solved background traction (the wall operator is assembled and
factored once, as for a run), each ratio's correction is timed (median of --reps calls after a
warm-up, numba at its threads) and compared with the correction at --ref diameters (the mid rule
on every element within it: more accurate than the default). The far part is the same point sum
for every ratio, so the velocity differs by the corrections' difference alone; it is given as a
fraction of the largest velocity at the cells, v_inf included: the largest, the median, and the
median over the cells 1-2a from a pillar face (where bonded cells sit). Also: the share of cells with a
local element, and the local elements per such cell.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="full", choices=["full", "coarse"])
    ap.add_argument("--cells", type=int, default=4000)
    ap.add_argument("--ratios", default="1.5,2,2.5,3,4")
    ap.add_argument("--ref", type=float, default=6.0)
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    try:
        ratios = [float(v) for v in args.ratios.split(",")]
    except ValueError:
        print(f"near_wall.py: --ratios must be numbers separated by commas, got {args.ratios!r}",
              file=sys.stderr)
        sys.exit(2)

    from _timing import machine_line, median_ms
    from dynamics_step import paper_scene, place_cells
    from pbem.bem.petsc import init_petsc
    from pbem.bem.wallflow import WallFlow, _NO_ROWS, _local_velocity
    from pbem.cells.flow import build_flow
    from pbem.cells.model import WALL
    from pbem.cells.walls import nearest_wall

    init_petsc([])
    scene = paper_scene(args.variant, "nw")
    q = scene.quad
    if min(ratios + [args.ref]) < q.near_ratio:
        print(f"near_wall.py: every ratio must be >= quadrature.near_ratio = {q.near_ratio:g}",
              file=sys.stderr)
        sys.exit(2)
    solver, flow = build_flow(scene, progress=lambda m: None)
    try:
        mesh, green, f0 = solver.mesh, solver.green, solver.traction0
        pos, states = place_cells(scene, args.cells, 0.2, np.random.default_rng(7), 2.0)
        pts = np.ascontiguousarray(pos[states != WALL])  # the mobile cells, as in a step
        pillars = [b for b in scene.bodies if b.kind == "pillar"]
        close = nearest_wall(pillars, pts, scene.box)[0] < 2.0  # centres 1-2a from a face
        base = flow.wallflow
        scale = float(np.abs(base.velocity_base(pts) + np.asarray(scene.flow)).max())

        def run(ratio):
            wf = WallFlow(mesh, green, q, base.point_sum, local_ratio=ratio)
            nused = np.zeros(len(pts), np.int64)
            args_ = wf._local_args(pts, f0, np.zeros((len(pts), 3)), nused,
                                   np.full(len(pts), -1, np.int64))
            _local_velocity(*args_, 1, *_NO_ROWS)  # counts only
            t, u = median_ms(lambda: wf.local_correction(pts, f0), args.reps)
            return u, t, nused

        ref, t_ref, _ = run(args.ref)
        print(machine_line("near_wall.py"))
        print(f"# paper scene, variant {args.variant}: {mesh.n_nodes} nodes, {mesh.n_elements} "
              f"elements; {len(pts)} cells; the solved background traction; max|u| at the cells "
              f"{scale:.3f} (v_inf included); reference: wall_local_ratio {args.ref:g} "
              f"({t_ref:.1f} ms)")
        print(f"{'ratio':>6} {'ms':>8} {'cells with local':>16} {'elements each':>13} "
              f"{'max err':>9} {'median err':>10} {'median 1-2a':>11}   (errors of max|u|; the last over "
              f"the {int(close.sum())} cells 1-2a from a face)")
        for r in ratios:
            u, t, nused = run(r)
            d = np.sqrt(((u - ref) ** 2).sum(axis=1)) / scale
            has = nused > 0
            print(f"{r:6g} {t:8.1f} {has.mean():16.2f} {nused[has].mean() if has.any() else 0:13.1f} "
                  f"{d.max():9.2e} {np.median(d):10.2e} {np.median(d[close]) if close.any() else 0:11.2e}",
                  flush=True)
    finally:
        solver.destroy()


if __name__ == "__main__":
    main()

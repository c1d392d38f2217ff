"""One coupled flow evaluation at many cells, split by part and by the Ewald sums' own phases.

Usage: .venv/bin/python benchmarks/flow_eval_split.py [--variant full|coarse] [--cells 1000,4000]
                                                      [--bonded 0.3] [--repeat 3]
                                                      [--min-gap 2] [--move 0.3]

Scene and cells as benchmarks/dynamics_step.py (its place_cells, rng seed 7); the force
carriers are the bonded and wall cells, with random forces. Per cell count: the last of
--repeat calls of CoupledFlow.velocity, with flow.timers (wall solve, cells -> nodes, local
correction, far part, blob, cell-cell) and the split of the far part (base grid, response
sum: real space, spreading, FFT, gather; the base grid: real space, gather). --min-gap as in
dynamics_step.py; --move A moves the free cells by A (a, Gaussian per axis) before each call,
so the near-wall memo rebuilds the rows of those that left their cubes. Issue 19's per-step question: what is left beside
the LU solve at 4 000 cells. Whole numbers of one process on whatever else runs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="full", choices=["full", "coarse"])
    ap.add_argument("--cells", default="1000,4000")
    ap.add_argument("--bonded", type=float, default=0.3)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--min-gap", type=float, default=0.0)
    ap.add_argument("--move", type=float, default=0.0)
    args = ap.parse_args()

    from dynamics_step import paper_scene, place_cells
    from pbem.bem.petsc import init_petsc
    from pbem.cells import model as C
    from pbem.cells.flow import build_flow

    init_petsc([])
    scene = paper_scene(args.variant, f"flow_eval_{args.variant}")
    t0 = time.perf_counter()
    solver, flow = build_flow(scene, progress=lambda m: None)
    print(f"# flow_eval_split.py {time.strftime('%Y-%m-%d %H:%M')}: paper scene {args.variant}, "
          f"{solver.mesh.n_nodes} nodes, set-up {time.perf_counter() - t0:.0f} s")
    wf = flow.wallflow
    rng = np.random.default_rng(7)
    for n in [int(v) for v in args.cells.split(",")]:
        pos, st = place_cells(scene, n, args.bonded, rng, args.min_gap)
        car = st != C.FREE
        src, F = pos[car], rng.standard_normal((int(car.sum()), 3))
        where = np.where(car, np.cumsum(car) - 1, -1)
        for _ in range(args.repeat):
            if args.move > 0:
                pos = pos + args.move * rng.standard_normal(pos.shape) * (~car)[:, None]
            flow.timers.clear()
            ta = time.perf_counter()
            flow.velocity(pos, src, F, self_index=where, keys=np.arange(len(pos)))
            total = time.perf_counter() - ta
        ms = lambda d: {k: round(v * 1e3, 1) for k, v in d.items() if isinstance(v, float)}  # noqa: E731
        print(f"targets {len(pos)}, carriers {len(src)}: {total * 1e3:.0f} ms", ms(flow.timers))
        print("  far part:", {k: ms(wf.last)[k] for k in ("base_s", "response_s") if k in wf.last},
              "response sum:", ms(getattr(wf.last_response_sum, "last_timings", {})),
              "base grid:", ms(getattr(wf.base_sum, "last_timings", {})))
    solver.destroy()


if __name__ == "__main__":
    main()

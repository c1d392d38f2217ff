"""The walls' response traction's far field at the cells (the response sum): its choice, time and error.

Usage: .venv/bin/python benchmarks/response_sum.py [--variant full|coarse] [--cells 100,1000,4000]
                                                  [--reps 7] [--ref-tol 1e-7]

Each stage a step evaluates the far field of the walls' response traction f_c at the cells: the
far-rule wall sources W f_c summed by spectral Ewald at quadrature.response_sum_tol. At the
cells of benchmarks/dynamics_step.py (place_cells, rng seed 7, 2a apart) and for a random f_c
(the sum is linear, so its relative error does not depend on f_c's shape), three ways are timed
(median of --reps calls after a warm-up, numba at its threads), each spreading, transforming and
evaluating at the cells, as a stage does:
- "one sum": a single sum chosen by the cost model for 1 000 targets, spreading the M far-rule
  sources (the code before 2026-12-25);
- "per class, sources": the sum the cost model chooses for this many cells (PointSums: one per
  power-of-two size class), spreading the sources;
- "per class, node map": the same sum spreading f_c through its node map S W (prepare_linear,
  what a step does now).
The error of each is max|u - u_ref| / max|u_ref| against a sum at --ref-tol.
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
    ap.add_argument("--cells", default="100,1000,4000")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--ref-tol", type=float, default=1e-7)
    args = ap.parse_args()
    try:
        cells = [int(v) for v in args.cells.split(",")]
        if min(cells) < 1:
            raise ValueError
    except ValueError:
        print(f"response_sum.py: --cells must be positive integers separated by commas, got "
              f"{args.cells!r}", file=sys.stderr)
        sys.exit(2)
    if not 0 < args.ref_tol < 1e-4 or args.reps < 1:
        print("response_sum.py: --ref-tol must be in (0, 1e-4) and --reps >= 1", file=sys.stderr)
        sys.exit(2)

    from _timing import machine_line, median_ms
    from dynamics_step import paper_scene, place_cells
    from pbem.bem.petsc import init_petsc
    from pbem.bem.spectral import EwaldMeshSum
    from pbem.cells.flow import build_flow

    init_petsc([])
    scene = paper_scene(args.variant, "rs")
    solver, flow = build_flow(scene, progress=lambda m: None)
    try:
        wf = flow.wallflow
        src, W, box = wf._src, wf._W, solver.green.box
        tol = solver.quad.response_sum_tol
        print(machine_line("response_sum.py"))
        print(f"# paper scene, variant {args.variant}: {solver.mesh.n_nodes} nodes, {len(src)} far-rule "
              f"sources; response_sum_tol {tol:g}; errors against tol {args.ref_tol:g}; ms per "
              f"stage (median of {args.reps})")
        one = EwaldMeshSum(box, tol, n_src_hint=len(src), n_tgt_hint=1000,
                           window=solver.quad.ewald_window)

        print(f"{'cells':>6} | {'xi':>6} {'grid':>15} {'ms':>6} {'error':>8} | {'xi':>6} {'grid':>15} "
              f"{'ms':>6} {'error':>8} | {'ms':>6} {'error':>8} {'map nnz':>8} {'build s':>7}")
        print(f"{'':>6} | {'one sum (hint 1000), sources':^39} | {'per class, sources':^39} | "
              f"{'per class, node map':^32}")
        rng = np.random.default_rng(7)
        for n in cells:
            pos = place_cells(scene, n, 0.2, np.random.default_rng(7), 2.0)[0]
            fc = rng.standard_normal((solver.mesh.n_nodes, 3))
            F = W @ fc
            ref = EwaldMeshSum(box, args.ref_tol, n_src_hint=len(src), n_tgt_hint=len(pos),
                               window=solver.quad.ewald_window).evaluate(src, F, pos)
            sc = float(np.abs(ref).max())
            cls = wf.response_sum(len(src), len(pos))
            t0 = time.perf_counter()
            nm = cls.node_map(src, W)
            t_map = time.perf_counter() - t0
            row = []
            for ps, lin in ((one, False), (cls, False), (cls, True)):
                f = ((lambda ps=ps: ps.prepare_linear(src, W, fc).evaluate(pos)) if lin
                     else (lambda ps=ps: ps.prepare(src, F).evaluate(pos)))
                t, u = median_ms(f, args.reps)
                row.append((ps.params, t, float(np.abs(u - ref).max()) / sc))
            (p1, t1, e1), (p2, t2, e2), (_, t3, e3) = row
            print(f"{len(pos):6d} | {p1.xi:6.3f} {str(p1.grid):>15} {t1:6.1f} {e1:8.1e} | {p2.xi:6.3f} "
                  f"{str(p2.grid):>15} {t2:6.1f} {e2:8.1e} | {t3:6.1f} {e3:8.1e} "
                  f"{len(nm.data) / 1e6:7.2f}M {t_map:7.2f}", flush=True)
    finally:
        solver.destroy()


if __name__ == "__main__":
    main()

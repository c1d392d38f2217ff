"""The Ewald sums' real-space part at the paper's cells, this tree against another commit's.

Usage: .venv/bin/python benchmarks/real_space.py [--base ../prev] [--variant full,coarse]
                                                 [--cells 4000] [--reps 15]

The three sums of a coupled step (cells.flow.build_flow): the walls' response traction at the
cells (wall far-rule sources, quadrature.response_sum_tol), the base flow's prepared grid
(quadrature.wall_sum_tol, fixed sources) and the cells' Stokeslets at the cells (the cell sum
tolerance), with the cells of benchmarks/dynamics_step.py (place_cells, rng seed 7, 2a apart).
--base: a worktree of another commit (`git worktree add ../prev HEAD~1`); its
pbem/bem/spectral.py is loaded beside this tree's, both sums get the same points and forces,
and their evaluate() calls alternate --reps times after one warm-up each. Printed: the median of each one's
last_timings["real_s"], their ratio and the largest difference of the whole sums (of max|u|).
Whole numbers of one process on whatever else runs; no LU factorisation is needed.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _other_spectral(base: Path):
    """Return the module pbem/bem/spectral.py of the tree at base (with this tree's other modules)."""
    path = base / "pbem" / "bem" / "spectral.py"
    if not path.is_file():
        print(f"real_space.py: --base: no {path}", file=sys.stderr)
        sys.exit(2)
    spec = importlib.util.spec_from_file_location("base_spectral", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["base_spectral"] = mod
    spec.loader.exec_module(mod)
    return mod


def _time(sums, src, F, tgt, fixed: bool, reps: int):
    """Return (u of the last call, median real-space ms) per sum, calls alternating."""
    preps = [s.prepare(src, F) if fixed else None for s in sums]
    times = [[] for _ in sums]
    out = [None] * len(sums)
    for k, s in enumerate(sums):                   # warm-up: kernels loaded, source plans made
        s.evaluate_prepared(preps[k], tgt) if fixed else s.evaluate(src, F, tgt)
    for _ in range(reps):
        for k, s in enumerate(sums):
            out[k] = s.evaluate_prepared(preps[k], tgt) if fixed else s.evaluate(src, F, tgt)
            times[k].append(s.last_timings["real_s"])
    return out, [1e3 * float(np.median(t)) for t in times]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default=None, help="a worktree of the commit to compare against")
    ap.add_argument("--variant", default="full,coarse")
    ap.add_argument("--cells", type=int, default=4000)
    ap.add_argument("--reps", type=int, default=15)
    args = ap.parse_args()

    from dynamics_step import step_sum_cases
    from pbem.bem import spectral

    other = _other_spectral(Path(args.base).resolve()) if args.base else None
    print(f"# real_space.py {time.strftime('%Y-%m-%d %H:%M')}: {args.cells} cells, median of "
          f"{args.reps} alternating calls; this tree" + (f" against {args.base}" if other else ""))
    rng = np.random.default_rng(7)
    for variant in args.variant.split(","):
        box, pos, cases = step_sum_cases(variant, args.cells, f"real_space_{variant}")
        for name, s_pts, tol, fixed, n_tgt in cases:
            F = rng.standard_normal(s_pts.shape)
            mods = [spectral] + ([other] if other else [])
            sums = [m.EwaldMeshSum(box, tol, n_src_hint=len(s_pts), n_tgt_hint=n_tgt, fixed_sources=fixed)
                    for m in mods]
            out, ms = _time(sums, s_pts, F, pos, fixed, args.reps)
            p = sums[0].params
            line = (f"{variant} mesh, {name}: {len(s_pts)} sources, tol {tol:g}, xi {p.xi:.3f}, rc {p.rc:.2f}: "
                    f"real space {ms[0]:.1f} ms")
            if other:
                d = float(np.abs(out[0] - out[1]).max() / np.abs(out[1]).max())
                line += f", base {ms[1]:.1f} ms: {ms[1] / ms[0]:.2f}x; sums differ by {d:.1e} of max|u|"
            print(line, flush=True)


if __name__ == "__main__":
    main()

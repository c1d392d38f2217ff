"""The spectral Ewald sums of a coupled step with the Gaussian and the ES window: time and error of each.

Usage: .venv/bin/python benchmarks/window.py [--variant full,coarse] [--cells 4000] [--reps 11]

The three sums of a coupled step (cells.flow.build_flow), as in benchmarks/real_space.py: the
walls' response traction at the cells (wall far-rule sources, quadrature.response_sum_tol),
the base flow's prepared grid (quadrature.wall_sum_tol, fixed sources) and the cells'
Stokeslets at the cells (the cell sum tolerance), at the cells of benchmarks/dynamics_step.py
(place_cells, rng seed 7, 2a apart), random forces. For each window (ewald.WINDOWS) the cost
model picks its own xi, grid and support; both sums get the same points and forces and their
calls alternate --reps times after one warm-up each. Printed per sum and window: xi, rc, grid,
P, the medians of last_timings (real space, spreading, FFTs, gather, total; the prepared sum's
one-off spreading and FFTs apart) and the error max|u - u_ref| / max|u_ref| against the
Gaussian window's sum at tol / 1000 (both windows' errors against one reference).
Whole numbers of one process on whatever else runs; no LU factorisation is needed.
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

KEYS = ("real_s", "spread_s", "fft_s", "gather_s", "total_s")


def _run(sums, src, F, tgt, fixed: bool, reps: int):
    """Return (u of the last call, median last_timings, prepare s) per sum, calls alternating."""
    preps, setup = [], []
    for s in sums:
        t0 = time.perf_counter()
        preps.append(s.prepare(src, F) if fixed else None)
        setup.append(time.perf_counter() - t0)
    for k, s in enumerate(sums):                   # warm-up: kernels loaded, source plans made
        s.evaluate_prepared(preps[k], tgt) if fixed else s.evaluate(src, F, tgt)
    times = [[] for _ in sums]
    out = [None] * len(sums)
    for _ in range(reps):
        for k, s in enumerate(sums):
            out[k] = s.evaluate_prepared(preps[k], tgt) if fixed else s.evaluate(src, F, tgt)
            times[k].append(dict(s.last_timings))
    med = [{key: 1e3 * float(np.median([t[key] for t in ts])) for key in KEYS} for ts in times]
    return out, med, setup


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="full,coarse")
    ap.add_argument("--cells", type=int, default=4000)
    ap.add_argument("--reps", type=int, default=11)
    args = ap.parse_args()

    from dynamics_step import step_sum_cases
    from pbem.bem import ewald, spectral

    print(f"# window.py {time.strftime('%Y-%m-%d %H:%M')}: {args.cells} cells, median of {args.reps} "
          f"alternating calls per window, ms; error against the Gaussian sum at tol/1000")
    rng = np.random.default_rng(7)
    for variant in args.variant.split(","):
        box, pos, cases = step_sum_cases(variant, args.cells, f"window_{variant}")
        for name, s_pts, tol, fixed, n_tgt in cases:
            F = rng.standard_normal(s_pts.shape)
            ref = spectral.EwaldMeshSum(box, tol / 1000, n_src_hint=len(s_pts), n_tgt_hint=n_tgt,
                                        window="gaussian").evaluate(s_pts, F, pos)
            scale = float(np.abs(ref).max())
            sums = [spectral.EwaldMeshSum(box, tol, n_src_hint=len(s_pts), n_tgt_hint=n_tgt,
                                          fixed_sources=fixed, window=w) for w in ewald.WINDOWS]
            out, med, setup = _run(sums, s_pts, F, pos, fixed, args.reps)
            print(f"{variant} mesh, {name}: {len(s_pts)} sources, {len(pos)} targets, tol {tol:g}", flush=True)
            for w, s, u, m, st in zip(ewald.WINDOWS, sums, out, med, setup):
                p = s.params
                err = float(np.abs(u - ref).max()) / scale
                extra = f", prepare {1e3 * st:.0f}" if fixed else ""
                print(f"   {w:>8}: xi {p.xi:.3f} rc {p.rc:5.2f} grid {p.grid} P {p.support:2d}: "
                      + " ".join(f"{k[:-2]} {m[k]:6.1f}" for k in KEYS) + extra
                      + f"; error {err:.1e} ({err / tol:.2f} tol)", flush=True)
            t = [m["total_s"] for m in med]
            print(f"   gaussian / es total: {t[1] / t[0]:.2f}x", flush=True)


if __name__ == "__main__":
    main()

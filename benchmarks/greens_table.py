"""Measure the periodic remainder table on the paper box: parameters, build time, error, cost.

Run: .venv/bin/python benchmarks/greens_table.py [--tols 1e-3,1e-4,...] [--box 175,50,50]
Errors are max abs errors in units of g_scale(box) = 2/min(L): err_build is the table's own
200-point check, err_4000 an independent 4000-point check (half near the faces). Timings are
single-threaded (numba threads set to 1), best of 3; only their ratio (direct / table at
random points) is meaningful on a shared machine. ns/sort: the same points sorted by cell.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np
from numba import njit

from _timing import best_time
from pbem.bem.ewald import choose_ewald, g_scale
from pbem.bem.greens import RemainderTable, ewald_direct, remainder_direct, remainder_eval


@njit(cache=True)
def _eval_loop(vals, h, pts, out6):
    """Call remainder_eval at every row of pts (N,3), serially; return the sum of out6[0] (anti-DCE)."""
    acc = 0.0
    for p in range(pts.shape[0]):
        remainder_eval(vals, h, pts[p, 0], pts[p, 1], pts[p, 2], out6)
        acc += out6[0]
    return acc


def sample_points(upper: np.ndarray, n: int, rng) -> np.ndarray:
    """Return n points in |r_k| <= upper_k: half uniform, half with some coordinates in the outer 10%."""
    u = rng.uniform(0, 1, (n, 3))
    near = rng.uniform(0.9, 1.0, (n // 2, 3))
    u[: n // 2] = np.where(rng.uniform(size=(n // 2, 3)) < 0.5, near, u[: n // 2])
    return u * upper * rng.choice([-1.0, 1.0], size=(n, 3))




def calibrate(rng) -> None:
    """Print the interpolation constant K in err = K (h/d)^4 / d for fixed h on three box shapes."""
    print("\ncalibration of RemainderTable._H_CONST (max abs error = K (h/d)^4 / d):")
    print(f"{'box':>16} {'h/d':>7} {'err/gscale':>11} {'K':>6}")
    for box in ((175.0, 50.0, 50.0), (50.0, 50.0, 50.0), (30.0, 40.0, 50.0)):
        L = np.array(box)
        p = choose_ewald(box, 1e-6)
        ref = choose_ewald(box, 1e-12)
        for hd in (0.053, 0.027):
            table = RemainderTable(p, 1e-6, h=hd * float(np.min(L / 2 - 0.125 * L.min())), n_check=0)
            d = float(np.min(L - table.upper))
            r = sample_points(table.upper, 4000, rng)
            err = float(np.max(np.abs(table.eval(r) - remainder_direct(r, ref)))) / g_scale(L)
            K = err * g_scale(L) * d / (table.h[0] / d) ** 4
            print(f"{str(box):>16} {table.h[0] / d:7.3f} {err:11.2e} {K:6.2f}")


def main() -> None:
    """Print the table benchmark for each tolerance."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tols", default="1e-3,1e-4,1e-5,1e-6,1e-7")
    ap.add_argument("--box", default="175,50,50")
    ap.add_argument("--no-calibration", action="store_true")
    args = ap.parse_args()
    box = tuple(float(v) for v in args.box.split(","))
    tols = [float(v) for v in args.tols.split(",")]
    rng = np.random.default_rng(7)
    threads = numba.get_num_threads()
    numba.set_num_threads(1)

    # warm up the jit (compile or load from cache) outside the timings
    warm = RemainderTable(choose_ewald(box, 1e-3), 1e-3, n_check=10)
    _eval_loop(warm.vals, warm.h, np.zeros((4, 3)), np.empty(6))

    print(f"box {box}, g_scale = {g_scale(box):.4g}, numba threads 1 (of {threads})")
    print(f"{'tol':>7} {'xi':>8} {'rc':>7} {'kc':>7} {'grid':>15} {'MB':>6} {'build s':>8} "
          f"{'err_build':>9} {'err_4000':>9} {'ns/eval':>8} {'ns/sort':>8} {'us/direct':>9} {'ratio':>6}")
    n_eval = 200_000
    for tol in tols:
        p = choose_ewald(box, tol)
        table = RemainderTable(p, tol)
        r = sample_points(table.upper, 4000, rng)
        ref = remainder_direct(r, choose_ewald(box, max(1e-3 * tol, 1e-13)))
        err = float(np.max(np.abs(table.eval(r) - ref))) / g_scale(box)

        pts = sample_points(table.upper, n_eval, rng)
        out6 = np.empty(6)
        t_tab = best_time(lambda: _eval_loop(table.vals, table.h, pts, out6)) / n_eval
        # coherent access (points sorted by table cell, as a source sweep in assembly is)
        cell = np.floor(np.abs(pts) / table.h).astype(np.int64)
        srt = np.ascontiguousarray(pts[np.lexsort((cell[:, 2], cell[:, 1], cell[:, 0]))])
        t_srt = best_time(lambda: _eval_loop(table.vals, table.h, srt, out6)) / n_eval
        pd = pts[:2000]
        t_dir = best_time(lambda: ewald_direct(pd, p), repeat=2) / len(pd)
        grid = "x".join(str(v) for v in table.shape)
        print(f"{tol:7.0e} {p.xi:8.5f} {p.rc:7.1f} {p.kc:7.4f} {grid:>15} {table.vals.nbytes / 2**20:6.0f} "
              f"{table.build_time:8.2f} {table.max_error_estimate:9.2e} {err:9.2e} "
              f"{t_tab * 1e9:8.1f} {t_srt * 1e9:8.1f} {t_dir * 1e6:9.2f} {t_dir / t_tab:6.0f}")
        del table
    if not args.no_calibration:
        calibrate(rng)
    numba.set_num_threads(threads)


if __name__ == "__main__":
    main()

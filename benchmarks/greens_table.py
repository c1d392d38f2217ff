"""Measure the periodic remainder table on the paper box: parameters, build time, error, cost.

Run: .venv/bin/python benchmarks/greens_table.py [--tols 1e-3,1e-4,...] [--box 175,50,50]
[--interp auto,6,8] [--orders 4,6,8] [--no-calibration]. One row per tolerance and --interp
entry: auto is the table RemainderTable chooses (its interpolation: tricubic, lagrange6,
lagrange8 or direct), 4/6/8/0 force that stencil order (0: the direct sum); --orders lists
the stencil orders whose constant K (err = K (h/d)^p / d) the calibration measures.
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
from pbem.bem.greens import (RemainderTable, TableTooLarge, ewald_direct, remainder_direct,
                              remainder_eval)


@njit(cache=True)
def _eval_loop(vals, h, pts, out6):  # vals, h: RemainderTable.kernel_arrays()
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




# h/d of the calibration per stencil order (at most 1/p, the cap of the rule): errors ~1e-5 to ~1e-10
_CAL_HD = {4: (0.053, 0.027), 6: (0.12, 0.06, 0.03), 8: (0.12, 0.06)}
_CAL_BOXES = ((175.0, 50.0, 50.0), (50.0, 50.0, 50.0), (30.0, 40.0, 50.0), (17.5, 5.0, 5.0))


def calibrate(rng, orders) -> None:
    """Print the interpolation constant K in err = K (h/d)^p / d for fixed h, per stencil order p and box."""
    print("\ncalibration of RemainderTable._H_CONST (p = 4) and _H_CONST_HIGH (p = 6, 8): "
          "max abs error = K (h/d)^p / d:")
    print(f"{'box':>20} {'p':>2} {'h/d':>7} {'err/gscale':>11} {'K':>6}")
    for box in _CAL_BOXES:
        L = np.array(box)
        p = choose_ewald(box, 1e-6)
        ref = choose_ewald(box, 1e-12)
        r = None
        for order in orders:
            for hd in _CAL_HD[order]:
                table = RemainderTable(p, 1e-6, h=hd * float(np.min(L / 2 - 0.125 * L.min())),
                                       n_check=0, order=order)
                d = float(np.min(L - table.upper))
                if r is None:
                    r = sample_points(table.upper, 4000, rng)
                    R = remainder_direct(r, ref)
                err = float(np.max(np.abs(table.eval(r) - R))) / g_scale(L)
                K = err * g_scale(L) * d / (table.h[0] / d) ** order
                print(f"{str(box):>20} {order:2d} {table.h[0] / d:7.3f} {err:11.2e} {K:6.2f}")
                del table


def main() -> None:
    """Print the table benchmark for each tolerance."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tols", default="1e-3,1e-4,1e-5,1e-6,1e-7")
    ap.add_argument("--box", default="175,50,50")
    ap.add_argument("--interp", default="auto", help="auto and/or forced orders 4,6,8,0 per row")
    ap.add_argument("--orders", default="4,6,8", help="stencil orders to calibrate")
    ap.add_argument("--no-calibration", action="store_true")
    args = ap.parse_args()
    box = tuple(float(v) for v in args.box.split(","))
    tols = [float(v) for v in args.tols.split(",")]
    rng = np.random.default_rng(7)
    threads = numba.get_num_threads()
    numba.set_num_threads(1)

    # warm up the jit (compile or load from cache) outside the timings
    warm = RemainderTable(choose_ewald(box, 1e-3), 1e-3, n_check=10)
    _eval_loop(*warm.kernel_arrays(), np.zeros((4, 3)), np.empty(6))

    print(f"box {box}, g_scale = {g_scale(box):.4g}, numba threads 1 (of {threads})")
    print(f"{'tol':>7} {'xi':>8} {'rc':>7} {'kc':>7} {'interp.':>9} {'grid':>15} {'MB':>6} {'build s':>8} "
          f"{'err_build':>9} {'err_4000':>9} {'ns/eval':>8} {'ns/sort':>8} {'us/direct':>9} {'ratio':>6}")
    n_eval = 200_000
    rows = [(tol, None if v == "auto" else int(v)) for tol in tols for v in args.interp.split(",")]
    for tol, order in rows:
        p = choose_ewald(box, tol)
        try:
            table = RemainderTable(p, tol, order=order)
        except TableTooLarge as e:
            print(f"{tol:7.0e} order {order}: {e}")
            continue
        r = sample_points(table.upper, 4000, rng)
        ref = remainder_direct(r, choose_ewald(box, max(1e-3 * tol, 1e-13)))
        err = float(np.max(np.abs(table.eval(r) - ref))) / g_scale(box)

        pts = sample_points(table.upper, n_eval, rng)
        out6 = np.empty(6)
        kv, kh = table.kernel_arrays()
        n_t = n_eval if table.order else 2000      # the direct sum is ~1000x slower
        t_tab = best_time(lambda: _eval_loop(kv, kh, pts[:n_t], out6)) / n_t
        # coherent access (points sorted by table cell, as a source sweep in assembly is)
        cell = np.floor(np.abs(pts[:n_t]) / (table.h if table.order else 1.0)).astype(np.int64)
        srt = np.ascontiguousarray(pts[:n_t][np.lexsort((cell[:, 2], cell[:, 1], cell[:, 0]))])
        t_srt = best_time(lambda: _eval_loop(kv, kh, srt, out6)) / n_t
        pd = pts[:2000]
        t_dir = best_time(lambda: ewald_direct(pd, p), repeat=2) / len(pd)
        info = table.summary()
        grid = "x".join(str(v) for v in table.shape) if table.order else "-"
        print(f"{tol:7.0e} {p.xi:8.5f} {p.rc:7.1f} {p.kc:7.4f} {info['interpolation']:>9} {grid:>15} "
              f"{info['bytes'] / 2**20:6.0f} "
              f"{table.build_time:8.2f} {table.max_error_estimate:9.2e} {err:9.2e} "
              f"{t_tab * 1e9:8.1f} {t_srt * 1e9:8.1f} {t_dir * 1e6:9.2f} {t_dir / t_tab:6.0f}")
        del table
    if not args.no_calibration:
        calibrate(rng, [int(v) for v in args.orders.split(",")])
    numba.set_num_threads(threads)


if __name__ == "__main__":
    main()

"""Time and check the periodic point-force sums of pbem.bem.pointsums against direct Beenakker sums.

Run: .venv/bin/python benchmarks/cell_sums.py [--quick] [--calibrate]

u_p = sum_m J^E(t_p - s_m) F_m (no 1/8pi). Errors are max_p |u - u_ref| / max_p |u_ref| with
u_ref from greens.ewald_direct at choose_ewald(box, 1e-12) (R(0) from remainder_direct for
self pairs), the contract of pointsums (tol). Times are wall times, best of several calls,
after a warm-up call (numba compilation / cache load excluded); set-up is reported apart.
The machine is a shared 2-core VM: absolute times are noisy, ratios within one run are not.

 (i)   800 cells uniform in a 20^3 box, targets = sources, tol 1e-7: EwaldMeshSum, DirectSum
       and the direct Beenakker double loop (greens.ewald_direct over all 640 000 pairs at
       choose_ewald(box, 1e-7)) as the baseline. External reference: PyStokes 2.3.2 (compiled
       Beenakker Ewald) takes 3.2 s for this case at ~1e-7 on this machine class; the target
       is <= 0.32 s.
 (ii)  N = 100 .. 4000 cells in the paper box 175 x 50 x 50, targets = sources, tol 1e-4 and
       1e-6: both methods, scaling exponents, crossover (-> pointsums.CROSSOVER_PAIRS).
 (iii) walls + cells: 35 000 wall quadrature points on the paper's six pillars + 1000 cells
       as sources, 1000 cells + 6000 wall nodes as targets, tol 1e-5.
 (iv)  accuracy sweep of EwaldMeshSum, tol 1e-3 .. 1e-9, random configurations.
 --calibrate: the window-error constant and the cost model constants of pointsums.
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from datetime import datetime, timezone

import numba
import numpy as np

from _timing import best_time
from pbem.bem import ewald, greens
from pbem.bem import pointsums as ps
from pbem.presets import PAPER_BOX, paper_bodies

CUBE = (20.0, 20.0, 20.0)




def reference(src, F, tgt, box, self_index=None, tol: float = 1e-12, chunk: int = 200_000):
    """Return u_ref (P,3) by greens.ewald_direct over all pairs (R(0) for self pairs) and its time (s)."""
    t0 = time.perf_counter()
    p = ewald.choose_ewald(box, tol)
    out = np.zeros((len(tgt), 3))
    rows = max(1, chunk // max(len(src), 1))
    for i0 in range(0, len(tgt), rows):
        t = tgt[i0:i0 + rows]
        r = (t[:, None, :] - src[None, :, :]).reshape(-1, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            J = greens.ewald_direct(r, p).reshape(len(t), len(src), 3, 3)
        if self_index is not None:
            R0 = greens.remainder_direct(np.zeros(3), p)
            for q in range(len(t)):
                if self_index[i0 + q] >= 0:
                    J[q, self_index[i0 + q]] = R0
        out[i0:i0 + rows] = np.einsum("pmij,mj->pi", J, F)
    return out, time.perf_counter() - t0


def rel_err(u, ref) -> float:
    """Return max_p |u - ref| / max_p |ref| (componentwise max norm)."""
    return float(np.max(np.abs(u - ref)) / np.max(np.abs(ref)))


def uniform(box, n, rng):
    """Return n points uniform in [0, L) (n,3)."""
    return rng.uniform(0, 1, (n, 3)) * np.asarray(box)


def warm_up(box) -> None:
    """Compile or load every kernel once (both classes, with and without self pairs)."""
    rng = np.random.default_rng(0)
    x = uniform(box, 20, rng)
    f = rng.normal(size=(20, 3))
    e = ps.EwaldMeshSum(box, 1e-3)
    e.evaluate(x, f, x, np.arange(20))
    e.evaluate(x, f, x)
    d = ps.DirectSum(greens.make_green(box, 1e-3))
    d.evaluate(x, f, x, np.arange(20))
    ps.DirectSum(greens.FreeSpace()).evaluate(x, f, x)


# --------------------------------------------------------------------------------------
def part_i(rng, quick: bool) -> None:
    """Print case (i): 800 cells in 20^3 at tol 1e-7."""
    n, tol = (400 if quick else 800), 1e-7
    print(f"\n(i) {n} cells uniform in {CUBE}, targets = sources (self pairs R(0)), tol {tol:g}")
    x = uniform(CUBE, n, rng)
    F = rng.normal(size=(n, 3))
    si = np.arange(n)
    ref, t_ref = reference(x, F, x, CUBE, si)
    base, t_base = reference(x, F, x, CUBE, si, tol=tol)
    t0 = time.perf_counter()
    mesh = ps.EwaldMeshSum(CUBE, tol, n_src_hint=n, n_tgt_hint=n)
    t_mesh_setup = time.perf_counter() - t0
    u_mesh = mesh.evaluate(x, F, x, si)
    t_mesh = best_time(lambda: mesh.evaluate(x, F, x, si), 5)
    t0 = time.perf_counter()
    green = greens.make_green(CUBE, tol)
    t_dir_setup = time.perf_counter() - t0
    direct = ps.DirectSum(green)
    u_dir = direct.evaluate(x, F, x, si)
    t_dir = best_time(lambda: direct.evaluate(x, F, x, si), 3)
    p = mesh.params
    print(f"    mesh parameters: xi {p.xi:.4f}, rc {p.rc:.2f}, kc {p.kc:.3f}, grid {p.grid}, "
          f"oversampling {p.oversampling}, {p.window} window, support P {p.support}, "
          + (f"beta {p.beta:.1f}" if p.window == "es" else f"m {p.m:.2f}"))
    print(f"{'method':>44} {'setup s':>8} {'eval s':>8} {'error':>9} {'baseline/eval':>13}")
    rows = [("EwaldMeshSum", t_mesh_setup, t_mesh, rel_err(u_mesh, ref)),
            ("DirectSum (tabulated R, table tol 1e-7)", t_dir_setup, t_dir, rel_err(u_dir, ref)),
            ("direct Beenakker double loop, tol 1e-7", 0.0, t_base, rel_err(base, ref)),
            ("direct Beenakker double loop, tol 1e-12", 0.0, t_ref, 0.0)]
    for name, ts, te, err in rows:
        print(f"{name:>44} {ts:8.3f} {te:8.4f} {err:9.2e} {t_base / te:13.1f}")
    print(f"    PyStokes 2.3.2 (quoted, not run here): 3.2 s; target <= 0.32 s. EwaldMeshSum "
          f"{t_mesh:.4f} s = {3.2 / t_mesh:.0f}x below the quoted PyStokes time, "
          f"{t_base / t_mesh:.0f}x below the same-run direct loop")
    print(f"    EwaldMeshSum breakdown (s): " +
          ", ".join(f"{k[:-2]} {v:.4f}" for k, v in mesh.last_timings.items()))


def part_ii(rng, quick: bool) -> list:
    """Print case (ii): scaling in the paper box; return rows (tol, N, t_mesh, t_direct)."""
    sizes = (100, 250, 500, 1000) if quick else (100, 250, 500, 1000, 2000, 4000)
    box = PAPER_BOX
    print(f"\n(ii) N cells uniform in {box}, targets = sources (self pairs), times in s "
          "(eval best of 3, setup apart)")
    print(f"{'tol':>6} {'N':>5} {'mesh setup':>10} {'mesh eval':>10} {'direct eval':>11} "
          f"{'dir/mesh':>8} {'loop 1e-x':>10} {'err mesh':>9} {'err direct':>10}  mesh (xi, rc, grid, P)")
    rows = []
    for tol in (1e-4, 1e-6):
        t0 = time.perf_counter()
        green = greens.make_green(box, tol)
        t_green = time.perf_counter() - t0
        direct = ps.DirectSum(green)
        for n in sizes:
            x = uniform(box, n, rng)
            F = rng.normal(size=(n, 3))
            si = np.arange(n)
            t0 = time.perf_counter()
            mesh = ps.EwaldMeshSum(box, tol, n_src_hint=n, n_tgt_hint=n)
            t_setup = time.perf_counter() - t0
            u_mesh = mesh.evaluate(x, F, x, si)
            t_mesh = best_time(lambda: mesh.evaluate(x, F, x, si))
            u_dir = direct.evaluate(x, F, x, si)
            t_dir = best_time(lambda: direct.evaluate(x, F, x, si), 3 if n <= 1000 else 1)
            if n <= 250:
                ref, _ = reference(x, F, x, box, si)
                base_t = reference(x, F, x, box, si, tol=tol)[1]
                e_mesh, e_dir = rel_err(u_mesh, ref), rel_err(u_dir, ref)
                loop = f"{base_t:10.3f}"
            else:
                e_mesh, e_dir = rel_err(u_mesh, u_dir), float("nan")   # vs DirectSum
                loop = f"{'':>10}"
            p = mesh.params
            print(f"{tol:6.0e} {n:5d} {t_setup:10.3f} {t_mesh:10.4f} {t_dir:11.4f} {t_dir / t_mesh:8.2f} "
                  f"{loop} {e_mesh:9.2e} {e_dir:10.2e}  ({p.xi:.3f}, {p.rc:.1f}, {p.grid}, {p.support})")
            rows.append((tol, n, t_mesh, t_dir))
        print(f"       (DirectSum set-up = remainder table build {t_green:.2f} s, shape {green.table.shape}; "
              "err for N > 250 is mesh vs DirectSum; 'loop' = ewald_direct at tol over all N^2 pairs)")
    print("\n    scaling exponents (polyfit of log time on log N, N >= 500):")
    for tol in (1e-4, 1e-6):
        r = np.array([(n, tm, td) for t, n, tm, td in rows if t == tol and n >= 500])
        if len(r) >= 2:
            em = np.polyfit(np.log(r[:, 0]), np.log(r[:, 1]), 1)[0]
            ed = np.polyfit(np.log(r[:, 0]), np.log(r[:, 2]), 1)[0]
            print(f"    tol {tol:.0e}: EwaldMeshSum {em:.2f}, DirectSum {ed:.2f} (direct double loop: 2 by construction)")
        cross = [(n, tm, td) for t, n, tm, td in rows if t == tol]
        for (n0, m0, d0), (n1, m1, d1) in zip(cross, cross[1:]):
            if d0 <= m0 and d1 > m1:       # log-log interpolation of the ratio
                f = math.log(m0 / d0) / (math.log(m0 / d0) - math.log(m1 / d1))
                nc = math.exp(math.log(n0) + f * (math.log(n1) - math.log(n0)))
                print(f"    tol {tol:.0e}: crossover N ~ {nc:.0f} ({nc * nc:.2e} pairs)")
    return rows


def pillar_points(n, rng) -> np.ndarray:
    """Return n points uniform on the side faces of the paper's six square pillars (n,3)."""
    bodies = paper_bodies("staggered")
    L = np.asarray(PAPER_BOX)
    pts = np.empty((n, 3))
    b = rng.integers(len(bodies), size=n)
    face = rng.integers(4, size=n)
    s = rng.uniform(-0.5, 0.5, n)
    for i in range(n):
        c = bodies[b[i]]["center"]
        h = bodies[b[i]]["side"] / 2
        off = [(h, 2 * h * s[i]), (-h, 2 * h * s[i]), (2 * h * s[i], h), (2 * h * s[i], -h)][face[i]]
        pts[i, 0] = c[0] + off[0]
        pts[i, 1] = c[1] + off[1]
    pts[:, 2] = rng.uniform(0, L[2], n)
    return pts


def fluid_points(n, rng) -> np.ndarray:
    """Return n points uniform in the paper box outside the pillars (more than 1a from them)."""
    bodies = paper_bodies("staggered")
    L = np.asarray(PAPER_BOX)
    out = []
    while len(out) < n:
        x = uniform(L, 4 * n, rng)
        ok = np.ones(len(x), bool)
        for b in bodies:
            d = np.abs(x[:, :2] - np.array(b["center"]))
            d[:, 1] = np.minimum(d[:, 1], L[1] - d[:, 1])
            ok &= ~np.all(d < b["side"] / 2 + 1.0, axis=1)
        out.extend(x[ok][: n - len(out)])
    return np.array(out)


def part_iii(rng, quick: bool) -> None:
    """Print case (iii): walls + cells in the paper box at tol 1e-5."""
    n_q, n_c, n_w, tol = (35_000, 1000, 6000, 1e-5) if not quick else (8000, 300, 1500, 1e-5)
    box = PAPER_BOX
    print(f"\n(iii) {n_q} wall quadrature points (pillar faces) + {n_c} cells as sources, "
          f"{n_c} cells + {n_w} wall nodes as targets, tol {tol:g}")
    quad = pillar_points(n_q, rng)
    cells = fluid_points(n_c, rng)
    nodes = pillar_points(n_w, rng)
    src = np.vstack([quad, cells])
    F = np.vstack([rng.normal(size=(n_q, 3)) * 0.1 + [0.05, 0, 0], rng.normal(size=(n_c, 3))])
    tgt = np.vstack([cells, nodes])
    si = np.concatenate([n_q + np.arange(n_c), np.full(n_w, -1)])
    t0 = time.perf_counter()
    mesh = ps.EwaldMeshSum(box, tol, n_src_hint=len(src), n_tgt_hint=len(tgt))
    t_setup = time.perf_counter() - t0
    u = mesh.evaluate(src, F, tgt, si)
    t_mesh = best_time(lambda: mesh.evaluate(src, F, tgt, si))
    tm = dict(mesh.last_timings)
    tight = ps.EwaldMeshSum(box, 1e-10, n_src_hint=len(src), n_tgt_hint=len(tgt))
    u_tight = tight.evaluate(src, F, tgt, si)
    sub = rng.choice(len(tgt), 12, replace=False)
    ref_sub, t_ref = reference(src, F, tgt[sub], box, si[sub])
    green = greens.make_green(box, tol)
    direct = ps.DirectSum(green)
    k = len(tgt) // 10
    u_dir = direct.evaluate(src, F, tgt[:k], si[:k])
    t_dir = best_time(lambda: direct.evaluate(src, F, tgt[:k], si[:k]), 1) * len(tgt) / k
    p = mesh.params
    print(f"    mesh parameters: xi {p.xi:.4f}, rc {p.rc:.2f}, kc {p.kc:.3f}, grid {p.grid}, "
          f"oversampling {p.oversampling}, support P {p.support}; setup {t_setup:.3f} s")
    print(f"    EwaldMeshSum eval {t_mesh:.3f} s (" + ", ".join(f"{k_[:-2]} {v:.3f}" for k_, v in tm.items()) + ")")
    print(f"    error vs EwaldMeshSum(tol 1e-10), all targets: {rel_err(u, u_tight):.2e}; "
          f"that reference vs ewald_direct(1e-12) at 12 targets: "
          f"{np.max(np.abs(u_tight[sub] - ref_sub)) / np.max(np.abs(u_tight)):.2e} (ewald_direct {t_ref:.1f} s)")
    print(f"    DirectSum (tol 1e-5 table) eval, first {k} targets x 10: {t_dir:.2f} s "
          f"= {t_dir / t_mesh:.0f}x the mesh; its error there {rel_err(u_dir, u_tight[:k]):.2e}")


def part_iv(rng, quick: bool) -> None:
    """Print the accuracy sweep: max-norm error / tol of EwaldMeshSum over random configurations."""
    print("\n(iv) accuracy sweep: max|u - u_ref| / (tol max|u_ref|) of EwaldMeshSum (must be <= 1)")
    tols = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9)
    print(f"{'box':>20} {'M':>4} {'P':>4} {'self':>5} " + " ".join(f"{t:8.0e}" for t in tols))
    worst = 0.0
    for box in (CUBE, PAPER_BOX):
        for m, n, self_pairs in ((40, 40, True), (300, 200, False), (300, 300, True)):
            if quick and m > 100:
                continue
            src = uniform(box, m, rng)
            F = rng.normal(size=(m, 3))
            tgt = src[:n].copy() if self_pairs else uniform(box, n, rng)
            si = np.arange(n) if self_pairs else None
            ref, _ = reference(src, F, tgt, box, si)
            vals = []
            for tol in tols:
                u = ps.EwaldMeshSum(box, tol, n_src_hint=m, n_tgt_hint=n).evaluate(src, F, tgt, si)
                vals.append(rel_err(u, ref) / tol)
            worst = max(worst, max(vals))
            print(f"{str(box):>20} {m:4d} {n:4d} {str(self_pairs):>5} " + " ".join(f"{v:8.2f}" for v in vals))
    print(f"    worst ratio {worst:.2f}")


# --------------------------------------------------------------------------------------
def calibrate_window(rng, window: str) -> None:
    """Print the window-error ratios behind the window's error prefactor ((P + 2) Gaussian, ewald._ES_PREFACTOR (P + 2) ES)."""
    pref = "(P + 2)" if window == "gaussian" else f"{ewald._ES_PREFACTOR:g} (P + 2)"
    print(f"\ncalibration 1 ({window} window): window error, measured max-norm error / (exp(-E) model without "
          f"prefactor), real and wave shares 1e-5 tol; the prefactor {pref} must bound these")
    print(f"{'box':>20} {'over':>5} {'tol':>6}  P:ratio ...")
    for box in (CUBE, PAPER_BOX):
        src = uniform(box, 200, rng)
        F = rng.normal(size=(200, 3))
        tgt = uniform(box, 150, rng)
        ref, _ = reference(src, F, tgt, box)
        for over in (1.0, 1.25, 1.5, 2.0):
            for tol in (1e-3, 1e-5, 1e-7, 1e-9):
                cells = []
                for P in range(4, 19, 2) if window == "gaussian" else range(3, 15):
                    e = ps.EwaldMeshSum(box, tol, support=P, over=over, parts=(1e-5, 1e-5, 0.2), window=window)
                    p = e.params
                    model = p.err_window / ((P + 2) if window == "gaussian" else ewald._ES_PREFACTOR * (P + 2))
                    if model > 3 * max(p.err_real, p.err_wave) and model < 1:
                        err = rel_err(e.evaluate(src, F, tgt), ref)
                        cells.append(f"{P}:{err / model:.1f}")
                print(f"{str(box):>20} {over:5.2f} {tol:6.0e}  " + " ".join(cells))


def calibrate(rng) -> None:
    """Print the window-error ratios of both windows and a fit of the cost constants."""
    calibrate_window(rng, "gaussian")
    calibrate_window(rng, "es")
    print("\ncalibration 2: measured / cost-model time per component (real, window = spread + gather, FFT);")
    print("    xi x 1 is the model's choice: its total should be within ~20% of the best total")
    print(f"{'box':>20} {'N':>5} {'tol':>6} {'xi x':>5} {'real':>6} {'window':>6} {'fft':>6} {'total s':>8} {'model s':>8}")
    for box in (PAPER_BOX, CUBE):
        for n in (2000, 8000):
            x = uniform(box, n, rng)
            F = rng.normal(size=(n, 3))
            for tol in (1e-4, 1e-7):
                xi0 = ps.EwaldMeshSum(box, tol, n_src_hint=n, n_tgt_hint=n).params.xi
                for xf in (0.7, 1.0, 1.6):
                    try:
                        e = ps.EwaldMeshSum(box, tol, xi=xi0 * xf, n_src_hint=n, n_tgt_hint=n)
                    except ValueError:
                        continue
                    e.evaluate(x, F, x)
                    ts = []
                    for _ in range(3):
                        e.evaluate(x, F, x)
                        ts.append(e.last_timings)
                    T = {k: min(t[k] for t in ts) for k in ts[0]}
                    p = e.params
                    model = ewald.cost_parts(box, p.rc, p.grid, p.support, n, n)
                    meas = (T["real_s"], T["spread_s"] + T["gather_s"], T["fft_s"])
                    print(f"{str(box):>20} {n:5d} {tol:6.0e} {xf:5.1f} " +
                          " ".join(f"{m / c:6.2f}" for m, c in zip(meas, model)) +
                          f" {T['total_s']:8.4f} {sum(model):8.4f}")


def main() -> None:
    """Run the benchmark parts and print their tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    ap.add_argument("--calibrate", action="store_true", help="also print the calibration tables")
    ap.add_argument("--calibrate-window", choices=ewald.WINDOWS,
                    help="print only this window's error calibration (calibration 1) and stop")
    args = ap.parse_args()
    rng = np.random.default_rng(20261213)
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
               platform.processor())
    print(f"# {datetime.now(timezone.utc):%Y-%m-%dT%H:%MZ} {platform.node() or 'vm'} "
          f"{numba.config.NUMBA_NUM_THREADS} cores, {cpu}")
    print(f"numba {numba.__version__}, threads {numba.get_num_threads()}, numpy {np.__version__}")
    if args.calibrate_window:
        calibrate_window(rng, args.calibrate_window)
        return
    t0 = time.perf_counter()
    warm_up(CUBE)
    warm_up(PAPER_BOX)
    print(f"warm-up (numba compile or cache load, both classes): {time.perf_counter() - t0:.1f} s")
    part_i(rng, args.quick)
    part_ii(rng, args.quick)
    part_iii(rng, args.quick)
    part_iv(rng, args.quick)
    if args.calibrate:
        calibrate(rng)


if __name__ == "__main__":
    main()

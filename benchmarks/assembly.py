"""Time operator-row assembly (numba) on ~1000/2000/4000-node spheres, free space and periodic.

Usage: python benchmarks/assembly.py [--rows 240] [--sizes 10 14 20]
Reports first-call (compile) time in a cold cache, (target, element) pairs per second, and the
ratio to a pure numpy vectorised version of the far-field loop on the same data.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # geodesic_sphere lives with the tests

COLD = """
import time, numpy as np
t0 = time.perf_counter()
from pbem.bem import kernels
from pbem.bem.greens import FreeSpace
from pbem.parameters import QuadratureParams
from test_kernels import geodesic_sphere
m = geodesic_sphere(3)
t1 = time.perf_counter()
kernels.assemble_rows(m, FreeSpace(), QuadratureParams(), 0, 5)
t2 = time.perf_counter()
kernels.velocity(m.nodes[:2], m, np.ones((m.n_nodes, 3)), FreeSpace(), QuadratureParams())
t3 = time.perf_counter()
print(f"{t1 - t0:.2f} {t2 - t1:.2f} {t3 - t2:.2f}")
"""


def first_call_times(cache_dir: str | None) -> str:
    """Run a fresh interpreter; return 'import, first assemble_rows, first velocity' seconds."""
    env = dict(os.environ, PYTHONPATH=f"{ROOT}:{ROOT / 'tests'}")
    if cache_dir:
        env["NUMBA_CACHE_DIR"] = cache_dir
    out = subprocess.run([sys.executable, "-c", COLD], env=env, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def numpy_far_rows(mesh, i0, i1, bary, w):
    """Return far-rule operator rows (3(i1-i0), 3N) by numpy broadcasting (no tiers, no singular rule)."""
    n = mesh.n_nodes
    y = np.einsum("qk,ekd->eqd", bary, mesh.verts)  # (E, q, 3)
    cw = (mesh.areas[:, None] * w[None, :]) / (8 * np.pi)  # (E, q)
    # incidence (3E, N): element-local node m of e -> global node
    P = sp.csr_matrix((np.ones(3 * mesh.n_elements), (np.arange(3 * mesh.n_elements), mesh.tris.ravel())),
                      shape=(3 * mesh.n_elements, n))
    out = np.zeros((i1 - i0, 3, n, 3))
    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    for a0 in range(i0, i1, 16):  # chunk targets to bound the temporaries
        a1 = min(i1, a0 + 16)
        r = mesh.nodes[a0:a1, None, None, :] - y[None]  # (T, E, q, 3)
        ir = 1.0 / np.sqrt(np.einsum("teqd,teqd->teq", r, r))
        ir3 = ir ** 3
        for c, (al, be) in enumerate(pairs):
            g = r[..., al] * r[..., be] * ir3 + (ir if al == be else 0.0)
            blk = np.einsum("teq,eq,qm->tem", g, cw, bary).reshape(a1 - a0, -1)  # (T, 3E)
            col = (P.T @ blk.T).T  # (T, N)
            out[a0 - i0:a1 - i0, al, :, be] = col
            out[a0 - i0:a1 - i0, be, :, al] = col
    return out.reshape(3 * (i1 - i0), 3 * n)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=240, help="target rows timed per mesh")
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 14, 20], help="sphere frequencies")
    args = ap.parse_args()

    import numba

    from pbem.bem import kernels
    from pbem.bem import quadrature as qd
    from pbem.bem.greens import FreeSpace, make_green
    from pbem.parameters import QuadratureParams
    from test_kernels import geodesic_sphere

    print(f"numba {numba.__version__}, threads {numba.get_num_threads()}, numpy {np.__version__}")
    with tempfile.TemporaryDirectory() as tmp:
        print("cold cache  (import+mesh, first assemble_rows, first velocity) s:", first_call_times(tmp))
        print("warm cache  (import+mesh, first assemble_rows, first velocity) s:", first_call_times(tmp))

    quad = QuadratureParams()
    far_only = QuadratureParams(near_ratio=0.0, mid_ratio=0.0)  # every non-touching element 'far'
    free = FreeSpace()
    print(f"\n{'N':>6} {'E':>6} {'green':>22} {'rows':>5} {'time s':>8} {'pairs/s':>10}")
    for freq in args.sizes:
        m = geodesic_sphere(freq, radius=1.0, center=(2.0, 2.0, 2.0))
        n, e = m.n_nodes, m.n_elements
        rows = min(args.rows, n)
        i0 = (n - rows) // 2
        out = np.empty((3 * rows, 3 * n))
        box = np.array([5.0, 5.0, 5.0])
        t = time.perf_counter()
        per = make_green(box, tol=1e-6)
        t_green = time.perf_counter() - t
        cases = [("free", free, "nodes"), ("periodic nodes", per, "nodes")]
        if m.diameters.max() < 0.125 * box.min():
            cases.append(("periodic quadrature", per, "quadrature"))
        for name, g, mode in cases:
            kernels.assemble_rows(m, g, quad, i0, i0 + 2, np.empty((6, 3 * n)), remainder=mode)  # warm
            t = time.perf_counter()
            kernels.assemble_rows(m, g, quad, i0, i0 + rows, out, remainder=mode)
            dt = time.perf_counter() - t
            print(f"{n:>6} {e:>6} {name:>22} {rows:>5} {dt:8.3f} {rows * e / dt:10.3e}")
        print(f"{'':>14}(periodic Green set-up {t_green:.2f} s, table {per.table.vals.shape[:3]})")

        # numba vs numpy on the same far-field work (degree-2 rule everywhere)
        fb, fw = qd.triangle_rule(quad.far_degree)
        nr = min(rows, 64)
        t = time.perf_counter()
        ref = numpy_far_rows(m, i0, i0 + nr, fb, fw)
        t_np = time.perf_counter() - t
        a = np.empty((3 * nr, 3 * n))
        t = time.perf_counter()
        kernels.assemble_rows(m, free, far_only, i0, i0 + nr, a)
        t_nb = time.perf_counter() - t
        # the two differ only on the elements touching the targets (Duffy vs far rule)
        mask = np.ones(n, bool)
        mask[np.unique(m.tris[np.isin(m.tris, np.arange(i0, i0 + nr)).any(axis=1)])] = False
        cols = np.repeat(mask, 3)
        agree = np.abs(a[:, cols] - ref[:, cols]).max() / np.abs(ref).max()
        print(f"{'':>14}far field, {nr} rows: numpy {t_np:.3f} s, numba {t_nb:.3f} s, "
              f"numba/numpy speed-up {t_np / t_nb:.1f}x (max rel diff off-touching {agree:.1e})")


if __name__ == "__main__":
    main()

"""The spectral Ewald point sum (EwaldMeshSum): real-space pairs within rc plus a mesh part.

The method, its error model and its determinism are described in pointsums' docstring; the
parameter choice (xi, grid, window) is ewald.mesh_params. The input checks here are shared
with pointsums.DirectSum.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numba
import numpy as np
import scipy.fft as sfft
from numba import njit, prange

from pbem.bem import greens
from pbem.bem.ewald import WINDOW, _JTAB_INV_DX, _TWO_OVER_SQRTPI, _e12, _real_tail_mean, es_hat, mesh_params

from pbem.numba_cache import drop_stale  # noqa: E402

drop_stale(__file__, "greens.py")

# threads of the mesh part's FFTs (the bits do not depend on it); None: numba's thread count,
# so NUMBA_NUM_THREADS (e.g. one per MPI rank) sets both
FFT_WORKERS: int | None = None


def _fft_workers() -> int:
    return FFT_WORKERS or numba.get_num_threads()


# --------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------
@njit(parallel=True, cache=True, error_model="numpy")
def _real_kernel(tgt, sx, sy, sz, F, idx, cstart, nc, cl, box, rc2, self_index, d0, coef, xs, out):
    """Fill out (P,3) with the real-space sum of J^I(t_p - s_m) F_m over pairs (any image) within rc.

    Sources sx, sy, sz (M,), F (M,3) are sorted by cell (idx their original indices, cstart
    (ncells+1) the cell ranges, nc (3) cells per axis of side cl (3) >= rc). The 27 cells
    around the target's are visited with the lattice shift of their unwrapped index, so no
    per-pair minimum image is needed; a cell whose box lies rc or more from the target is
    skipped, axis by axis, before its sources are read. As rc <= min(L)/2 at most one image
    of a source is within rc (for nc < 3 a cell is visited with several shifts). Self pairs
    (idx == self_index[p]) are skipped (see _self_kernel); another zero-distance pair adds
    -d0 * F_m (d0 (3): the diagonal of the mesh part at r = 0, cancelling it).
    J^I = E1(x)/r I + E2(x)/r^3 r r^T (x = xi r, eqs 2.5-2.6): u = r xs (xs = xi times the
    table's points per unit x), i = int(u), and E1, E2 are the cubics coef[i, 0:4], coef[i,
    4:8] in t = u - i (4-point Lagrange on the E1, E2 table, expanded: _lagrange_coefficients).
    """
    for p in prange(tgt.shape[0]):
        px = tgt[p, 0]
        py = tgt[p, 1]
        pz = tgt[p, 2]
        cx = min(int(px / cl[0]), nc[0] - 1)
        cy = min(int(py / cl[1]), nc[1] - 1)
        cz = min(int(pz / cl[2]), nc[2] - 1)
        sp = self_index[p]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for ox in range(-1, 2):
            ux = cx + ox
            # gap between the target and the cell's slab along x (0 in the target's own)
            gx = ux * cl[0] - px if ox > 0 else (px - (ux + 1) * cl[0] if ox < 0 else 0.0)
            gx2 = gx * gx
            if gx2 >= rc2:
                continue
            ix = ux % nc[0]
            tx = px - ((ux - ix) // nc[0]) * box[0]
            for oy in range(-1, 2):
                uy = cy + oy
                gy = uy * cl[1] - py if oy > 0 else (py - (uy + 1) * cl[1] if oy < 0 else 0.0)
                gxy2 = gx2 + gy * gy
                if gxy2 >= rc2:
                    continue
                iy = uy % nc[1]
                ty = py - ((uy - iy) // nc[1]) * box[1]
                for oz in range(-1, 2):
                    uz = cz + oz
                    gz = uz * cl[2] - pz if oz > 0 else (pz - (uz + 1) * cl[2] if oz < 0 else 0.0)
                    if gxy2 + gz * gz >= rc2:
                        continue
                    iz = uz % nc[2]
                    tz = pz - ((uz - iz) // nc[2]) * box[2]
                    cell = (ix * nc[1] + iy) * nc[2] + iz
                    for n in range(cstart[cell], cstart[cell + 1]):
                        rx = tx - sx[n]
                        ry = ty - sy[n]
                        rz = tz - sz[n]
                        r2 = rx * rx + ry * ry + rz * rz
                        if r2 >= rc2:
                            continue
                        f0 = F[n, 0]
                        f1 = F[n, 1]
                        f2 = F[n, 2]
                        if idx[n] == sp:
                            continue              # handled by _self_kernel
                        if r2 == 0.0:
                            a0 -= d0[0] * f0
                            a1 -= d0[1] * f1
                            a2 -= d0[2] * f2
                            continue
                        r = math.sqrt(r2)
                        u = r * xs
                        i = int(u)
                        t = u - i
                        e1 = ((coef[i, 3] * t + coef[i, 2]) * t + coef[i, 1]) * t + coef[i, 0]
                        e2 = ((coef[i, 7] * t + coef[i, 6]) * t + coef[i, 5]) * t + coef[i, 4]
                        ir = 1.0 / r
                        A = e1 * ir
                        B = e2 * ir * ir * ir
                        fr = B * (rx * f0 + ry * f1 + rz * f2)
                        a0 += A * f0 + fr * rx
                        a1 += A * f1 + fr * ry
                        a2 += A * f2 + fr * rz
        out[p, 0] = a0
        out[p, 1] = a1
        out[p, 2] = a2


def _lagrange_coefficients(tab: np.ndarray) -> np.ndarray:
    """Return (n-3, 8): per row i the cubics in t of the 4-point Lagrange interpolant through tab[i:i+4] (n,2).

    Nodes at t = -1, 0, 1, 2; columns 0-3 (4-7) the coefficients of t^0..t^3 for tab[:, 0]
    (tab[:, 1]). Horner on these replaces the kernel's four weights (1.2-1.4x on the real
    space with the cell skip, docs/performance.md); the values agree to rounding.
    """
    y0, y1, y2, y3 = tab[:-3], tab[1:-2], tab[2:-1], tab[3:]
    c = np.empty((len(y0), 2, 4))
    c[:, :, 0] = y1
    c[:, :, 1] = -y0 / 3 - y1 / 2 + y2 - y3 / 6
    c[:, :, 2] = y0 / 2 - y1 + y2 / 2
    c[:, :, 3] = -y0 / 6 + y1 / 2 - y2 / 2 + y3 / 6
    return np.ascontiguousarray(c.reshape(len(y0), 8))


@njit(parallel=True, cache=True, error_model="numpy")
def _window_kernel(pts, h, n, es, shape, start, w):
    """Fill start (N,3) with each point's first grid index (mod n) and w (N,3,P) with its window weights.

    pts (N,3) wrapped into [0, L); grid node i of axis d sits at i h_d; the P nodes used are
    those with (i h_d - x_d)/h_d in (-P/2, P/2], at distance dist from the point. es False:
    the Gaussian exp(-shape dist^2); es True: the ES window exp(shape (sqrt(1 - z^2) - 1)),
    z = 2 dist / (P h_d), 0 at |z| >= 1.
    """
    P = w.shape[2]
    for p in prange(pts.shape[0]):
        for d in range(3):
            x = pts[p, d]
            i0 = int(math.floor(x / h[d] - 0.5 * P)) + 1
            inv = 2.0 / (P * h[d])
            for j in range(P):
                dist = (i0 + j) * h[d] - x
                if es:
                    z = dist * inv
                    t = 1.0 - z * z
                    w[p, d, j] = math.exp(shape * (math.sqrt(t) - 1.0)) if t > 0.0 else 0.0
                else:
                    w[p, d, j] = math.exp(-shape * dist * dist)
            s = i0 % n[d]
            if s < 0:
                s += n[d]
            start[p, d] = s


@njit(parallel=True, cache=True)
def _spread_kernel(start, w, F, bucket, plane_order, grid):
    """Add sum_m F_m w_x w_y w_z to grid (3,nx,ny,nz) for points sorted by start[:,0] (bucket (nx+1) ranges).

    Parallel over x planes: plane ix pulls the points starting at ix-P+1 .. ix (in that order,
    each bucket in point order), so every node's sum has a fixed order and no two threads
    write the same plane. Flat unsigned indices spare numba's negative-index wraparound.
    """
    nx = grid.shape[1]
    ny = grid.shape[2]
    nz = grid.shape[3]
    P = w.shape[2]
    g = grid.reshape(-1)
    comp = np.uint64(nx * ny * nz)
    for q in prange(nx):
        ix = plane_order[q]
        izs = np.empty(P, np.uint64)
        for jj in range(P):
            j1 = P - 1 - jj
            v = ix - j1
            if v < 0:
                v += nx
            for m in range(bucket[v], bucket[v + 1]):
                wx = w[m, 0, j1]
                f0 = wx * F[m, 0]
                f1 = wx * F[m, 1]
                f2 = wx * F[m, 2]
                sy = start[m, 1]
                sz = start[m, 2]
                contiguous = sz + P <= nz
                for j3 in range(P):
                    t = sz + j3
                    izs[j3] = np.uint64(t - nz if t >= nz else t)
                for j2 in range(P):
                    iy = sy + j2
                    if iy >= ny:
                        iy -= ny
                    wy = w[m, 1, j2]
                    g0 = f0 * wy
                    g1 = f1 * wy
                    g2 = f2 * wy
                    b0 = np.uint64((ix * ny + iy) * nz)
                    if contiguous:                 # the common case: one run in z
                        c0 = b0 + np.uint64(sz)
                        for j3 in range(P):
                            wz = w[m, 2, j3]
                            k = c0 + np.uint64(j3)
                            g[k] += g0 * wz
                            g[k + comp] += g1 * wz
                            g[k + comp + comp] += g2 * wz
                    else:
                        for j3 in range(P):
                            wz = w[m, 2, j3]
                            k = b0 + izs[j3]
                            g[k] += g0 * wz
                            g[k + comp] += g1 * wz
                            g[k + comp + comp] += g2 * wz


@njit(parallel=True, cache=True)
def _map_spread_kernel(indptr, indices, data, f, grid):
    """Fill grid (3,nx,ny,nz) with the node map's rows applied to f (N,3): row r of (indptr, indices, data) is grid node r.

    Each node's sum runs over its row in stored order, so the bits do not depend on the threads.
    """
    g = grid.reshape(3, -1)
    for r in prange(indptr.shape[0] - 1):
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for k in range(indptr[r], indptr[r + 1]):
            j = indices[k]
            d = data[k]
            a0 += d * f[j, 0]
            a1 += d * f[j, 1]
            a2 += d * f[j, 2]
        g[0, r] = a0
        g[1, r] = a1
        g[2, r] = a2


@njit(parallel=True, cache=True)
def _gather_kernel(start, w, grid, out):
    """Fill out (N,3) with sum over the P^3 window nodes of w_x w_y w_z grid[:, node] (grid (3,nx,ny,nz))."""
    nx = grid.shape[1]
    ny = grid.shape[2]
    nz = grid.shape[3]
    P = w.shape[2]
    g = grid.reshape(-1)
    comp = np.uint64(nx * ny * nz)
    for p in prange(start.shape[0]):
        izs = np.empty(P, np.uint64)
        sz = start[p, 2]
        contiguous = sz + P <= nz
        for j3 in range(P):
            t = sz + j3
            izs[j3] = np.uint64(t - nz if t >= nz else t)
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for j1 in range(P):
            ix = start[p, 0] + j1
            if ix >= nx:
                ix -= nx
            wx = w[p, 0, j1]
            for j2 in range(P):
                iy = start[p, 1] + j2
                if iy >= ny:
                    iy -= ny
                wxy = wx * w[p, 1, j2]
                b0 = np.uint64((ix * ny + iy) * nz)
                s0 = 0.0
                s1 = 0.0
                s2 = 0.0
                if contiguous:
                    c0 = b0 + np.uint64(sz)
                    for j3 in range(P):
                        wz = w[p, 2, j3]
                        k = c0 + np.uint64(j3)
                        s0 += wz * g[k]
                        s1 += wz * g[k + comp]
                        s2 += wz * g[k + comp + comp]
                else:
                    for j3 in range(P):
                        wz = w[p, 2, j3]
                        k = b0 + izs[j3]
                        s0 += wz * g[k]
                        s1 += wz * g[k + comp]
                        s2 += wz * g[k + comp + comp]
                a0 += wxy * s0
                a1 += wxy * s1
                a2 += wxy * s2
        out[p, 0] = a0
        out[p, 1] = a1
        out[p, 2] = a2


@njit(parallel=True, cache=True)
def _self_kernel(self_index, w, kdiag, cdiag, F, out):
    """Add (cdiag - M_p) F_m to out[p] (P,3) for self pairs p -> m = self_index[p] >= 0.

    M_p (diagonal) is the mesh's exact response of a point to itself: with the separable
    window weights w (P,3,S) and the grid kernel's diagonal kdiag (3,S,S,S) at node offsets
    0..S-1 (even in each offset), M_cc = sum_D mu(D) C_x(D_x) C_y(D_y) C_z(D_z) kdiag[c, D]
    with C_d the autocorrelation of w[p, d] and mu = 1 or 2 per axis for D_d = 0 or > 0.
    The off-diagonal part vanishes (odd kernel, even autocorrelation). cdiag (3) is the
    diagonal of R(0) = lim_{r->0} (J^E - S) less the share of the mean correction.
    """
    S = w.shape[2]
    for p in prange(self_index.shape[0]):
        m = self_index[p]
        if m < 0:
            continue
        c = np.zeros((3, S))
        for d in range(3):
            for D in range(S):
                acc = 0.0
                for j in range(S - D):
                    acc += w[p, d, j] * w[p, d, j + D]
                c[d, D] = acc if D == 0 else 2.0 * acc
        m0 = 0.0
        m1 = 0.0
        m2 = 0.0
        for dx in range(S):
            for dy in range(S):
                cxy = c[0, dx] * c[1, dy]
                s0 = 0.0
                s1 = 0.0
                s2 = 0.0
                for dz in range(S):
                    cz = c[2, dz]
                    s0 += cz * kdiag[0, dx, dy, dz]
                    s1 += cz * kdiag[1, dx, dy, dz]
                    s2 += cz * kdiag[2, dx, dy, dz]
                m0 += cxy * s0
                m1 += cxy * s1
                m2 += cxy * s2
        out[p, 0] += (cdiag[0] - m0) * F[m, 0]
        out[p, 1] += (cdiag[1] - m1) * F[m, 1]
        out[p, 2] += (cdiag[2] - m2) * F[m, 2]


@njit(parallel=True, cache=True)
def _kmul_kernel(hh, wk, kx, ky, kz):
    """Replace hh (3,nx,ny,nzr) complex by wk(k) (I - k k^T/k^2) hh(k) in place; wk (nx,ny,nzr) (0 = drop)."""
    nx = hh.shape[1]
    ny = hh.shape[2]
    nzr = hh.shape[3]
    for i in prange(nx):
        for j in range(ny):
            for k in range(nzr):
                c = wk[i, j, k]
                if c == 0.0:
                    hh[0, i, j, k] = 0.0
                    hh[1, i, j, k] = 0.0
                    hh[2, i, j, k] = 0.0
                    continue
                qx = kx[i]
                qy = ky[j]
                qz = kz[k]
                h0 = hh[0, i, j, k]
                h1 = hh[1, i, j, k]
                h2 = hh[2, i, j, k]
                kd = (qx * h0 + qy * h1 + qz * h2) / (qx * qx + qy * qy + qz * qz)
                hh[0, i, j, k] = c * (h0 - qx * kd)
                hh[1, i, j, k] = c * (h1 - qy * kd)
                hh[2, i, j, k] = c * (h2 - qz * kd)


# --------------------------------------------------------------------------------------
# shared input handling
# --------------------------------------------------------------------------------------
def _points(a, name: str) -> np.ndarray:
    """Return a as a C-contiguous float64 (N,3) array, or raise ValueError."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N,3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values")
    return a


def _self_array(self_index, n_tgt: int, n_src: int) -> np.ndarray:
    """Return self_index as an int64 (P,) array (-1 = no self pair), validated."""
    if self_index is None:
        return np.full(n_tgt, -1, dtype=np.int64)
    s = np.ascontiguousarray(self_index, dtype=np.int64)
    if s.shape != (n_tgt,):
        raise ValueError(f"self_index must have shape ({n_tgt},), got {s.shape}")
    if np.any(s >= n_src) or np.any(s < -1):
        raise ValueError("self_index entries must be source indices (or -1 for none)")
    return s


def _check_self_coincident(src, tgt, s, box) -> None:
    """Raise ValueError unless every declared self pair is (numerically) the same point."""
    has = s >= 0
    if not np.any(has):
        return
    r = tgt[has] - src[s[has]]
    if box is not None:
        r = greens.minimum_image(r, box)
    scale = float(np.max(box)) if box is not None else max(1.0, float(np.max(np.abs(src), initial=0.0)))
    if np.max(np.abs(r)) > 1e-9 * scale:
        raise ValueError("self_index pairs must be coincident points (target p IS source self_index[p])")


def _inputs(src, F, tgt, self_index, box):
    """Return (src, F, tgt, self array) checked and contiguous, for either sum's evaluate()."""
    src = _points(src, "src")
    F = _points(F, "F")
    tgt = _points(tgt, "tgt")
    if F.shape != src.shape:
        raise ValueError(f"F {F.shape} must match src {src.shape}")
    s = _self_array(self_index, len(tgt), len(src))
    _check_self_coincident(src, tgt, s, box)
    return src, F, tgt, s


def _wrap(x: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Return x (N,3) reduced into [0, L_k) per axis."""
    w = x - L * np.floor(x / L)
    w[w >= L] = 0.0           # x = -tiny rounds to L
    return np.ascontiguousarray(w)


def _real_images_diag0(box: np.ndarray, xi: float, radius: float) -> np.ndarray:
    """Return the diagonal (3,) of sum_{0 < |b| < radius} J^I(b) over lattice vectors b (1/length)."""
    b = greens._lattice(np.asarray(box, dtype=float), radius)
    d2 = np.einsum("ij,ij->i", b, b)
    b, d2 = b[d2 > 0], d2[d2 > 0]
    d = np.sqrt(d2)
    e1, e2 = _e12(xi * d)
    return np.sum(e1[:, None] / d[:, None] + e2[:, None] / d[:, None] ** 3 * b * b, axis=0)


def _wave_diag0(box: np.ndarray, xi: float, kc: float) -> np.ndarray:
    """Return the diagonal (3,) of (1/V) sum_{0<|k|<kc} Jhat^II(k) = J^II(0) truncated at kc (1/length)."""
    L = np.asarray(box, dtype=float)
    n = np.floor(kc * L / (2 * math.pi)).astype(int)
    ky = 2 * math.pi * np.arange(-n[1], n[1] + 1) / L[1]
    kz = 2 * math.pi * np.arange(-n[2], n[2] + 1) / L[2]
    kyz2 = ky[:, None] ** 2 + kz[None, :] ** 2
    acc = np.zeros(3)
    for kx in 2 * math.pi * np.arange(-n[0], n[0] + 1) / L[0]:     # one plane at a time
        k2 = kx * kx + kyz2
        keep = (k2 > 0) & (k2 < kc * kc)
        k2s = np.where(keep, k2, 1.0)
        u = k2s / (4 * xi * xi)
        w = np.where(keep, 8 * math.pi / k2s * (1 + u + 2 * u * u) * np.exp(-u), 0.0)
        acc[0] += float(np.sum(w * (1 - kx * kx / k2s)))
        acc[1] += float(np.sum(w * (1 - ky[:, None] ** 2 / k2s)))
        acc[2] += float(np.sum(w * (1 - kz[None, :] ** 2 / k2s)))
    return acc / float(np.prod(L))


# --------------------------------------------------------------------------------------
# spectral Ewald sum
# --------------------------------------------------------------------------------------
@dataclass(eq=False)
class _SourcePlan:
    """What EwaldMeshSum derives from the source points alone (reused while they do not change)."""

    src: np.ndarray        # private copy of the (unwrapped) points, the cache key
    obj: object            # the caller's array when read-only (identity short cut), else None
    order: np.ndarray      # cell-list order (int64); the real-space kernel's idx
    cstart: np.ndarray     # cell ranges
    sx: np.ndarray         # wrapped points in cell order, per axis
    sy: np.ndarray
    sz: np.ndarray
    start: np.ndarray      # window first nodes (M,3) in spreading order
    w: np.ndarray          # window weights (M,3,P) in spreading order
    morder: np.ndarray     # spreading order (by first x node)
    bucket: np.ndarray     # (nx+1) ranges of the spreading order per first x node


@dataclass(eq=False)
class _NodeMap:
    """EwaldMeshSum.prepare_linear's map from node values to the spread grid: (grid nodes x N) CSR, S W."""

    plan: _SourcePlan
    W: object              # the caller's (M x N) matrix, the cache key (by identity)
    Wo: object             # W's rows in the plan's cell-list order (CSR): Fr = Wo @ f
    indptr: np.ndarray     # CSR of S W: row = flat grid node, column = node of f
    indices: np.ndarray
    data: np.ndarray


@dataclass(eq=False)
class PreparedSum:
    """EwaldMeshSum.prepare(src, F): fixed sources and forces with their velocity grid (see evaluate_prepared)."""

    owner: object
    plan: _SourcePlan
    F: np.ndarray          # forces in input order (copy)
    Fr: np.ndarray         # forces in cell-list order
    grid: np.ndarray       # velocity grid (3,nx,ny,nz) after the inverse FFT
    mean: np.ndarray       # tau sum F / V
    setup_s: float

    def evaluate(self, tgt, self_index=None) -> np.ndarray:
        """Return owner.evaluate_prepared(self, tgt, self_index)."""
        return self.owner.evaluate_prepared(self, tgt, self_index)


class EwaldMeshSum:
    """Beenakker split J^E = J^I (cell list, r < rc) + J^II (spectral Ewald on an FFT grid, ES or Gaussian window).

    Repeated calls with the same source points (new forces) reuse the per-source work (window
    weights, spreading order, cell list); prepare(src, F) fixes the forces too, after which
    evaluate_prepared(prep, tgt) costs only the real-space sum and the gather.
    """

    _PLAN_CACHE = 2      # source sets whose plans are kept

    def __init__(self, box, tol: float, xi: float | None = None, *, n_src_hint: int = 1000,
                 n_tgt_hint: int = 1000, support: int | None = None, over: float | None = None,
                 parts: tuple | None = None, fixed_sources: bool = False,
                 max_grid: float | None = None, window: str | None = None):
        """Choose xi (cost model for the hinted sizes), rc, kc, grid and window for tol; precompute k-space weights.

        support, over and parts override the window support P, the grid oversampling and
        the (real, wave, window) shares of tol (calibration and benchmarks only).
        fixed_sources=True: tune for prepare() / evaluate_prepared (spreading and FFTs
        paid once: small rc, fine grid, capped at max_grid nodes, default 2^21 = 50 MB of
        velocity grid; else 2^27). window: "es" or "gaussian" (None: ewald.WINDOW).
        """
        t0 = time.perf_counter()
        if not (0 < tol < 1):
            raise ValueError(f"tol must be in (0, 1), got {tol!r}")
        self.box = np.asarray(box, dtype=np.float64).reshape(3).copy()
        if np.any(self.box <= 0):
            raise ValueError(f"box must be 3 positive lengths, got {box!r}")
        if max_grid is None:
            max_grid = 2 ** 21 if fixed_sources else 2 ** 27
        p = mesh_params(self.box, tol, xi, int(n_src_hint), int(n_tgt_hint), support, over, parts,
                         None, bool(fixed_sources), float(max_grid), window or WINDOW)
        self.params = p
        L = self.box
        V = float(np.prod(L))
        n = np.asarray(p.grid, dtype=np.int64)
        self._n = n
        self._h = L / n
        # wave vectors of the rfft layout and the scalar weight h^3 c_g^2 Jhat_mod(k)
        kx = 2 * math.pi * sfft.fftfreq(int(n[0]), d=1.0 / n[0]) / L[0]
        ky = 2 * math.pi * sfft.fftfreq(int(n[1]), d=1.0 / n[1]) / L[1]
        kz = 2 * math.pi * sfft.rfftfreq(int(n[2]), d=1.0 / n[2]) / L[2]
        k2 = kx[:, None, None] ** 2 + ky[None, :, None] ** 2 + kz[None, None, :] ** 2
        keep = (k2 > 0) & (k2 < p.kc ** 2)
        k2s = np.where(keep, k2, 1.0)
        u = k2s / (4 * p.xi ** 2)
        h3 = V / float(np.prod(n))
        if p.window == "es":
            # h^3 Jhat^II(k) / phi_hat(k)^2, phi_hat = prod_d R_d psi_hat(k_d R_d), R_d = P h_d / 2
            R = 0.5 * p.support * self._h
            ph = (R[0] * es_hat(kx * R[0], p.beta))[:, None, None] \
                * (R[1] * es_hat(ky * R[1], p.beta))[None, :, None] \
                * (R[2] * es_hat(kz * R[2], p.beta))[None, None, :]
            w = 8 * math.pi / k2s * (1 + u + 2 * u * u) * np.exp(-u) / np.where(keep, ph * ph, 1.0)
            self._wk = np.ascontiguousarray(np.where(keep, h3 * w, 0.0))
        else:
            cg = (p.a / math.pi) ** 1.5
            # Jhat^II e^{+k^2/(2a)}: the two Gaussian windows supply exp(-k^2/(2a)) of exp(-u)
            w = 8 * math.pi / k2s * (1 + u + 2 * u * u) * np.exp(-u + k2s / (2 * p.a))
            self._wk = np.ascontiguousarray(np.where(keep, h3 * cg * cg * w, 0.0))
        self._kx, self._ky, self._kz = kx, ky, kz
        # diagonal of the mesh part at r = 0, (1/V) sum_{0<|k|<kc} Jhat^II(k) (cancels coincident pairs)
        self._d0 = _wave_diag0(L, p.xi, p.kc)
        # self pairs: R(0) = lim (J^I - S) + sum_{b != 0} J^I(b) + J^II(0) (sums to exp(-49); the
        # images b are beyond rc, but their truncation error is coherent at r = 0), and the grid
        # kernel's diagonal at node offsets 0..P-1 for the mesh's own self response
        self.r0_diag = (-4.0 * _TWO_OVER_SQRTPI * p.xi + _real_images_diag0(L, p.xi, 7.0 / p.xi)
                   + _wave_diag0(L, p.xi, 14.0 * p.xi))
        P = p.support
        kd = np.empty((3, P, P, P))
        for c, q in enumerate((kx[:, None, None], ky[None, :, None], kz[None, None, :])):
            kk = sfft.irfftn(self._wk * (1 - q * q / k2s), s=tuple(int(v) for v in n), workers=1)
            kd[c] = kk[:P, :P, :P]
        self._kdiag = np.ascontiguousarray(kd)
        self._tau = _real_tail_mean(p.xi * p.rc, p.xi)
        # E1, E2 of J^I on x = xi r in [-dx, xi rc + 3 dx] for the real-space kernel's interpolation
        x = (np.arange(int(p.xi * p.rc * _JTAB_INV_DX) + 5) - 1.0) / _JTAB_INV_DX
        self._jcoef = _lagrange_coefficients(np.stack(_e12(x), axis=-1))
        # cell list geometry
        nc = np.maximum(np.floor(L / p.rc).astype(np.int64), 1)
        self._nc = nc
        self._cl = L / nc
        # planes in an interleaved order so that the static prange chunks share clustered work
        self._plane_order = np.ascontiguousarray(
            np.argsort(np.arange(n[0]) % 16, kind="stable").astype(np.int64))
        self._plans: list = []
        self._maps: list = []
        self.cache_hits = 0
        self._spread_time = 0.0
        self.setup_time = time.perf_counter() - t0
        self.last_timings: dict = {}

    # ------------------------------------------------------------------ source plans
    def _plan(self, src: np.ndarray) -> "_SourcePlan":
        """Return the per-source work for src (wrapped points, cell-list and window order), cached.

        A plan is reused while src has the same shape and the same values (np.array_equal
        against a private copy, ~0.1 ms for 35 000 points; a read-only array that is the
        cached object itself skips the comparison). The _PLAN_CACHE most recent source
        sets are kept. Plans are pure functions of src, so results are bit-identical with
        and without a cache hit.
        """
        for i, pl in enumerate(self._plans):
            if pl.src.shape != src.shape:
                continue
            if (src is pl.obj and not src.flags.writeable) or np.array_equal(pl.src, src):
                if i:
                    self._plans.insert(0, self._plans.pop(i))
                self.cache_hits += 1
                return pl
        pl = self._make_plan(src)
        self._plans.insert(0, pl)
        del self._plans[self._PLAN_CACHE:]
        return pl

    def _make_plan(self, src: np.ndarray) -> "_SourcePlan":
        L = self.box
        P = self.params.support
        n = self._n
        sw = _wrap(src, L)
        c = np.floor(sw / self._cl).astype(np.int64)
        c = np.minimum(c, self._nc - 1)
        cell = (c[:, 0] * self._nc[1] + c[:, 1]) * self._nc[2] + c[:, 2]
        order = np.argsort(cell, kind="stable").astype(np.int64)
        cstart = np.zeros(int(np.prod(self._nc)) + 1, dtype=np.int64)
        np.cumsum(np.bincount(cell, minlength=len(cstart) - 1), out=cstart[1:])
        ss = sw[order]
        start = np.empty((len(sw), 3), dtype=np.int64)
        w = np.empty((len(sw), 3, P))
        self._weights(sw, start, w)
        morder = np.argsort(start[:, 0], kind="stable")
        start = np.ascontiguousarray(start[morder])
        w = np.ascontiguousarray(w[morder])
        bucket = np.zeros(int(n[0]) + 1, dtype=np.int64)
        np.cumsum(np.bincount(start[:, 0], minlength=int(n[0])), out=bucket[1:])
        obj = src if not src.flags.writeable else None
        return _SourcePlan(src=src.copy(), obj=obj, order=np.ascontiguousarray(order), cstart=cstart,
                           sx=np.ascontiguousarray(ss[:, 0]), sy=np.ascontiguousarray(ss[:, 1]),
                           sz=np.ascontiguousarray(ss[:, 2]), start=start, w=w, morder=morder,
                           bucket=bucket)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, src, F, tgt, self_index=None) -> np.ndarray:
        """Return u (P,3) = sum_m J^E(t_p - s_m) F_m for sources src (M,3), forces F (M,3), targets tgt (P,3).

        Work that depends only on src is cached (see _plan): repeated calls with the same
        source points and new forces skip it.
        """
        t0 = time.perf_counter()
        src, F, tgt, s = _inputs(src, F, tgt, self_index, self.box)
        out = np.zeros((len(tgt), 3))
        if len(src) == 0 or len(tgt) == 0:
            return out
        pl = self._plan(src)
        tw = _wrap(tgt, self.box)
        t1 = time.perf_counter()
        Fr = np.ascontiguousarray(F[pl.order])
        self._real(pl, Fr, tw, s, out)
        t2 = time.perf_counter()
        grid = self._spread_fft(pl, F)
        t3 = time.perf_counter()
        out += self._gather(grid, tw, s, F)
        t4 = time.perf_counter()
        out += self._tau * F.sum(axis=0) / float(np.prod(self.box))
        self.last_timings = {"plan_s": t1 - t0, "real_s": t2 - t1, "spread_s": self._spread_time,
                             "fft_s": t3 - t2 - self._spread_time, "gather_s": t4 - t3,
                             "mesh_s": t4 - t2, "total_s": time.perf_counter() - t0}
        return out

    def prepare(self, src, F) -> "PreparedSum":
        """Return a PreparedSum for fixed sources src (M,3) and forces F (M,3): spread, FFT'd, multiplied.

        evaluate_prepared(prep, tgt, self_index) then equals evaluate(src, F, tgt, self_index)
        bit for bit, at the cost of the real-space sum and the gather only. The velocity grid
        (3 x grid nodes float64) is held by the returned object.
        """
        t0 = time.perf_counter()
        src = _points(src, "src")
        F = _points(F, "F")
        if F.shape != src.shape:
            raise ValueError(f"F {F.shape} must match src {src.shape}")
        pl = self._plan(src)
        if len(src):
            grid = self._spread_fft(pl, F)
        else:
            grid = np.zeros((3,) + tuple(int(v) for v in self._n))
        prep = PreparedSum(owner=self, plan=pl, F=F.copy(), Fr=np.ascontiguousarray(F[pl.order]),
                           grid=grid, mean=self._tau * F.sum(axis=0) / float(np.prod(self.box)),
                           setup_s=0.0)
        prep.setup_s = time.perf_counter() - t0
        return prep

    def prepare_linear(self, src, W, f) -> "PreparedSum":
        """Return prepare(src, W @ f) for a fixed (M x N) sparse W and node values f (N,3), spread by S W.

        The product of the window matrix S (grid nodes x M) with W is built once per (src, W)
        (node_map) and applied to f in place of spreading the M sources: the wall's far rule
        has M = 3 points per element (far_degree 2), about 6 per node, and the windows of a
        node's points overlap (S W has 0.26-0.37 of S's entries on the paper's meshes). Equal
        to prepare(src, W @ f) to rounding (not bit for bit); the bits do not depend on threads.
        """
        t0 = time.perf_counter()
        src = _points(src, "src")
        f = _points(f, "f")
        if W.shape != (len(src), len(f)):
            raise ValueError(f"W {W.shape} must be (len(src), len(f)) = ({len(src)}, {len(f)})")
        nm = self.node_map(src, W)
        pl = nm.plan
        Fr = np.ascontiguousarray(nm.Wo @ f)     # W f in the cell-list order; F is its scatter
        F = np.empty_like(Fr)
        F[pl.order] = Fr
        t1 = time.perf_counter()
        grid = np.empty((3,) + tuple(int(v) for v in self._n))
        if len(src):
            _map_spread_kernel(nm.indptr, nm.indices, nm.data, f, grid)
        else:
            grid[:] = 0.0
        self._spread_time = time.perf_counter() - t1
        grid = self._fft_part(grid) if len(src) else grid
        prep = PreparedSum(owner=self, plan=pl, F=F, Fr=Fr, grid=grid,
                           mean=self._tau * F.sum(axis=0) / float(np.prod(self.box)), setup_s=0.0)
        prep.setup_s = time.perf_counter() - t0
        return prep

    def node_map(self, src, W) -> "_NodeMap":
        """Return the (grid nodes x N) map S W of prepare_linear for sources src (M,3), W (M x N): cached.

        Kept for the most recent W (by identity: W must not change after the first call) on
        the most recent source set; ~12 bytes per entry, N (P + element star / h)^3 entries.
        """
        pl = self._plan(_points(src, "src"))
        for nm in self._maps:
            if nm.W is W and nm.plan is pl:
                return nm
        import scipy.sparse as sps

        P = self.params.support
        n = self._n
        M = len(pl.start)
        j = np.arange(P)
        st, w = pl.start, pl.w                 # spreading order (pl.morder)
        ix = (st[:, 0, None] + j) % n[0]
        iy = (st[:, 1, None] + j) % n[1]
        iz = (st[:, 2, None] + j) % n[2]
        node = ((ix[:, :, None, None] * n[1] + iy[:, None, :, None]) * n[2]
                + iz[:, None, None, :]).reshape(M, -1)
        ww = (w[:, 0, :, None, None] * w[:, 1, None, :, None] * w[:, 2, None, None, :]).reshape(M, -1)
        S = sps.csr_matrix((ww.ravel(), node.ravel(), np.arange(0, M * P ** 3 + 1, P ** 3)),
                           shape=(M, int(np.prod(n))))
        del ww, node
        Wc = sps.csr_matrix(W)
        C = (S.T.tocsr() @ Wc[pl.morder]).tocsr()
        C.sort_indices()
        nm = _NodeMap(plan=pl, W=W, Wo=Wc[pl.order].tocsr(), indptr=C.indptr.astype(np.int64),
                      indices=C.indices.astype(np.int32), data=np.ascontiguousarray(C.data))
        self._maps = [nm]
        return nm

    def evaluate_prepared(self, prep: "PreparedSum", tgt, self_index=None) -> np.ndarray:
        """Return evaluate(src, F, tgt, self_index) for prep = prepare(src, F): real space + gather only."""
        if prep.owner is not self:
            raise ValueError("evaluate_prepared: prep was made by another EwaldMeshSum")
        t0 = time.perf_counter()
        tgt = _points(tgt, "tgt")
        pl, F = prep.plan, prep.F
        s = _self_array(self_index, len(tgt), len(F))
        _check_self_coincident(pl.src, tgt, s, self.box)
        out = np.zeros((len(tgt), 3))
        if len(F) == 0 or len(tgt) == 0:
            return out
        tw = _wrap(tgt, self.box)
        t1 = time.perf_counter()
        self._real(pl, prep.Fr, tw, s, out)
        t2 = time.perf_counter()
        out += self._gather(prep.grid, tw, s, F)
        t3 = time.perf_counter()
        out += prep.mean
        self.last_timings = {"plan_s": t1 - t0, "real_s": t2 - t1, "spread_s": 0.0, "fft_s": 0.0,
                             "gather_s": t3 - t2, "mesh_s": t3 - t2, "total_s": time.perf_counter() - t0}
        return out

    def _weights(self, pts: np.ndarray, start: np.ndarray, w: np.ndarray) -> None:
        """Fill start (N,3) and w (N,3,P) with the window's first nodes and weights at wrapped points pts (N,3)."""
        p = self.params
        es = p.window == "es"
        _window_kernel(pts, self._h, self._n, es, p.beta if es else p.a, start, w)

    def _real(self, pl: "_SourcePlan", Fr: np.ndarray, tw: np.ndarray, s: np.ndarray, out: np.ndarray) -> None:
        """Write the real-space sum at wrapped targets tw into out (forces Fr in the plan's cell order)."""
        p = self.params
        _real_kernel(tw, pl.sx, pl.sy, pl.sz, Fr, pl.order, pl.cstart, self._nc, self._cl,
                     self.box, p.rc ** 2, s, self._d0, self._jcoef, p.xi * _JTAB_INV_DX, out)

    def _spread_fft(self, pl: "_SourcePlan", F: np.ndarray) -> np.ndarray:
        """Return the velocity grid (3,nx,ny,nz): F spread with the plan's windows, FFT, k-space tensor, inverse FFT."""
        t0 = time.perf_counter()
        n = self._n
        Fs = np.ascontiguousarray(F[pl.morder])
        grid = np.zeros((3, int(n[0]), int(n[1]), int(n[2])))
        _spread_kernel(pl.start, pl.w, Fs, pl.bucket, self._plane_order, grid)
        self._spread_time = time.perf_counter() - t0
        return self._fft_part(grid)

    def _fft_part(self, grid: np.ndarray) -> np.ndarray:
        """Return the velocity grid (3,nx,ny,nz) of a spread force grid: FFT, k-space tensor, inverse FFT."""
        n = self._n
        # pocketfft transforms each grid line alone, so the bits do not depend on how lines are
        # split among threads (tests/test_pointsums.py checks 1, 2 and 3 workers)
        hh = sfft.rfftn(grid, axes=(1, 2, 3), workers=_fft_workers())
        del grid
        _kmul_kernel(hh, self._wk, self._kx, self._ky, self._kz)
        grid = np.ascontiguousarray(sfft.irfftn(hh, s=tuple(int(v) for v in n), axes=(1, 2, 3),
                                                workers=_fft_workers()))
        return grid

    def _gather(self, grid: np.ndarray, tw: np.ndarray, s: np.ndarray, F: np.ndarray) -> np.ndarray:
        """Return the mesh part (P,3) at wrapped targets tw from the velocity grid.

        For self pairs (s[p] >= 0) the mesh's own response is replaced by the exact R(0).
        """
        P = self.params.support
        tstart = np.empty((len(tw), 3), dtype=np.int64)
        tw_w = np.empty((len(tw), 3, P))
        self._weights(tw, tstart, tw_w)
        out = np.empty((len(tw), 3))
        _gather_kernel(tstart, tw_w, grid, out)
        if np.any(s >= 0):
            # the mean correction tau sum F / V added to every target must not count the self
            # pair, whose images are summed exactly in r0_diag
            cdiag = self.r0_diag - self._tau / float(np.prod(self.box))
            _self_kernel(s, tw_w, self._kdiag, cdiag, F, out)
        return out

    def describe(self) -> dict:
        """Return a JSON-ready description (method and all mesh parameters) for summary.json."""
        d = {"method": "ewald_mesh", "setup_s": self.setup_time}
        d.update({k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self.params).items()})
        return d

"""Periodic Stokeslet sums over point forces: direct (tabulated J^E) and spectral Ewald (FFT mesh).

Both classes evaluate, for sources s (M,3) with forces F (M,3) and targets t (P,3) (lengths in a),

    u_p = sum_m G(t_p - s_m) . F_m                                         (1/length * force)

with G the Stokeslet WITHOUT the 1/(8 pi) prefactor: Beenakker's periodic J^E with the k = 0
term omitted (the function greens.ewald_direct / greens.Periodic.evaluate compute), or the
free-space Stokeslet for greens.FreeSpace (DirectSum only).

Pairs at zero distance:
  * self_index[p] = m declares that target p IS source m. That pair's singular nearest-image
    Stokeslet is dropped and the periodic images' part R(0) = lim_{r->0} (J^E(r) - S(r)) . F_m
    is kept (zero in free space).
  * any other pair whose minimum-image separation is exactly zero contributes nothing at all
    (neither S nor R): such a sum is singular and no single finite value is right. EwaldMeshSum
    removes the pair's mesh part as well (to the mesh's accuracy), so both classes agree.

EwaldMeshSum is the spectral Ewald method of Lindbo & Tornberg (J. Comput. Phys. 229 (2010)
8994) applied to Beenakker's (Hasimoto's) split J^E = J^I + J^II: J^I (erfc-screened, real
space) is summed over pairs closer than rc with a cell list; J^II (smooth, wave space) by
spreading the forces to a uniform grid with truncated Gaussians, one real FFT per force
component, a multiplication by the wave-space tensor, and the adjoint (gather) step.

Accuracy (the contract of both classes' tol): for random configurations,
max_p |u_p - u_ref_p| <= tol * max_p |u_ref_p|, u_ref from greens.ewald_direct with tight
parameters. DirectSum meets it through the accuracy of the Green object's remainder table.
EwaldMeshSum chooses its parameters a priori from (box, tol), giving each of three independent
error terms the share _PART = 0.2 of tol, in units of sigma = RMS of J^E over the cell
((1/V) int |J^E|_F^2 = (128 pi^2/V^2) sum_k 1/k^4, Parseval), which is the RMS of u per unit
RMS force for random positions:
  * real space, cut at rc = alpha/xi:  eps_R^2 = 4 pi I_R(alpha) / (xi V sigma^2),
  * wave space, modes |k| < kc = 2 xi beta:  eps_K^2 = 32 I_K(beta) / (xi V sigma^2)
    (continuum tail integrals of |J^I|_F^2 and |Jhat^II|_F^2; the measured RMS errors of each
    term alone were 1.1-2.6x these in development runs, tol 1e-3..1e-9, both test boxes),
  * window (Gaussian truncation + aliasing, Lindbo-Tornberg), see _window_choice.
The RMS estimates translate to the max-norm ratio because max err / RMS err and max|u| / RMS|u|
are both ~3 for random configurations; measured ratios err/(tol max|u|) are 0.1-0.65 over tol
1e-3..1e-9 (benchmarks/results/cell_sums.txt, part iv). Errors that are coherent at r = 0 and
so escape RMS estimates are removed exactly: the self pair's mesh response is replaced by R(0)
(_self_kernel), and the k = 0 mode the truncated real sum adds (coherent when the net force is
not zero) is subtracted (tau). xi and the grid oversampling are then chosen by a cost model for
the hinted numbers of sources and targets.

Repeated sums over fixed sources (the wall's far-rule points in the time loop): evaluate()
keeps, for the two most recent source sets, everything that depends on the points alone (the
wrapped points, the cell list, the window weights and the spreading order), recognised by
equal values (or the identical read-only array); prepare(src, F) also fixes the forces and
keeps the transformed velocity grid, so evaluate_prepared(prep, tgt) costs only the real-space
sum and the gather. EwaldMeshSum(..., fixed_sources=True) tunes xi for that use (spreading and
FFTs are not counted: smaller rc, finer grid, capped at 2^21 nodes). Both give the same bits
as a plain evaluate() with the same parameters.

Determinism: every kernel writes each output element from one thread, in a summation order
fixed by the inputs (targets in prange, sources in input / cell-sorted order; the spreading
loop is parallel over grid planes, each plane summing its points in bucket order), and the
FFTs transform each grid line alone on whichever thread, so results are bit-identical from
call to call and independent of the number of threads.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numba
import numpy as np
import scipy.fft as sfft
from numba import njit, prange
from scipy import integrate

from pbem import greens
from pbem.greens import remainder_eval, stokeslet_eval


from pbem.numba_cache import drop_stale  # noqa: E402

drop_stale(__file__, "greens.py")

_TWO_OVER_SQRTPI = 2.0 / math.sqrt(math.pi)
# threads of the mesh part's FFTs (the bits do not depend on it); None: numba's thread count,
# so NUMBA_NUM_THREADS (e.g. one per MPI rank) sets both
FFT_WORKERS: int | None = None


def _fft_workers() -> int:
    return FFT_WORKERS or numba.get_num_threads()


# --------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------
@njit(parallel=True, cache=True, error_model="numpy")
def _direct_kernel(tgt, src, F, self_index, box, periodic, vals, h, r0, out):
    """Fill out (P,3) with sum_m G(t_p - s_m) F_m: S of the nearest image (+ table R if periodic).

    self pairs (self_index[p] = m) add r0 (packed 6) . F_m; other zero-distance pairs are skipped.
    """
    lx, ly, lz = box[0], box[1], box[2]
    for p in prange(tgt.shape[0]):
        g = np.empty(6)
        rr = np.empty(6)
        tx = tgt[p, 0]
        ty = tgt[p, 1]
        tz = tgt[p, 2]
        sp = self_index[p]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for m in range(src.shape[0]):
            f0 = F[m, 0]
            f1 = F[m, 1]
            f2 = F[m, 2]
            if m == sp:
                a0 += r0[0] * f0 + r0[3] * f1 + r0[4] * f2
                a1 += r0[3] * f0 + r0[1] * f1 + r0[5] * f2
                a2 += r0[4] * f0 + r0[5] * f1 + r0[2] * f2
                continue
            rx = tx - src[m, 0]
            ry = ty - src[m, 1]
            rz = tz - src[m, 2]
            if periodic:
                rx -= lx * math.floor(rx / lx + 0.5)
                ry -= ly * math.floor(ry / ly + 0.5)
                rz -= lz * math.floor(rz / lz + 0.5)
            if rx * rx + ry * ry + rz * rz == 0.0:
                continue
            stokeslet_eval(rx, ry, rz, g)
            if periodic:
                remainder_eval(vals, h, rx, ry, rz, rr)
                for c in range(6):
                    g[c] += rr[c]
            a0 += g[0] * f0 + g[3] * f1 + g[4] * f2
            a1 += g[3] * f0 + g[1] * f1 + g[5] * f2
            a2 += g[4] * f0 + g[5] * f1 + g[2] * f2
        out[p, 0] = a0
        out[p, 1] = a1
        out[p, 2] = a2


@njit(parallel=True, cache=True, error_model="numpy")
def _real_kernel(tgt, sx, sy, sz, F, idx, cstart, nc, cl, box, xi, rc2, self_index, d0, tab, inv_dx, out):
    """Fill out (P,3) with the real-space sum of J^I(t_p - s_m) F_m over pairs (any image) within rc.

    Sources sx, sy, sz (M,), F (M,3) are sorted by cell (idx their original indices, cstart
    (ncells+1) the cell ranges, nc (3) cells per axis of side cl (3) >= rc). The 27 cells
    around the target's are visited with the lattice shift of their unwrapped index, so no
    per-pair minimum image is needed; as rc <= min(L)/2 at most one image of a source is
    within rc (for nc < 3 a cell is visited with several shifts). Self pairs
    (idx == self_index[p]) are skipped (see _self_kernel); another zero-distance pair adds
    -d0 * F_m (d0 (3): the diagonal of the mesh part at r = 0, cancelling it).
    J^I = E1(x)/r I + E2(x)/r^3 r r^T (x = xi r, eqs 2.5-2.6) with E1, E2 from tab (n,2), their
    values at x = (i - 1)/inv_dx, by 4-point Lagrange interpolation (1.5x faster than erfc).
    """
    for p in prange(tgt.shape[0]):
        cx = min(int(tgt[p, 0] / cl[0]), nc[0] - 1)
        cy = min(int(tgt[p, 1] / cl[1]), nc[1] - 1)
        cz = min(int(tgt[p, 2] / cl[2]), nc[2] - 1)
        sp = self_index[p]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for ox in range(-1, 2):
            ux = cx + ox
            ix = ux % nc[0]
            tx = tgt[p, 0] - ((ux - ix) // nc[0]) * box[0]
            for oy in range(-1, 2):
                uy = cy + oy
                iy = uy % nc[1]
                ty = tgt[p, 1] - ((uy - iy) // nc[1]) * box[1]
                for oz in range(-1, 2):
                    uz = cz + oz
                    iz = uz % nc[2]
                    tz = tgt[p, 2] - ((uz - iz) // nc[2]) * box[2]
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
                        u = xi * r * inv_dx
                        i = int(u)
                        t = u - i
                        tp1 = t + 1.0
                        tm1 = t - 1.0
                        tm2 = t - 2.0
                        w0 = -t * tm1 * tm2 / 6.0
                        w1 = tp1 * tm1 * tm2 * 0.5
                        w2 = -tp1 * t * tm2 * 0.5
                        w3 = tp1 * t * tm1 / 6.0
                        e1 = w0 * tab[i, 0] + w1 * tab[i + 1, 0] + w2 * tab[i + 2, 0] + w3 * tab[i + 3, 0]
                        e2 = w0 * tab[i, 1] + w1 * tab[i + 1, 1] + w2 * tab[i + 2, 1] + w3 * tab[i + 3, 1]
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


@njit(parallel=True, cache=True, error_model="numpy")
def _window_kernel(pts, h, n, a, start, w):
    """Fill start (N,3) with each point's first grid index (mod n) and w (N,3,P) with exp(-a d^2).

    pts (N,3) wrapped into [0, L); grid node i of axis d sits at i h_d; the P nodes used are
    those with (i h_d - x_d)/h_d in (-P/2, P/2].
    """
    P = w.shape[2]
    for p in prange(pts.shape[0]):
        for d in range(3):
            x = pts[p, d]
            i0 = int(math.floor(x / h[d] - 0.5 * P)) + 1
            for j in range(P):
                dist = (i0 + j) * h[d] - x
                w[p, d, j] = math.exp(-a * dist * dist)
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


# --------------------------------------------------------------------------------------
# direct sum
# --------------------------------------------------------------------------------------
class DirectSum:
    """O(M P) sum with the Green object's own G: nearest-image S plus tabulated R (Periodic), or S (FreeSpace)."""

    def __init__(self, green: greens.Green):
        """Wrap a greens.Periodic (table R) or greens.FreeSpace object."""
        self.green = green
        self.periodic = bool(green.periodic)
        if self.periodic:
            self.box = np.asarray(green.box, dtype=np.float64).copy()
            self._vals = green.table.vals
            self._h = np.ascontiguousarray(green.table.h, dtype=np.float64)
            r0 = np.empty(6)
            remainder_eval(self._vals, self._h, 0.0, 0.0, 0.0, r0)
            self.r0 = r0                      # packed R(0) (1/length)
        else:
            self.box = None
            self._vals = np.zeros((4, 4, 4, 6))
            self._h = np.ones(3)
            self.r0 = np.zeros(6)
        self.last_timings: dict = {}

    def evaluate(self, src, F, tgt, self_index=None) -> np.ndarray:
        """Return u (P,3) = sum_m G(t_p - s_m) F_m for sources src (M,3), forces F (M,3), targets tgt (P,3)."""
        t0 = time.perf_counter()
        src, F, tgt, s = _inputs(src, F, tgt, self_index, self.box)
        out = np.empty((len(tgt), 3))
        box = self.box if self.periodic else np.ones(3)
        _direct_kernel(tgt, src, F, s, box, self.periodic, self._vals, self._h, self.r0, out)
        self.last_timings = {"total_s": time.perf_counter() - t0}
        return out

    def describe(self) -> dict:
        """Return a JSON-ready description (method, Green, table) for summary.json."""
        d = {"method": "direct", "periodic": self.periodic}
        if self.periodic:
            d["box"] = self.box.tolist()
            d["ewald"] = self.green.params.to_dict()
            d["table"] = self.green.table.summary()
        return d


# --------------------------------------------------------------------------------------
# spectral Ewald: error model and parameter choice
# --------------------------------------------------------------------------------------
_TAILS: dict = {}


def _tail_integrals():
    """Return (x, log I_R(x), log I_K(x)): the tail integrals of the real / wave truncation errors.

    I_R(alpha) = int_alpha^inf (3 E1^2 + 2 E1 E2 + E2^2) dx   (|x J^I|_F^2 at x = xi r)
    I_K(beta)  = int_beta^inf (1 + t^2 + 2 t^4)^2 exp(-2 t^2) / t^2 dt
    """
    if not _TAILS:
        x = np.linspace(0.05, 16.0, 32001)
        e1, e2 = greens._e12(x)
        fr = 3 * e1 * e1 + 2 * e1 * e2 + e2 * e2
        fk = (1 + x * x + 2 * x ** 4) ** 2 * np.exp(-2 * x * x) / (x * x)
        out = []
        for f in (fr, fk):
            seg = 0.5 * (f[1:] + f[:-1]) * np.diff(x)
            tail = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])
            tail[-1] = tail[-2] * 1e-3      # beyond the range: negligible, keep log finite
            out.append(np.log(np.maximum(tail, 1e-300)))
        _TAILS["v"] = (x, out[0], out[1])
    return _TAILS["v"]


def _solve_tail(log_i: np.ndarray, x: np.ndarray, target: float) -> float:
    """Return the x where the decreasing tail integral exp(log_i) falls to target."""
    lt = math.log(max(target, 1e-300))
    if lt >= log_i[0]:
        return float(x[0])
    return float(np.interp(lt, log_i[::-1], x[::-1]))


def periodic_rms2(box) -> float:
    """Return sigma^2 = (1/V) int_cell |J^E|_F^2 dV (1/length^2), by Parseval: (128 pi^2/V^2) sum_k 1/k^4."""
    L = np.asarray(box, dtype=float)
    V = float(np.prod(L))
    K = 2 * math.pi * 24 / float(L.min())
    n = np.floor(K * L / (2 * math.pi)).astype(int)
    ax = [2 * math.pi * np.arange(-n[d], n[d] + 1) / L[d] for d in range(3)]
    k2 = ax[0][:, None, None] ** 2 + ax[1][None, :, None] ** 2 + ax[2][None, None, :] ** 2
    k2 = k2[(k2 > 0) & (k2 < K * K)]
    return 128 * math.pi ** 2 / V ** 2 * (float(np.sum(1.0 / k2 ** 2)) + V / (2 * math.pi ** 2 * K))


def _real_tail_mean(alpha: float, xi: float) -> float:
    """Return tau = (1/3) tr int_{r > rc} J^I dV (length^2): the mean the truncated real sum misses."""
    def f(x):
        e = _TWO_OVER_SQRTPI * x * math.exp(-x * x)
        return x * ((4.0 / 3.0) * math.erfc(x) + e * (4.0 * x * x / 3.0 - 8.0 / 3.0))
    val, _ = integrate.quad(f, alpha, alpha + 12.0, limit=200)
    return 4 * math.pi / xi ** 2 * val


# Error model of the Gaussian window exp(-a |x|^2) on P nodes per axis (grid spacing h_d, mode
# cut-off kc, the two windows together supply exp(-k^2/(2a)) of the Ewald factor exp(-k^2/(4 xi^2))):
#   truncation at |x_d| = P h_d / 2:  error ~ exp(-a (P h_min / 2)^2)
#   aliasing of mode k by k - 2 pi/h_d: relative exp(-(pi/h_d)(pi/h_d - k)/a) times the mode's own
#   weight exp(-k^2/(4 xi^2)), worst over 0 <= k < kc (the two couple when the grid barely
#   resolves kc, which is why a modest oversampling of the grid lowers P).
# The window error is estimated as (P + 2) exp(-E), E the smaller exponent, relative to sigma:
# the prefactor bounds the measured ratio (max-norm error / max |u|) / exp(-E) = 1.4 .. 14 over
# P = 4..16, oversampling 1..2, tol 1e-3..1e-9, boxes 20^3 and 175x50x50 (benchmarks/cell_sums.py
# --calibrate, real and wave truncations made negligible); it grows ~ P without oversampling.
# Share of tol given to each of the three (independent) error terms. The RMS estimates are
# within a factor ~2 of the measured max-norm ratio max|u - u_ref| / max|u_ref| for random
# configurations (max err / RMS err and max|u| / RMS|u| are both ~3; benchmarks/cell_sums.py).
_PART = 0.2
# grid oversampling factors tried by the cost model (grid Nyquist / kc)
_OVERSAMPLING = (1.0, 1.25, 1.5, 2.0)
_MAX_SUPPORT = 24
# Cost model (seconds, 2-core VM): real space per target / visited candidate pair / accepted
# pair, window (spread + gather) per point, component and node (+ a per-point overhead counted
# in nodes), FFT per node per log2(nodes) per transform (6 transforms). Fitted to component
# timings (175x50x50 and 20^3, N = 2000 / 8000, tol 1e-4 / 1e-7, xi x 1, 1.6, 2.5) on a loaded
# machine, then scaled by 0.3 to quiet-machine timings. benchmarks/results/cell_sums.txt
# (calibration 2): measured / model 0.7-1.6 per component; the chosen xi is the fastest of
# xi x (0.7, 1, 1.6) or within 5% of it. Only the ratios matter for the choice of xi.
_C_TGT = 6e-7
_C_CAND = 1.5e-9
_C_PAIR = 1.8e-8
_C_WIN = 4.2e-10
_WIN_OVERHEAD = 600
_C_FFT = 6.6e-10


# Spacing of the E1, E2 table of the real-space kernel: 4-point Lagrange at dx = 1/1024 is
# accurate to 2.5e-12 absolute (E1, E2 <= 1), ~1e-13 of max |u| in the tests: far below any tol
# this module is meant for (>= 1e-10).
_JTAB_INV_DX = 1024.0
_A_GRID = np.geomspace(1e-3, 1e3, 1401)     # candidate a h_min^2 (log step 1%)


def _alias_exponent(a: np.ndarray, h: np.ndarray, xi: float, kc: float) -> np.ndarray:
    """Return the worst aliasing exponent min_d min_{0<=k<kc} k^2/(4 xi^2) + kn_d (kn_d - k)/a, kn_d = pi/h_d."""
    out = np.full(a.shape, np.inf)
    for hd in h:
        kn = math.pi / float(hd)
        k = np.minimum(2 * xi * xi * kn / a, kc)      # the minimiser over k
        out = np.minimum(out, k * k / (4 * xi * xi) + kn * (kn - k) / a)
    return out


def _window_choice(h: np.ndarray, xi: float, kc: float, eps: float,
                   support: int | None = None) -> tuple[int, float, float]:
    """Return (P, a, E): the smallest support P (or the given one) with (P + 2) exp(-E) <= eps.

    E(P, a) = min(a (P h_min/2)^2, aliasing exponent(a)) is the window error exponent (see
    the model above); a is the maximiser of E for that P on a 1% grid.
    """
    hmin = float(h.min())
    a = _A_GRID / hmin ** 2
    alias = _alias_exponent(a, h, xi, kc)
    Ps = np.arange(3, _MAX_SUPPORT + 1) if support is None else np.array([int(support)])
    E = np.minimum(a[None, :] * (Ps[:, None] * hmin / 2) ** 2, alias[None, :])
    j = np.argmax(E, axis=1)
    Eb = E[np.arange(len(Ps)), j]
    ok = np.nonzero((Ps + 2) * np.exp(-Eb) <= eps)[0]
    i = int(ok[0]) if len(ok) else len(Ps) - 1
    return int(Ps[i]), float(a[j[i]]), float(Eb[i])


def periodic_rms2_cached(box) -> float:
    """Return periodic_rms2(box), memoised per box."""
    key = tuple(float(v) for v in box)
    if key not in _SIGMA2:
        _SIGMA2[key] = periodic_rms2(key)
    return _SIGMA2[key]


_SIGMA2: dict = {}


@dataclass(frozen=True)
class _MeshParams:
    """Parameters of the spectral Ewald sum (lengths in a)."""

    box: tuple
    tol: float
    xi: float            # Ewald splitting parameter (1/length)
    rc: float            # real-space cut-off (length)
    kc: float            # wave-number cut-off (1/length); modes with |k| >= kc are dropped
    grid: tuple          # FFT grid (nx, ny, nz)
    oversampling: float  # requested grid Nyquist / kc
    support: int         # Gaussian window: P nodes per axis
    a: float             # window exp(-a |x|^2) (1/length^2)
    m: float             # window truncation point in standard deviations: sqrt(2 a) P h_min / 2
    eta: float           # 2 xi^2 / a (Lindbo-Tornberg's shape parameter)
    sigma: float         # RMS of J^E over the cell (1/length), the error unit
    err_real: float      # a priori RMS error estimates / sigma
    err_wave: float
    err_window: float
    cost_model_s: float  # predicted time for the hinted sizes
    n_src_hint: int
    n_tgt_hint: int


def cost_parts(box, rc: float, grid, P: int, n_src: int, n_tgt: int, counts=None,
               fixed_sources: bool = False) -> tuple[float, float, float]:
    """Return the cost model's (real space, window, FFT) times (s) (see the constants).

    counts: None for uniform points, else (candidates, pairs) per target measured for this rc
    (scaled to n_src sources). fixed_sources: the sources' spreading and the FFTs are paid once
    (EwaldMeshSum.prepare), so only the targets' real space and gather count.
    """
    L = np.asarray(box, dtype=float)
    V = float(np.prod(L))
    nc = np.maximum(np.floor(L / rc), 1)
    if counts is None:
        cand = n_src / V * float(np.prod(3 * L / nc))      # 27 cells are visited
        pairs = n_src / V * 4 * math.pi / 3 * rc ** 3
    else:
        cand, pairs = counts
    real = n_tgt * (_C_TGT + _C_CAND * cand + _C_PAIR * pairs)
    if fixed_sources:
        return real, _C_WIN * 3 * n_tgt * (P ** 3 + _WIN_OVERHEAD), 0.0
    window = _C_WIN * 3 * (n_src + n_tgt) * (P ** 3 + _WIN_OVERHEAD)
    ntot = float(np.prod(np.asarray(grid, dtype=float)))
    return real, window, _C_FFT * 6 * ntot * math.log2(ntot)


def _grid_size(kc: float, L: float, P: int, over: float = 1.0) -> int:
    """Return the FFT size for one axis: Nyquist >= over * kc and above every mode |k| < kc, >= P + 2."""
    nmax = math.floor(kc * L / (2 * math.pi))
    return int(sfft.next_fast_len(max(2 * nmax + 2, math.ceil(over * kc * L / math.pi), P + 2), real=True))


def _mesh_params(box, tol: float, xi: float | None, n_src: int, n_tgt: int,
                 support: int | None = None, over: float | None = None,
                 parts: tuple | None = None, counts=None, fixed_sources: bool = False,
                 max_grid: float = 2 ** 27) -> _MeshParams:
    """Return the mesh parameters meeting tol: xi and oversampling by the cost model unless given.

    counts: None, or a callable rc -> (candidates, pairs) per target measured on representative
    points (cost_parts); fixed_sources: cost of prepared sums (see cost_parts); max_grid: node cap.
    """
    counter = counts
    L = np.asarray(box, dtype=float)
    V = float(np.prod(L))
    sigma2 = periodic_rms2_cached(L)
    x, lir, lik = _tail_integrals()
    pr, pk, pw = (_PART, _PART, _PART) if parts is None else parts

    def setup(xi_, ov):
        # eps_R^2 = 4 pi I_R(alpha) / (xi V sigma^2), eps_K^2 = 32 I_K(beta) / (xi V sigma^2)
        alpha = _solve_tail(lir, x, (pr * tol) ** 2 * xi_ * V * sigma2 / (4 * math.pi))
        beta = _solve_tail(lik, x, (pk * tol) ** 2 * xi_ * V * sigma2 / 32.0)
        rc = alpha / xi_
        kc = 2 * xi_ * beta
        n = np.array([_grid_size(kc, float(Lk), 0, ov) for Lk in L])
        P, a, E = _window_choice(L / n, xi_, kc, pw * tol, support)
        if np.any(n < P + 2):
            n = np.array([_grid_size(kc, float(Lk), P, ov) for Lk in L])
            P, a, E = _window_choice(L / n, xi_, kc, pw * tol, P)
        return alpha, beta, rc, kc, tuple(int(v) for v in n), P, a, E

    memo: dict = {}

    def cost(rc, n, P):
        if counter is not None and rc not in memo:
            memo[rc] = counter(rc)
        return sum(cost_parts(L, rc, n, P, n_src, n_tgt, memo.get(rc), fixed_sources))

    overs = _OVERSAMPLING if over is None else (float(over),)
    if xi is None:
        a0 = _solve_tail(lir, x, (pr * tol) ** 2 * V * sigma2 / (4 * math.pi))  # alpha at xi = 1
        lo = 2.0 * a0 / float(L.min()) * 0.7
        xis = lo * np.geomspace(1.0, 40.0, 49)
    else:
        xis = [float(xi)]
    best = None
    for ov in overs:
        for xi_ in xis:
            s = setup(float(xi_), ov)
            rc, n, P = s[2], s[4], s[5]
            if rc > 0.5 * float(L.min()) or np.prod(np.asarray(n, float)) > max_grid:
                continue
            c = cost(rc, n, P)
            if best is None or c < best[0]:
                best = (c, float(xi_), ov, s)
    if best is None:
        raise ValueError(f"EwaldMeshSum: no feasible parameters for box {tuple(L)}, tol {tol}, xi {xi} "
                         f"(rc must be <= min(L)/2 and the grid below {max_grid:g} nodes)")
    c, xi, ov, (alpha, beta, rc, kc, n, P, a, E) = best
    hmin = float(np.min(L / np.asarray(n)))
    er = math.sqrt(4 * math.pi * math.exp(_interp(lir, x, alpha)) / (xi * V * sigma2))
    ek = math.sqrt(32 * math.exp(_interp(lik, x, beta)) / (xi * V * sigma2))
    return _MeshParams(box=tuple(float(v) for v in L), tol=float(tol), xi=xi, rc=float(rc),
                       kc=float(kc), grid=n, oversampling=float(ov), support=int(P), a=float(a),
                       m=float(math.sqrt(2 * a) * P * hmin / 2), eta=float(2 * xi * xi / a),
                       sigma=math.sqrt(sigma2), err_real=er, err_wave=ek,
                       err_window=float((P + 2) * math.exp(-E)), cost_model_s=float(c),
                       n_src_hint=int(n_src), n_tgt_hint=int(n_tgt))


def _interp(log_i, x, v):
    """Return log I at v by linear interpolation of the tail table."""
    return float(np.interp(v, x, log_i))


def _real_images_diag0(box: np.ndarray, xi: float, radius: float) -> np.ndarray:
    """Return the diagonal (3,) of sum_{0 < |b| < radius} J^I(b) over lattice vectors b (1/length)."""
    b = greens._lattice(np.asarray(box, dtype=float), radius)
    d2 = np.einsum("ij,ij->i", b, b)
    b, d2 = b[d2 > 0], d2[d2 > 0]
    d = np.sqrt(d2)
    e1, e2 = greens._e12(xi * d)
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
    """Beenakker split J^E = J^I (cell list, r < rc) + J^II (Gaussian spectral Ewald on an FFT grid).

    Repeated calls with the same source points (new forces) reuse the per-source work (window
    weights, spreading order, cell list); prepare(src, F) fixes the forces too, after which
    evaluate_prepared(prep, tgt) costs only the real-space sum and the gather.
    """

    _PLAN_CACHE = 2      # source sets whose plans are kept

    def __init__(self, box, tol: float, xi: float | None = None, *, n_src_hint: int = 1000,
                 n_tgt_hint: int = 1000, support: int | None = None, over: float | None = None,
                 parts: tuple | None = None, fixed_sources: bool = False,
                 max_grid: float | None = None):
        """Choose xi (cost model for the hinted sizes), rc, kc, grid and window for tol; precompute k-space weights.

        support, over and parts override the window support P, the grid oversampling and
        the (real, wave, window) shares of tol (calibration and benchmarks only).
        fixed_sources=True: tune for prepare() / evaluate_prepared (spreading and FFTs
        paid once: small rc, fine grid, capped at max_grid nodes, default 2^21 = 50 MB of
        velocity grid; else 2^27).
        """
        t0 = time.perf_counter()
        if not (0 < tol < 1):
            raise ValueError(f"tol must be in (0, 1), got {tol!r}")
        self.box = np.asarray(box, dtype=np.float64).reshape(3).copy()
        if np.any(self.box <= 0):
            raise ValueError(f"box must be 3 positive lengths, got {box!r}")
        if max_grid is None:
            max_grid = 2 ** 21 if fixed_sources else 2 ** 27
        p = _mesh_params(self.box, tol, xi, int(n_src_hint), int(n_tgt_hint), support, over, parts,
                         None, bool(fixed_sources), float(max_grid))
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
        cg = (p.a / math.pi) ** 1.5
        h3 = V / float(np.prod(n))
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
        self._jtab = np.ascontiguousarray(np.stack(greens._e12(x), axis=-1))
        # cell list geometry
        nc = np.maximum(np.floor(L / p.rc).astype(np.int64), 1)
        self._nc = nc
        self._cl = L / nc
        # planes in an interleaved order so that the static prange chunks share clustered work
        self._plane_order = np.ascontiguousarray(
            np.argsort(np.arange(n[0]) % 16, kind="stable").astype(np.int64))
        self._plans: list = []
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
        _window_kernel(sw, self._h, n, self.params.a, start, w)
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

    def _real(self, pl: "_SourcePlan", Fr: np.ndarray, tw: np.ndarray, s: np.ndarray, out: np.ndarray) -> None:
        """Write the real-space sum at wrapped targets tw into out (forces Fr in the plan's cell order)."""
        p = self.params
        _real_kernel(tw, pl.sx, pl.sy, pl.sz, Fr, pl.order, pl.cstart, self._nc, self._cl,
                     self.box, p.xi, p.rc ** 2, s, self._d0, self._jtab, _JTAB_INV_DX, out)

    def _spread_fft(self, pl: "_SourcePlan", F: np.ndarray) -> np.ndarray:
        """Return the velocity grid (3,nx,ny,nz): F spread with the plan's windows, FFT, k-space tensor, inverse FFT."""
        t0 = time.perf_counter()
        n = self._n
        Fs = np.ascontiguousarray(F[pl.morder])
        grid = np.zeros((3, int(n[0]), int(n[1]), int(n[2])))
        _spread_kernel(pl.start, pl.w, Fs, pl.bucket, self._plane_order, grid)
        self._spread_time = time.perf_counter() - t0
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
        _window_kernel(tw, self._h, self._n, self.params.a, tstart, tw_w)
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


# --------------------------------------------------------------------------------------
# choice
# --------------------------------------------------------------------------------------
# Below this many (source, target) pairs DirectSum is faster than EwaldMeshSum: measured by
# benchmarks/cell_sums.py part (ii) (paper box, targets = sources, both in the same run): the
# time curves cross at N ~ 175 (3.1e4 pairs) for tol 1e-4 and N ~ 179 (3.2e4 pairs) for tol
# 1e-6 (benchmarks/results/cell_sums.txt; an earlier run gave 194 / 183). Below N ~ 500 the
# mesh costs a fixed ~5 ms; DirectSum costs ~0.2 us per pair and more with tables beyond cache.
CROSSOVER_PAIRS = 3.2e4


def make_point_sum(green: greens.Green, tol: float, n_src_hint: int, n_tgt_hint: int):
    """Return DirectSum or EwaldMeshSum, whichever is faster for n_src_hint x n_tgt_hint pairs.

    FreeSpace always gets DirectSum. For Periodic, DirectSum is used below CROSSOVER_PAIRS
    pairs only if the Green's remainder table is at least as accurate as tol.
    """
    if not green.periodic:
        return DirectSum(green)
    pairs = float(n_src_hint) * float(n_tgt_hint)
    if pairs < CROSSOVER_PAIRS and green.table.tol <= tol:
        return DirectSum(green)
    return EwaldMeshSum(green.box, tol, n_src_hint=n_src_hint, n_tgt_hint=n_tgt_hint)

"""Free-space and triply periodic Stokeslets (Beenakker's Ewald sum) and the tabulated periodic remainder.

Conventions (docs/design.md): every Green's function here is the Stokeslet WITHOUT the
1/(8 pi mu) prefactor, G(r) = I/|r| + r r^T/|r|^3. The periodic one is Beenakker's J^E
(seed paper eqs 2.2-2.7) with the k = 0 term omitted, i.e. the zero-mean periodic Stokeslet.

Accuracy is always stated as an absolute error in G in units of `g_scale(box) = 2/min(L)`,
the spectral norm of the free-space Stokeslet at distance min(L) ("|G| at distance ~L").

Symmetric 3x3 tensors are packed as 6 components in the order (xx, yy, zz, xy, xz, yz).
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit, prange

from pbem.bem.ewald import (_TWO_OVER_SQRTPI, EwaldParams, _real_err_density, _real_error,
                            _recip_error, _solve_decay, choose_ewald, g_scale, paper_ewald)
from pbem.parameters import EWALD_TOL

# Below xi*r = 1 the closed form of J^I - S loses digits to cancellation (E2 - 1 = O(x^3)),
# so a power series is used there; 24 terms reach 1e-23 at x = 1.
_SERIES_X = 1.0
_SERIES_TERMS = 24
_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


# --------------------------------------------------------------------------------------
# free-space Stokeslet
# --------------------------------------------------------------------------------------
def stokeslet(r: np.ndarray) -> np.ndarray:
    """Return the free-space Stokeslet I/|r| + r r^T/|r|^3 (1/length), shape (...,3) -> (...,3,3)."""
    r = np.asarray(r, dtype=float)
    d = np.sqrt(np.einsum("...i,...i->...", r, r))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        out = (inv ** 3)[..., None, None] * r[..., :, None] * r[..., None, :]
    out += inv[..., None, None] * np.eye(3)
    return out


@njit(cache=True, error_model="numpy")
def stokeslet_eval(rx, ry, rz, out):
    """Fill out[0:6] with the free-space Stokeslet (xx,yy,zz,xy,xz,yz) at r = (rx,ry,rz) != 0 (1/length)."""
    r2 = rx * rx + ry * ry + rz * rz
    inv = 1.0 / math.sqrt(r2)
    inv3 = inv / r2
    out[0] = inv + rx * rx * inv3
    out[1] = inv + ry * ry * inv3
    out[2] = inv + rz * rz * inv3
    out[3] = rx * ry * inv3
    out[4] = rx * rz * inv3
    out[5] = ry * rz * inv3


def minimum_image(r: np.ndarray, box) -> np.ndarray:
    """Return r (..., 3) shifted by lattice vectors into [-L_k/2, L_k/2] per axis of box (3,).

    The one minimum image of separations in numpy (the compiled kernels' scalar twin is
    cells.periodic.wrap). An axis whose period is 0 or None is not periodic, and box None
    none (for the cells, which do not wrap in x: box (0, Ly, Lz)).
    """
    r = np.asarray(r, dtype=float)
    if box is None:
        return r.copy()
    L = np.array([float(v) if v else 0.0 for v in box])
    if np.all(L > 0):
        return r - L * np.round(r / L)
    Ls = np.where(L > 0, L, 1.0)
    return np.where(L > 0, r - Ls * np.round(r / Ls), r)


def _unpack6(v6: np.ndarray) -> np.ndarray:
    """Return the symmetric (...,3,3) tensor from packed (...,6) components."""
    out = np.empty(v6.shape[:-1] + (3, 3))
    for c, (a, b) in enumerate(_PAIRS):
        out[..., a, b] = v6[..., c]
        out[..., b, a] = v6[..., c]
    return out


# direct Beenakker sum
# --------------------------------------------------------------------------------------
@njit(cache=True, error_model="numpy")
def _self_coeffs(r, xi):
    """Return (A, B) with J^I(r) - S(r) = A I + B r r^T at distance r (1/length, 1/length^3)."""
    x = xi * r
    if x < _SERIES_X:
        # (E1 - 1)/x = c sum_n (-1)^(n+1)/n! (1/(2n+1) + 2n + 3) x^(2n)
        # (E2 - 1)/x^3 = c sum_(m>=1) (-1)^m/m! (2m + 1 - 1/(2m+1)) x^(2m-2),  c = 2/sqrt(pi)
        x2 = x * x
        t = 1.0                   # (-1)^n x^(2n) / n!
        f1 = 0.0
        f2 = 0.0
        for n in range(_SERIES_TERMS):
            m = n + 1
            f1 -= t * (1.0 / (2 * n + 1) + 2 * n + 3)
            f2 -= t / m * (2 * m + 1 - 1.0 / (2 * m + 1))
            t *= -x2 / m
        return xi * _TWO_OVER_SQRTPI * f1, xi ** 3 * _TWO_OVER_SQRTPI * f2
    e = _TWO_OVER_SQRTPI * x * math.exp(-x * x)
    erf = math.erf(x)
    return (-erf + e * (2 * x * x - 3)) / r, (-erf + e * (1 - 2 * x * x)) / (r * r * r)


@njit(cache=True, inline="always", error_model="numpy")
def _ewald_point(x, y, z, images, rc2, xi, kvec, kcoef, subtract_self):
    """Return the packed Ewald sum (6-tuple, 1/length) at (x, y, z): images (M,3+) within rc2, waves kvec (P,3+).

    kcoef (P,6) already holds (8 pi/V) g(k)/k^2 (I - k k/k^2) times 2 for the omitted -k.
    With subtract_self the image b = 0 contributes J^I - S (finite at r = 0) instead of J^I.
    """
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    a3 = 0.0
    a4 = 0.0
    a5 = 0.0
    for m in range(images.shape[0]):
        bx = images[m, 0]
        by = images[m, 1]
        bz = images[m, 2]
        dx = x - bx
        dy = y - by
        dz = z - bz
        d2 = dx * dx + dy * dy + dz * dz
        is_self = subtract_self and bx == 0.0 and by == 0.0 and bz == 0.0
        if d2 >= rc2 and not is_self:      # -S of the own image is never truncated
            continue
        d = math.sqrt(d2)
        if is_self:
            A, B = _self_coeffs(d, xi)
        else:
            u = xi * d
            e = _TWO_OVER_SQRTPI * u * math.exp(-u * u)
            ec = math.erfc(u)
            A = (ec + e * (2 * u * u - 3)) / d
            B = (ec + e * (1 - 2 * u * u)) / (d2 * d)
        a0 += A + B * dx * dx
        a1 += A + B * dy * dy
        a2 += A + B * dz * dz
        a3 += B * dx * dy
        a4 += B * dx * dz
        a5 += B * dy * dz
    for q in range(kvec.shape[0]):
        c = math.cos(kvec[q, 0] * x + kvec[q, 1] * y + kvec[q, 2] * z)
        a0 += kcoef[q, 0] * c
        a1 += kcoef[q, 1] * c
        a2 += kcoef[q, 2] * c
        a3 += kcoef[q, 3] * c
        a4 += kcoef[q, 4] * c
        a5 += kcoef[q, 5] * c
    return a0, a1, a2, a3, a4, a5


@njit(parallel=True, cache=True, error_model="numpy")
def _ewald_kernel(pts, images, rc2, xi, kvec, kcoef, subtract_self, out):
    """Fill out (N,6) with the Ewald sum (_ewald_point) at pts (N,3): images (M,3) within rc2, waves kvec (P,3)."""
    for p in prange(pts.shape[0]):
        a0, a1, a2, a3, a4, a5 = _ewald_point(pts[p, 0], pts[p, 1], pts[p, 2], images, rc2, xi,
                                              kvec, kcoef, subtract_self)
        out[p, 0] = a0
        out[p, 1] = a1
        out[p, 2] = a2
        out[p, 3] = a3
        out[p, 4] = a4
        out[p, 5] = a5


def _lattice(box: np.ndarray, radius: float | None, half_range: int | None = None) -> np.ndarray:
    """Return lattice vectors (M,3): all with |b| < radius, or all with indices in [-half_range, half_range]."""
    if half_range is not None:
        n = np.full(3, int(half_range))
    else:
        n = np.ceil(radius / box).astype(int)
    ax = [np.arange(-n[k], n[k] + 1) * box[k] for k in range(3)]
    b = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)
    if half_range is None:
        b = b[np.einsum("ij,ij->i", b, b) < radius * radius]
    return np.ascontiguousarray(b)


def _wave_weight(k2: np.ndarray, xi: float, volume: float) -> np.ndarray:
    """Return (8 pi/V) g(k)/k^2 with g = (1 + k^2/4xi^2 + k^4/8xi^4) exp(-k^2/4xi^2) (length^2/length^3)."""
    u = k2 / (4.0 * xi * xi)
    return 8.0 * math.pi / volume * (1.0 + u + 2.0 * u * u) * np.exp(-u) / k2


def _wave_half(p: EwaldParams) -> tuple[np.ndarray, np.ndarray]:
    """Return wave vectors of one half-space (P,3) and their packed coefficients (P,6), -k folded in."""
    L = np.asarray(p.box)
    if p.mode == "paper":
        n = np.full(3, p.images)
    else:
        n = np.floor(p.kc * L / (2 * math.pi)).astype(int)
    m = np.stack(np.meshgrid(*[np.arange(-n[k], n[k] + 1) for k in range(3)], indexing="ij"),
                 axis=-1).reshape(-1, 3)
    half = (m[:, 0] > 0) | ((m[:, 0] == 0) & (m[:, 1] > 0)) | ((m[:, 0] == 0) & (m[:, 1] == 0) & (m[:, 2] > 0))
    k = 2 * math.pi * m[half] / L
    k2 = np.einsum("ij,ij->i", k, k)
    if p.mode == "tol":
        keep = k2 < p.kc ** 2
        k, k2 = k[keep], k2[keep]
    w = 2.0 * _wave_weight(k2, p.xi, p.volume)
    coef = np.empty((len(k), 6))
    for c, (a, b) in enumerate(_PAIRS):
        coef[:, c] = w * ((a == b) - k[:, a] * k[:, b] / k2)
    return np.ascontiguousarray(k), coef


def _ewald_sum6(r: np.ndarray, p: EwaldParams, subtract_self: bool) -> np.ndarray:
    """Return the packed (N,6) Ewald sum at points r (N,3) without wrapping r."""
    L = np.asarray(p.box)
    r = np.ascontiguousarray(r, dtype=float).reshape(-1, 3)
    if p.mode == "paper":
        images = _lattice(L, None, p.images)
        rc2 = math.inf
    else:
        # every image within rc of some point of r lies within rc + max|r| of the origin
        rmax = float(np.sqrt(np.max(np.einsum("ij,ij->i", r, r)))) if len(r) else 0.0
        images = _lattice(L, p.rc + rmax)
        rc2 = p.rc ** 2
    kvec, kcoef = _wave_half(p)
    out = np.empty((len(r), 6))
    _ewald_kernel(r, images, rc2, p.xi, kvec, kcoef, subtract_self, out)
    return out


def ewald_direct(r: np.ndarray, p: EwaldParams, wrap: bool = True) -> np.ndarray:
    """Return Beenakker's periodic Stokeslet J^E(r) by direct summation, shape (...,3) -> (...,3,3).

    With wrap (default) r is first reduced to its minimum image (J^E is lattice periodic);
    wrap=False sums the images around r as given (used to test periodicity itself).
    """
    r = np.asarray(r, dtype=float)
    shape = r.shape[:-1]
    rr = minimum_image(r, p.box) if wrap else r
    return _unpack6(_ewald_sum6(rr.reshape(-1, 3), p, False)).reshape(shape + (3, 3))


def remainder_direct(r: np.ndarray, p: EwaldParams) -> np.ndarray:
    """Return R(r) = J^E(r) - S(r) with S the Stokeslet of r itself, finite at r = 0, (...,3) -> (...,3,3)."""
    r = np.asarray(r, dtype=float)
    shape = r.shape[:-1]
    return _unpack6(_ewald_sum6(r.reshape(-1, 3), p, True)).reshape(shape + (3, 3))


# --------------------------------------------------------------------------------------
# remainder table
# --------------------------------------------------------------------------------------
# The interpolation is written out as straight-line code (tuples, no loops, no arrays) so
# numba emits allocation-free fused multiply-adds; it is ~2x faster than nested loops.
@njit(cache=True, inline="always")
def _lagrange4(u, i):
    """Return the 4 cubic Lagrange weights for nodes i-1..i+2 at fractional index u (t = u - i)."""
    t = u - i
    tp1 = t + 1.0
    tm1 = t - 1.0
    tm2 = t - 2.0
    return -t * tm1 * tm2 / 6.0, tp1 * tm1 * tm2 * 0.5, -tp1 * t * tm2 * 0.5, tp1 * t * tm1 / 6.0


@njit(cache=True, inline="always", fastmath={"contract"})
def _line(v, i, j, k, w):
    """Return the 6 packed components interpolated along z over nodes k..k+3 of row (i, j)."""
    w0, w1, w2, w3 = w
    return (w0 * v[i, j, k, 0] + w1 * v[i, j, k + 1, 0] + w2 * v[i, j, k + 2, 0] + w3 * v[i, j, k + 3, 0],
            w0 * v[i, j, k, 1] + w1 * v[i, j, k + 1, 1] + w2 * v[i, j, k + 2, 1] + w3 * v[i, j, k + 3, 1],
            w0 * v[i, j, k, 2] + w1 * v[i, j, k + 1, 2] + w2 * v[i, j, k + 2, 2] + w3 * v[i, j, k + 3, 2],
            w0 * v[i, j, k, 3] + w1 * v[i, j, k + 1, 3] + w2 * v[i, j, k + 2, 3] + w3 * v[i, j, k + 3, 3],
            w0 * v[i, j, k, 4] + w1 * v[i, j, k + 1, 4] + w2 * v[i, j, k + 2, 4] + w3 * v[i, j, k + 3, 4],
            w0 * v[i, j, k, 5] + w1 * v[i, j, k + 1, 5] + w2 * v[i, j, k + 2, 5] + w3 * v[i, j, k + 3, 5])


@njit(cache=True, inline="always", fastmath={"contract"})
def _mix4(w, a, b, c, d):
    """Return the weighted sum w0 a + w1 b + w2 c + w3 d of four packed 6-tuples."""
    w0, w1, w2, w3 = w
    return (w0 * a[0] + w1 * b[0] + w2 * c[0] + w3 * d[0], w0 * a[1] + w1 * b[1] + w2 * c[1] + w3 * d[1],
            w0 * a[2] + w1 * b[2] + w2 * c[2] + w3 * d[2], w0 * a[3] + w1 * b[3] + w2 * c[3] + w3 * d[3],
            w0 * a[4] + w1 * b[4] + w2 * c[4] + w3 * d[4], w0 * a[5] + w1 * b[5] + w2 * c[5] + w3 * d[5])


@njit(cache=True, inline="always", fastmath={"contract"})
def _plane(v, i, j, k, wy, wz):
    """Return the 6 packed components interpolated over the 4x4 (y, z) stencil of plane i."""
    return _mix4(wy, _line(v, i, j, k, wz), _line(v, i, j + 1, k, wz),
                 _line(v, i, j + 2, k, wz), _line(v, i, j + 3, k, wz))


@njit(cache=True, fastmath={"contract"}, error_model="numpy")
def _tricubic_eval(vals, h, rx, ry, rz, out):
    """Fill out[0:6] with R (xx,yy,zz,xy,xz,yz) at r by tricubic interpolation of the octant table.

    vals (nx,ny,nz,6) holds R at nodes ((i-1) h0, (j-1) h1, (k-1) h2); valid for
    |r_k| <= L_k/2 + margin_k. Off-diagonal components flip sign with the coordinates.
    """
    # node 0 sits at -h, so node i is at (i - 1) h; the stencil of u in [i, i+1) is i-1 .. i+2
    ux = abs(rx) / h[0] + 1.0
    uy = abs(ry) / h[1] + 1.0
    uz = abs(rz) / h[2] + 1.0
    ix = min(max(int(ux), 1), vals.shape[0] - 3)
    iy = min(max(int(uy), 1), vals.shape[1] - 3)
    iz = min(max(int(uz), 1), vals.shape[2] - 3)
    wy = _lagrange4(uy, iy)
    wz = _lagrange4(uz, iz)
    i = ix - 1
    j = iy - 1
    k = iz - 1
    s = _mix4(_lagrange4(ux, ix), _plane(vals, i, j, k, wy, wz), _plane(vals, i + 1, j, k, wy, wz),
              _plane(vals, i + 2, j, k, wy, wz), _plane(vals, i + 3, j, k, wy, wz))
    sx = 1.0 if rx >= 0.0 else -1.0
    sy = 1.0 if ry >= 0.0 else -1.0
    sz = 1.0 if rz >= 0.0 else -1.0
    out[0] = s[0]
    out[1] = s[1]
    out[2] = s[2]
    out[3] = sx * sy * s[3]
    out[4] = sx * sz * s[4]
    out[5] = sy * sz * s[5]


@njit(cache=True, inline="always")
def _lagrange_weight(t, j, p):
    """Return the weight of node j of the p-point Lagrange stencil (nodes at offsets j + 1 - p/2) at offset t."""
    g = p // 2 - 1
    w = 1.0
    for k in range(p):
        if k != j:
            w *= (t - (k - g)) / (j - k)
    return w


@njit(cache=True, inline="always")
def _weights8(t, p):
    """Return the p-point (p = 6 or 8) Lagrange weights at offset t in [0, 1) as an 8-tuple, zeros beyond p."""
    return (_lagrange_weight(t, 0, p), _lagrange_weight(t, 1, p), _lagrange_weight(t, 2, p),
            _lagrange_weight(t, 3, p), _lagrange_weight(t, 4, p), _lagrange_weight(t, 5, p),
            _lagrange_weight(t, 6, p) if p > 6 else 0.0, _lagrange_weight(t, 7, p) if p > 7 else 0.0)


@njit(cache=True, inline="always", fastmath={"contract"}, error_model="numpy")
def _lagrange_eval(vals, h, p, rx, ry, rz, out):
    """Fill out[0:6] with R at r by p-point (p = 6 or 8) Lagrange interpolation per axis of the octant table.

    vals (nx,ny,nz,6) holds R at nodes ((i-g) h0, (j-g) h1, (k-g) h2), g = p/2 - 1 ghost
    layers; the stencil of u in [i, i+1) is i-g .. i+p/2. Signs as in _tricubic_eval.
    Inlined where p is a constant, so that the stencil loops unroll.
    """
    m = p // 2
    g = m - 1
    ux = abs(rx) / h[0] + g
    uy = abs(ry) / h[1] + g
    uz = abs(rz) / h[2] + g
    ix = min(max(int(ux), g), vals.shape[0] - 1 - m)
    iy = min(max(int(uy), g), vals.shape[1] - 1 - m)
    iz = min(max(int(uz), g), vals.shape[2] - 1 - m)
    wx = _weights8(ux - ix, p)
    wy = _weights8(uy - iy, p)
    wz = _weights8(uz - iz, p)
    i0 = ix - g
    j0 = iy - g
    k0 = iz - g
    s0 = s1 = s2 = s3 = s4 = s5 = 0.0
    for a in range(p):
        q0 = q1 = q2 = q3 = q4 = q5 = 0.0
        for b in range(p):
            l0 = l1 = l2 = l3 = l4 = l5 = 0.0
            for c in range(p):
                w = wz[c]
                l0 += w * vals[i0 + a, j0 + b, k0 + c, 0]
                l1 += w * vals[i0 + a, j0 + b, k0 + c, 1]
                l2 += w * vals[i0 + a, j0 + b, k0 + c, 2]
                l3 += w * vals[i0 + a, j0 + b, k0 + c, 3]
                l4 += w * vals[i0 + a, j0 + b, k0 + c, 4]
                l5 += w * vals[i0 + a, j0 + b, k0 + c, 5]
            w = wy[b]
            q0 += w * l0
            q1 += w * l1
            q2 += w * l2
            q3 += w * l3
            q4 += w * l4
            q5 += w * l5
        w = wx[a]
        s0 += w * q0
        s1 += w * q1
        s2 += w * q2
        s3 += w * q3
        s4 += w * q4
        s5 += w * q5
    sx = 1.0 if rx >= 0.0 else -1.0
    sy = 1.0 if ry >= 0.0 else -1.0
    sz = 1.0 if rz >= 0.0 else -1.0
    out[0] = s0
    out[1] = s1
    out[2] = s2
    out[3] = sx * sy * s3
    out[4] = sx * sz * s4
    out[5] = sy * sz * s5


@njit(cache=True, error_model="numpy")
def _direct_eval(vals, h, rx, ry, rz, out):
    """Fill out[0:6] with R at r by the Ewald sum packed in (vals, h) (RemainderTable's direct mode).

    h = (0, 0, 0, 0, xi, rc^2, M, P); vals (M + 2P, 1, 1, 6): rows 0..M-1 the images (first 3),
    then P rows of wave coefficients, then P rows of wave vectors (first 3).
    """
    nm = int(h[6])
    nk = int(h[7])
    a = _ewald_point(rx, ry, rz, vals[:nm, 0, 0, :], h[5], h[4], vals[nm + nk:, 0, 0, :],
                     vals[nm:nm + nk, 0, 0, :], True)
    for c in range(6):
        out[c] = a[c]


@njit(cache=True, error_model="numpy")
def remainder_eval(vals, h, rx, ry, rz, out):
    """Fill out[0:6] with R (xx,yy,zz,xy,xz,yz) at r from a table's kernel arrays (vals, h).

    h (3,): tricubic table of spacing h (_tricubic_eval); h (4,) = (h0, h1, h2, p), p = 6 or 8:
    p-point Lagrange table (_lagrange_eval); h (8,) with h[3] = 0: the direct Ewald sum (_direct_eval).
    Valid for |r_k| <= L_k/2 + margin_k of the table.
    """
    if h.shape[0] == 3:
        _tricubic_eval(vals, h, rx, ry, rz, out)
    elif h[3] == 6.0:
        _lagrange_eval(vals, h, 6, rx, ry, rz, out)
    elif h[3] == 8.0:
        _lagrange_eval(vals, h, 8, rx, ry, rz, out)
    else:
        _direct_eval(vals, h, rx, ry, rz, out)


@njit(parallel=True, cache=True)
def _remainder_eval_many(vals, h, pts, out):
    """Fill out (N,6) with remainder_eval at each row of pts (N,3)."""
    for p in prange(pts.shape[0]):
        remainder_eval(vals, h, pts[p, 0], pts[p, 1], pts[p, 2], out[p])


def _wave_on_grid(axes, p: EwaldParams, kc: float | None, out: np.ndarray) -> None:
    """Add the wave-space sum on the tensor grid axes (3 1D arrays) to out (nx,ny,nz,6).

    Each packed coefficient has a definite parity in every k component, so summing over
    sign flips turns cos(k.r) into a product of cos/sin of k_x x, k_y y, k_z z: the sum
    becomes three small matrix products instead of one cosine per (node, k).
    """
    L = np.asarray(p.box)
    n = np.full(3, p.images) if p.mode == "paper" else np.floor(kc * L / (2 * math.pi)).astype(int)
    k1 = [2 * math.pi * np.arange(n[d] + 1) / L[d] for d in range(3)]
    K = np.meshgrid(*k1, indexing="ij")
    k2 = K[0] ** 2 + K[1] ** 2 + K[2] ** 2
    keep = k2 > 0 if p.mode == "paper" else (k2 > 0) & (k2 < kc * kc)
    mult = np.ones_like(k2)
    for d in range(3):            # m_d and -m_d both occur unless m_d = 0
        mult *= np.where(K[d] > 0, 2.0, 1.0)
    w = np.zeros_like(k2)
    w[keep] = mult[keep] * _wave_weight(k2[keep], p.xi, p.volume)
    k2s = np.where(keep, k2, 1.0)
    cos_ax = [np.cos(np.outer(axes[d], k1[d])) for d in range(3)]
    sin_ax = [np.sin(np.outer(axes[d], k1[d])) for d in range(3)]
    for c, (a, b) in enumerate(_PAIRS):
        coef = w * ((a == b) - K[a] * K[b] / k2s)
        F = [sin_ax[d] if (a == d) != (b == d) else cos_ax[d] for d in range(3)]
        t = np.tensordot(coef, F[2], axes=(2, 1))              # (mx, my, nz)
        t = np.matmul(F[1][None, :, :], t)                     # (mx, ny, nz)
        t = F[0] @ t.reshape(t.shape[0], -1)                   # (nx, ny*nz)
        sign = 1.0 if a == b else -1.0                         # sin*sin = -cos(sum) part
        out[..., c] += sign * t.reshape(out.shape[:3])


class TableTooLarge(ValueError):
    """A remainder table of the requested order and spacing would exceed RemainderTable._MAX_NODES."""


INTERPOLATIONS = {4: "tricubic", 6: "lagrange6", 8: "lagrange8", 0: "direct"}  # order -> name


class RemainderTable:
    """Periodic remainder R = J^E - S on one octant [0, L_k/2 + margin_k]: tabulated, or summed directly.

    order 4 (tricubic), 6 or 8: node (i, j, k) of `vals` (nx,ny,nz,6) sits at lo + (i, j, k) h
    with lo = -(order/2 - 1) h; the ghost layers below 0 keep the stencil centred at 0.
    order 0 (direct): no table, R by the Ewald sum of params at every evaluation.
    By default the tricubic table is used where it fits in _MAX_NODES, else the 6-point, else
    the 8-point one, else the direct sum. The error target is tol * g_scale(box).
    """

    # Measured for the 4-point Lagrange stencil (benchmarks/greens_table.py, 3 box shapes):
    # max abs error = K (h/d)^4 / d with K = 1.0-3.0, d = distance from the valid region to the
    # nearest singular image (worst at face centres); the build-time check covers the rest.
    _H_CONST = 3.5
    # The same law err = K (h/d)^p / d for the 6- and 8-point stencils, measured the same way
    # (benchmarks/greens_table.py, 4 box shapes, h/d <= 1/p; benchmarks/results/greens_table.txt):
    # K = 4.1-9.4 (p = 6), 59-154 (p = 8); the constants keep a margin like p = 4's (3.5 over 1.0-3.0).
    _H_CONST_HIGH = {6: 15.0, 8: 250.0}
    _MAX_NODES = 5e7               # 2.4 GB of float64 values

    def __init__(self, params: EwaldParams, tol: float, margin: float | None = None,
                 h: float | None = None, n_check: int = 200, seed: int = 20240611,
                 order: int | None = None):
        """Build the table for params.box to error tol * g_scale (h chosen from tol unless given).

        With automatic h the measured error is checked on n_check random points and the grid
        is refined (at most twice) if it exceeds tol. order None chooses the interpolation
        (class docstring); 4, 6, 8 or 0 (direct) forces one; a given h alone means order 4.
        """
        t0 = time.perf_counter()
        self.params = params
        self.tol = float(tol)
        L = np.asarray(params.box, dtype=float)
        self.box = L.copy()
        m = 0.125 * float(L.min()) if margin is None else float(margin)
        self.margin = np.full(3, m)
        self.upper = L / 2 + self.margin       # valid region |r_k| <= upper_k
        d = float(np.min(L - self.upper))     # nearest singular image to the valid region
        if m < 0 or d <= 0:
            raise ValueError(f"margin {m} must be in [0, min(L)/2 = {L.min() / 2})")
        if order is not None and order not in INTERPOLATIONS:
            raise ValueError(f"RemainderTable: order must be one of {sorted(INTERPOLATIONS)}, got {order!r}")
        self.gscale = g_scale(L)
        auto = h is None
        if order is not None:
            orders = [order]
        else:
            orders = [4] if not auto else [4, *self._H_CONST_HIGH, 0]
        for p in orders:
            try:
                self._build_order(p, h, d, auto, n_check, seed)
                break
            except TableTooLarge:
                if p == orders[-1]:
                    raise
        self.build_time = time.perf_counter() - t0

    def _build_order(self, p: int, h: float | None, d: float, auto: bool, n_check: int,
                     seed: int) -> None:
        """Build with stencil order p (0: direct), spacing h or the order's rule, refined as in __init__."""
        self.order = p
        self.refinements = 0
        if p == 0:
            self._build_direct()
            self.max_error_estimate = self._check(n_check, seed)
            return
        if auto:
            if p == 4:
                h = min(d * (self.tol * self.gscale * d / self._H_CONST) ** 0.25, d / 4)
            else:
                h = min(d * (self.tol * self.gscale * d / self._H_CONST_HIGH[p]) ** (1.0 / p), d / p)
        while True:
            self._build(float(h))
            self.max_error_estimate = self._check(n_check, seed)
            # refine only for a modest miss of the error model; a gross miss is a bug, not h
            miss = self.max_error_estimate / self.tol
            if not (auto and 1.0 < miss < 16.0 and self.refinements < 2):
                break
            h *= 0.9 * miss ** (-1.0 / p)
            self.refinements += 1

    def _build(self, h: float) -> None:
        """Lay out the grid of spacing h (length) for stencil order self.order and fill it."""
        p = self.order
        self.h = np.full(3, h)
        self.lo = -(p // 2 - 1) * self.h
        n = (np.floor(self.upper / self.h) + p).astype(int)
        if np.prod(n.astype(float)) > self._MAX_NODES:
            raise TableTooLarge(f"RemainderTable: {n.tolist()} nodes for h = {h:.3g} exceed "
                                f"{self._MAX_NODES:.0e}; loosen tol or reduce the margin")
        axes = [self.lo[k] + self.h[k] * np.arange(n[k]) for k in range(3)]
        self.shape = tuple(int(v) for v in n)
        self.build_params, self.build_rc = self._build_params(axes)
        self.vals = self._kernel = None        # free the previous grid before refilling
        self.vals = self._tabulate(axes)
        self._kernel = (self.vals, self.h if p == 4 else np.array([h, h, h, float(p)]))

    def _build_direct(self) -> None:
        """Pack an Ewald sum (images reaching the valid region, wave vectors) for _direct_eval.

        The paper's own truncation in paper mode; else choose_ewald at 0.1 tol, since its
        continuum error estimate is not a bound (at tol itself the sum misses tol by ~1.3x).
        """
        p = self.params
        L = self.box
        if p.mode != "paper":
            p = choose_ewald(L, 0.1 * self.tol)
        if p.mode == "paper":
            images, rc2 = _lattice(L, None, p.images), math.inf
        else:
            images = _lattice(L, p.rc + float(np.linalg.norm(self.upper)))
            # only images within rc of some point |r_k| <= upper_k (few across a long box)
            images = np.ascontiguousarray(images[np.all(np.abs(images) < p.rc + self.upper, axis=1)])
            rc2 = p.rc ** 2
        kvec, kcoef = _wave_half(p)
        nm, nk = len(images), len(kvec)
        packed = np.zeros((nm + 2 * nk, 1, 1, 6))
        packed[:nm, 0, 0, :3] = images
        packed[nm:nm + nk, 0, 0, :] = kcoef
        packed[nm + nk:, 0, 0, :3] = kvec
        self.h = None
        self.lo = None
        self.shape = None
        self.vals = None
        self.build_params, self.build_rc = p, p.rc
        self._kernel = (packed, np.array([0.0, 0.0, 0.0, 0.0, p.xi, rc2, float(nm), float(nk)]))

    def kernel_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (vals, h) as the compiled remainder_eval reads them (its docstring: shapes by order)."""
        return self._kernel

    # The table's own Ewald split: R is xi-independent, so xi is raised until only the
    # b = 0 image is within rc of any node and the wave sum (separable on the grid) is cheap.
    def _build_params(self, axes) -> tuple[EwaldParams, float]:
        """Return the Ewald parameters used to fill the nodes and their real-space cut-off (length)."""
        p = self.params
        target = 0.02 * self.tol * self.gscale
        if p.mode == "paper":
            # the paper's own sum; images whose J^I at every node is below target are skipped
            return p, choose_ewald(self.box, 0.02 * self.tol, xi=p.xi).rc
        top = np.array([a[-1] for a in axes])
        rc = float(np.min(self.box - top))
        V = p.volume

        # up to 3 face images may sit right at rc, plus the continuum tail
        def err(alpha):
            return 3 * float(_real_err_density(np.array(alpha))) / rc + _real_error(alpha, alpha / rc, V)

        alpha = _solve_decay(err, target)
        xi = alpha / rc
        beta = _solve_decay(lambda b: _recip_error(b, xi), target)
        return EwaldParams(box=p.box, xi=xi, mode="tol", tol=0.04 * self.tol, rc=rc, kc=2 * xi * beta), rc

    def _tabulate(self, axes) -> np.ndarray:
        """Return R at all nodes, (nx,ny,nz,6) C-contiguous."""
        bp, rc = self.build_params, self.build_rc
        L = self.box
        if bp.mode == "paper":
            images = _lattice(L, None, bp.images)
        else:
            images = _lattice(L, rc + float(np.linalg.norm([a[-1] for a in axes])))
        vals = np.empty(self.shape + (6,))
        no_k = np.zeros((0, 3)), np.zeros((0, 6))
        yz = np.stack([g.ravel() for g in np.meshgrid(axes[1], axes[2], indexing="ij")], axis=-1)
        pts = np.empty((len(yz), 3))
        pts[:, 1:] = yz
        for i, x in enumerate(axes[0]):        # one x-slab at a time keeps temporaries small
            pts[:, 0] = x
            _ewald_kernel(pts, images, rc * rc, bp.xi, no_k[0], no_k[1], True,
                          vals[i].reshape(-1, 6))
        _wave_on_grid(axes, bp, bp.kc, vals)
        return vals

    def _check(self, n_check: int, seed: int) -> float:
        """Return max |table - remainder_direct| / g_scale over n_check points (half near the far faces)."""
        if n_check <= 0:
            return float("nan")
        rng = np.random.default_rng(seed)
        u = rng.uniform(0, 1, (n_check, 3))
        near = rng.uniform(0.9, 1.0, (n_check // 2, 3))
        u[: n_check // 2] = np.where(rng.uniform(size=(n_check // 2, 3)) < 0.5, near, u[: n_check // 2])
        r = u * self.upper * rng.choice([-1.0, 1.0], size=(n_check, 3))
        if self.params.mode == "paper":
            ref = remainder_direct(r, self.params)
        else:
            ref = remainder_direct(r, choose_ewald(self.box, max(1e-3 * self.tol, 1e-13)))
        return float(np.max(np.abs(self.eval(r) - ref)) / self.gscale)

    def eval6(self, r: np.ndarray) -> np.ndarray:
        """Return packed R (...,6) at r (...,3) with |r_k| <= L_k/2 + margin_k."""
        r = np.asarray(r, dtype=float)
        pts = np.ascontiguousarray(r.reshape(-1, 3))
        if np.any(np.abs(pts) > self.upper * (1 + 1e-12)):
            raise ValueError("RemainderTable.eval: point outside |r_k| <= L_k/2 + margin_k")
        out = np.empty((len(pts), 6))
        _remainder_eval_many(*self._kernel, pts, out)
        return out.reshape(r.shape[:-1] + (6,))

    def eval(self, r: np.ndarray) -> np.ndarray:
        """Return R(r) (...,3,3) at r (...,3) with |r_k| <= L_k/2 + margin_k."""
        return _unpack6(self.eval6(r))

    def summary(self) -> dict:
        """Return a JSON-ready description (interpolation, grid, spacing, build time, measured error)."""
        direct = self.order == 0
        kv, kh = self._kernel
        return {"interpolation": INTERPOLATIONS[self.order], "order": self.order,
                "nodes": 0 if direct else int(np.prod(self.shape)), "bytes": int(kv.nbytes),
                "shape": None if direct else list(self.shape),
                "h": None if direct else self.h.tolist(), "margin": self.margin.tolist(),
                "tol": self.tol, "build_time_s": self.build_time,
                "max_error_estimate": self.max_error_estimate, "refinements": self.refinements,
                "build_xi": self.build_params.xi, "build_kc": self.build_params.kc,
                **({"images": int(kh[6]), "wave_vectors": int(kh[7])} if direct else {})}


# --------------------------------------------------------------------------------------
# Green's function objects
# --------------------------------------------------------------------------------------
class Green:
    """A Stokeslet without prefactor: evaluate(r) maps (...,3) to (...,3,3) (1/length)."""

    periodic: bool = False

    def evaluate(self, r: np.ndarray) -> np.ndarray:
        """Return G(r), shape (...,3) -> (...,3,3)."""
        raise NotImplementedError


class FreeSpace(Green):
    """The free-space Stokeslet; no Ewald set-up."""

    periodic = False

    def evaluate(self, r: np.ndarray) -> np.ndarray:
        """Return S(r), shape (...,3) -> (...,3,3)."""
        return stokeslet(r)


class Periodic(Green):
    """Beenakker's periodic Stokeslet: S(r_min) + tabulated R(r_min) for the minimum image r_min."""

    periodic = True

    def __init__(self, params: EwaldParams, table: RemainderTable):
        """Wrap the Ewald parameters and the remainder table of the same box."""
        if not np.allclose(table.box, params.box):
            raise ValueError("Periodic: table and params are for different boxes")
        self.params = params
        self.table = table
        self.box = np.asarray(params.box, dtype=float)

    def evaluate(self, r: np.ndarray) -> np.ndarray:
        """Return J^E(r) = S(r_min) + R(r_min), shape (...,3) -> (...,3,3)."""
        rm = minimum_image(r, self.box)
        return stokeslet(rm) + self.table.eval(rm)

    def direct(self, r: np.ndarray) -> np.ndarray:
        """Return J^E(r) by the direct Ewald sum (slow reference), shape (...,3) -> (...,3,3)."""
        return ewald_direct(r, self.params)

    def describe(self) -> dict:
        """Return a JSON-ready description for summary.json: the Ewald parameters and the table's summary."""
        return {**self.params.to_dict(), "table": self.table.summary()}


def make_green(box=None, tol: float | None = None, xi: float | None = None,
               images: int | None = None, margin: float | None = None) -> Green:
    """Return FreeSpace for box None, else Periodic: paper truncation if images is given, else tol-mode.

    tol (default parameters.EWALD_TOL) is both the Ewald truncation target and the table's interpolation
    target, in units of g_scale(box).
    """
    if box is None:
        return FreeSpace()
    tol = EWALD_TOL if tol is None else float(tol)
    if images is not None:
        params = paper_ewald(box, xi=xi, images=images)
    else:
        params = choose_ewald(box, tol, xi=xi)
    return Periodic(params, RemainderTable(params, tol, margin=margin))

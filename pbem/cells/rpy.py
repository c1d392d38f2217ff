"""Pair mobility of nearby cells: the point Stokeslet made Rotne-Prager-Yamakawa.

The paper's pair mobility is the point Stokeslet; for r < 2a it diverges and beyond 2a it
lacks RPY's a^2 term, and dense clusters make the mobility indefinite with either
(docs/dynamics.md, "Pair mobility of cells: RPY"). rpy_pair_correction adds the difference;
cluster_row_bound is the Gershgorin bound of RPY's mobility that the multirate step's cluster
gain uses (cells.step.Integrator.cluster_gain), in free space or screened by a plane wall
(blake_screening).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from pbem.cells.periodic import separation_yz, wrap

from pbem.numba_cache import drop_stale  # noqa: E402

drop_stale(__file__, "periodic.py")  # the kernels compile periodic.wrap into this cache


@njit(cache=True, inline="always")
def _rpy_norm(r, a):
    """Return |M_ij| 6 pi a of RPY at centre distance r: its largest eigenvalue, along the line of centres."""
    if r < 2.0 * a:  # overlap form
        return 1.0 - 3.0 * r / (16.0 * a)
    return 0.75 * a / r * (2.0 - 4.0 * a * a / (3.0 * r * r))  # (1/8 pi r)(2 - 4a^2/3r^2) over 1/(6 pi a)


@njit(cache=True, inline="always")
def _sym3_top(A):
    """Return the largest eigenvalue of the symmetric 3x3 A (the trigonometric closed form)."""
    q = (A[0, 0] + A[1, 1] + A[2, 2]) / 3.0
    p1 = A[0, 1] ** 2 + A[0, 2] ** 2 + A[1, 2] ** 2
    p2 = (A[0, 0] - q) ** 2 + (A[1, 1] - q) ** 2 + (A[2, 2] - q) ** 2 + 2.0 * p1
    if p2 <= 1e-30 * (q * q + 1e-300):
        return q
    pp = math.sqrt(p2 / 6.0)
    b00, b11, b22 = (A[0, 0] - q) / pp, (A[1, 1] - q) / pp, (A[2, 2] - q) / pp
    b01, b02, b12 = A[0, 1] / pp, A[0, 2] / pp, A[1, 2] / pp
    det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    r = min(1.0, max(-1.0, 0.5 * det))
    return q + 2.0 * pp * math.cos(math.acos(r) / 3.0)


@njit(cache=True, inline="always")
def _blake_fill(r, n, h, R, D, G):
    """Fill G (3, 3) with Blake's tensor, 8 pi mu u = G F, for a point force at height h over a
    no-slip plane of unit normal n (3,), at r (3,) from the force; R (3,), D (3, 3) work."""
    rr = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    for i in range(3):
        R[i] = r[i] + 2.0 * h * n[i]  # from the image point, mirrored h below the plane
    d = math.sqrt(R[0] * R[0] + R[1] * R[1] + R[2] * R[2])
    d3, d5 = d**3, d**5
    Rn = R[0] * n[0] + R[1] * n[1] + R[2] * n[2]
    for i in range(3):
        for k in range(3):
            dik = 1.0 if i == k else 0.0
            D[i, k] = (h * (dik / d3 - 3.0 * R[i] * R[k] / d5) + n[i] * R[k] / d3
                       - (dik * Rn + R[i] * n[k]) / d3 + 3.0 * Rn * R[i] * R[k] / d5)
    for i in range(3):
        for j in range(3):
            dij = 1.0 if i == j else 0.0
            dm = 0.0
            for k in range(3):  # D times the mirror I - 2 n n
                dm += D[i, k] * ((1.0 if k == j else 0.0) - 2.0 * n[k] * n[j])
            G[i, j] = (dij / rr + r[i] * r[j] / rr**3 - dij / d - R[i] * R[j] / d3
                       + 2.0 * h * dm)


@njit(cache=True)
def blake_tensor(r, n, h):
    """Return Blake's tensor G (3, 3), 8 pi mu u = G F: the Stokeslet, its image, the Stokes
    doublet and the source dipole of a point force at height h over a no-slip plane of unit
    normal n (3,), at r (3,) from the force (Blake 1971)."""
    G = np.empty((3, 3))
    _blake_fill(r, n, h, np.empty(3), np.empty((3, 3)), G)
    return G


@njit(cache=True)
def _blake_screening(r, n, h, R, D, G, A):
    """blake_screening with work arrays R (3,), D, G, A (3, 3)."""
    rr = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    if rr < 1e-12:
        return 1.0
    _blake_fill(r, n, h, R, D, G)
    for i in range(3):
        for j in range(3):
            A[i, j] = G[0, i] * G[0, j] + G[1, i] * G[1, j] + G[2, i] * G[2, j]
    return math.sqrt(max(_sym3_top(A), 0.0)) * rr / 2.0  # |G_O|_2 = 2 / r


@njit(cache=True)
def blake_screening(r, n, h):
    """Return |G_B|_2 / |G_O|_2 (blake_tensor against the free-space Oseen tensor) for a point
    force at height h over a plane of unit normal n (3,), at r (3,) from it; 1 at r = 0."""
    return _blake_screening(r, n, h, np.empty(3), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)))


@njit(cache=True, parallel=True)
def cluster_row_bound(p, a, rcs, Ly, Lz, out, dist=None, nrm=None):
    """Fill out (n,) with sum over j != i within rcs[i] of |M_ij| 6 pi a for RPY (free space).

    rcs (n,): each row's radius. Candidates come from a window of width 2 rcs[i] in x (p
    sorted by x); each row is summed in ascending j, as a double loop would. With dist (n,)
    and nrm (n, 3), each cell's distance to the nearest body face and that face's outward
    normal, each term is screened by the face's plane (blake_screening: the source j at its
    height over the plane of i's face; a finite dist only; none for a source not above it).
    """
    n = p.shape[0]
    screened = dist is not None
    order = np.argsort(p[:, 0])
    xs = p[order, 0]
    for i in prange(n):
        rc = rcs[i]
        lo = np.searchsorted(xs, p[i, 0] - rc, side="left")
        hi = np.searchsorted(xs, p[i, 0] + rc, side="right")
        js = np.empty(hi - lo, np.int64)
        terms = np.empty(hi - lo)
        rv, R, D, G, A = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
        k = 0
        for j in order[lo:hi]:
            if j == i:
                continue
            dx, dy, dz = separation_yz(p, i, j, Ly, Lz)
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            if r >= rc:
                continue
            js[k] = j
            terms[k] = _rpy_norm(r, a)
            if screened and math.isfinite(dist[i]):
                hj = dist[i] + dx * nrm[i, 0] + dy * nrm[i, 1] + dz * nrm[i, 2]
                if hj > 0.0:
                    rv[0], rv[1], rv[2] = -dx, -dy, -dz
                    terms[k] *= _blake_screening(rv, nrm[i], hj, R, D, G, A)
            k += 1
        acc = 0.0
        for e in np.argsort(js[:k]):
            acc += terms[e]
        out[i] = acc



# clusters of 300-800 cells at 0.11-0.57 cells per a^3 this gives the same smallest eigenvalue
# as untruncated RPY (positive), where tapering from 4a to 6a left it at -0.02..-0.29
# (benchmarks/rpy_taper.py)
RPY_TAPER = (8.0, 12.0)


@njit(cache=True, inline="always")
def _neighbour_cell(i, c, n, periodic):
    """Return the i-th (0..2) cell along an axis of n cells around cell c, or -1 if outside.

    Fewer than 3 cells: cell i itself (each once). Periodic: wrapped; else clipped.
    """
    if n < 3:
        return i
    g = c + i - 1
    if periodic:
        return g % n
    return g if 0 <= g < n else -1


@njit(parallel=True, cache=True)
def _rpy_kernel(ts, ss, F, self_index, a, r1, r2, periodic, L, lo, csize, nc, cstart, order, out):
    """Add the RPY pair correction at targets ts (P, 3) of forces F at ss (M, 3) to out (P, 3).

    Sources are binned in cells of >= r2 (cell c owns order[cstart[c]:cstart[c+1]]); each
    target visits its cell and the neighbours (all cells along an axis with fewer than 3),
    in a fixed order on one thread, so the result is deterministic.
    """
    m_self = 1.0 / (6.0 * math.pi * a)
    inv8pi = 1.0 / (8.0 * math.pi)
    for p in prange(ts.shape[0]):
        x0, x1, x2 = ts[p, 0], ts[p, 1], ts[p, 2]
        c0 = min(max(int(math.floor((x0 - lo[0]) / csize[0])), 0), nc[0] - 1)
        c1 = min(max(int(math.floor((x1 - lo[1]) / csize[1])), 0), nc[1] - 1)
        c2 = min(max(int(math.floor((x2 - lo[2]) / csize[2])), 0), nc[2] - 1)
        u0 = u1 = u2 = 0.0
        for i0 in range(min(nc[0], 3)):
            g0 = _neighbour_cell(i0, c0, nc[0], periodic)
            if g0 < 0:
                continue
            for i1 in range(min(nc[1], 3)):
                g1 = _neighbour_cell(i1, c1, nc[1], periodic)
                if g1 < 0:
                    continue
                for i2 in range(min(nc[2], 3)):
                    g2 = _neighbour_cell(i2, c2, nc[2], periodic)
                    if g2 < 0:
                        continue
                    cell = (g0 * nc[1] + g1) * nc[2] + g2
                    for kk in range(cstart[cell], cstart[cell + 1]):
                        j = order[kk]
                        if j == self_index[p]:
                            continue
                        d0 = x0 - ss[j, 0]
                        d1 = x1 - ss[j, 1]
                        d2 = x2 - ss[j, 2]
                        if periodic:
                            d0, d1, d2 = wrap(d0, L[0]), wrap(d1, L[1]), wrap(d2, L[2])
                        r = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                        if r > r2:
                            continue
                        f0, f1, f2 = F[j, 0], F[j, 1], F[j, 2]
                        if r < 1e-12 * a:  # the point sum skips coincident pairs: all of M(0)
                            u0 += m_self * f0
                            u1 += m_self * f1
                            u2 += m_self * f2
                            continue
                        e0, e1, e2 = d0 / r, d1 / r, d2 / r
                        if r < 2.0 * a:
                            ci = m_self * (1.0 - 9.0 * r / (32.0 * a)) - inv8pi / r
                            ce = m_self * 3.0 * r / (32.0 * a) - inv8pi / r
                        else:
                            x = min(max((r - r1) / (r2 - r1), 0.0), 1.0)
                            fax = (1.0 - x * x * (3.0 - 2.0 * x)) * (2.0 * a * a / 3.0) * inv8pi / r ** 3
                            ci = fax
                            ce = -3.0 * fax
                        ef = ce * (e0 * f0 + e1 * f1 + e2 * f2)
                        u0 += ci * f0 + ef * e0
                        u1 += ci * f1 + ef * e1
                        u2 += ci * f2 + ef * e2
        out[p, 0] += u0
        out[p, 1] += u1
        out[p, 2] += u2


def rpy_pair_correction(tgt: np.ndarray, src: np.ndarray, F: np.ndarray, self_index: np.ndarray,
                        a: float, box) -> np.ndarray:
    """Return the velocity (P, 3) that turns the pair Stokeslets of nearby cells into RPY.

    The paper's pair mobility is the point Stokeslet (1/8 pi r)(I + e e). For r < 2a it
    diverges and, with the self-mobility, makes the mobility matrix indefinite; beyond 2a it
    lacks RPY's a^2 term, and dense clusters make it indefinite too (docs/dynamics.md,
    "Dense clusters"). So for r < 2a the pair term becomes the RPY overlap form
    (1/6 pi a)[(1 - 9r/32a) I + (3r/32a) e e] (bounded, the self-mobility at r = 0), and
    for r >= 2a RPY's difference from the Stokeslet, (2a^2/3)(1/8 pi r^3)(I - 3 e e), is
    added in full to RPY_TAPER[0] * a and tapered smoothly (cubic) to 0 at RPY_TAPER[1] * a
    (it is 0.1 % of the self-mobility at 8a). Minimum image in every periodic direction.
    """
    tgt = np.ascontiguousarray(np.asarray(tgt, float).reshape(-1, 3))
    src = np.ascontiguousarray(np.asarray(src, float).reshape(-1, 3))
    out = np.zeros((len(tgt), 3))
    if len(src) == 0 or len(tgt) == 0:
        return out
    r1, r2 = RPY_TAPER[0] * a, RPY_TAPER[1] * a
    periodic = box is not None
    if periodic:
        L = np.asarray(box, float)
        lo = np.zeros(3)
        ss = np.mod(src, L)
        ss = np.where(ss >= L, 0.0, ss)
        ext = L
    else:
        L = np.ones(3)
        lo = np.minimum(src.min(axis=0), tgt.min(axis=0))
        ss = src
        ext = np.maximum(src.max(axis=0), tgt.max(axis=0)) - lo + 1e-9
    nc = np.maximum(np.floor(ext / r2), 1).astype(np.int64)
    csize = ext / nc
    ts = np.mod(tgt, L) if periodic else tgt
    ts = np.where(ts >= L, 0.0, ts) if periodic else ts
    idx = np.minimum(np.maximum(np.floor((ss - lo) / csize).astype(np.int64), 0), nc - 1)
    cell = (idx[:, 0] * nc[1] + idx[:, 1]) * nc[2] + idx[:, 2]
    order = np.argsort(cell, kind="stable").astype(np.int64)
    cstart = np.zeros(int(np.prod(nc)) + 1, np.int64)
    np.cumsum(np.bincount(cell, minlength=len(cstart) - 1), out=cstart[1:])
    si = np.ascontiguousarray(np.broadcast_to(np.asarray(self_index, np.int64), (len(tgt),)))
    _rpy_kernel(np.ascontiguousarray(ts), np.ascontiguousarray(ss), np.ascontiguousarray(F, dtype=float),
                si, float(a), r1, r2, periodic, L, lo, csize, nc, cstart, order, out)
    return out

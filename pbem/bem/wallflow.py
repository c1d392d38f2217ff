"""Fast wall disturbance velocity at many moving points: point-sum far part + local correction.

kernels.velocity evaluates u(x) = -(1/8pi) int_wall G(x - y) f(y) dS(y) with tiered quadrature
over every (target, element) pair, ~6.6 ms per target on the paper's pillar mesh. WallFlow
splits the same sum into

    u(x) = -(1/8pi) * sum_q G(x - y_q) F_q  +  local(x)                          (1)

  far part  every element through its far rule (degree quad.far_degree, 3 interior points
            for the default 2): point sources y_q (Q, 3) with strengths F_q = A_e w_q f(y_q)
            (f P1-interpolated at y_q). F = W f is one sparse (Q x N) mat-vec; the sum over q
            is delegated to the point-sum object passed in (direct O(QP) or Ewald-mesh), whose
            `evaluate(src, F, tgt)` returns sum_q G(t_p - s_q) . F_q WITHOUT the 1/(8pi), G
            the periodic J^E (or the free-space Stokeslet).
  local     for the (target, element) pairs that kernels.velocity does not treat with the far
            rule (dist(x, centroid image) < mid_ratio * diameter): kernels.velocity's
            contribution of that element (near-singular split rule, or the mid rule, for the
            Stokeslet S of the element's image) minus the far-rule S the point sum already
            counted. Already multiplied by -(1/8pi): local_correction() returns a velocity.
            The smooth periodic remainder R = J^E - S stays with the point sum's far rule on
            every element unless remainder_correction=True, which adds kernels' mid-rule R
            minus the far-rule R on local elements too (~3x the cost of the correction on
            near-wall targets of the paper mesh, for a change of 1.4e-7 max|u|).

With an exact point sum and remainder_correction=True, (1) reproduces
kernels.velocity(remainder="quadrature") to the table interpolation tolerance (measured 5e-9
of max|u| on the paper mesh): far elements get J^E at the far-rule points in both (the point
sum takes the minimum image of each quadrature point, kernels that of the element's centroid;
S + R is J^E for either, to the table tolerance). Without the R correction (default) the
difference is ~1.4e-7 max|u| (R integrated by the 3-point instead of the 7-point rule on local
elements), far below the 1e-5 by which kernels' own remainder="edges" (the solver's default:
the edge-midpoint rule for R on far elements) differs from "quadrature". Both grow with h/L:
1e-5 and 1.1e-4 on the coarse test pillar (h/Lz = 0.19; the paper mesh has 0.05).

Sign convention for merging other point forces into the same point-sum call: F_q are the
forces of the fluid ON the wall patches (f is the traction of the fluid on the wall,
design.md), so the velocity is -(1/8pi) sum G F_q. A point force B_k exerted ON the fluid
contributes +(1/8pi) G B_k: append -B_k to F, call the point sum once and multiply by
-1/(8pi) (PREFACTOR). sources() returns the same read-only src array on every call (a point
sum may cache per-source work on it: spectral.EwaldMeshSum does).

Fixed base traction: set_base(f0[, point_sum]) computes W f0 and, if the point sum has
prepare() (EwaldMeshSum), its velocity grid once; velocity_base(points) then equals
velocity(points, f0) (bit for bit with this WallFlow's own point sum; to that sum's tol with a
separate EwaldMeshSum(..., fixed_sources=True), which is faster) at the cost of the local
correction, the real-space sum and the gather.

Targets on far-rule points: a target within 1e-10 diameters of a far-rule point (possible only
for wall points chosen at one) would cancel two huge Stokeslets. local_correction detects it
and leaves that point's S out; velocity() passes the source as the point sum's self_index
(pbem.bem.pointsums drops the self pair's Stokeslet and keeps R(0)), so u stays accurate there.

Local pairs: element centroids are binned once (wrapped into [0, L) when periodic) in a
uniform cell grid of cells >= half the largest local radius; each target scans the <= 5^3
cells around its own and applies kernels.velocity's own distance test to every element
there. (A cKDTree ball query plus a CSR sort took ~0.07 ms per near-wall target on the
paper mesh, more than the correction itself; the scan runs inside the correction kernel.)

Determinism: each target is summed by one thread, over cells in a fixed order and elements
ascending within a cell, and F = W f is a serial CSR product, so velocity() is bit-identical
across calls and thread counts (given a deterministic point sum).

The numba cores below compile kernels.py's helpers (and greens.remainder_eval) into this
module's cache, which numba does not invalidate when those files change; numba_cache.drop_stale
removes this module's cache files when any of the three sources changed since compilation.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
import scipy.sparse as sp
from numba import njit, prange

from pbem.bem import kernels as _k
from pbem.bem import quadrature as qd
from pbem.bem.greens import remainder_eval
from pbem.bem.pointsums import PointSums, freeze


from pbem.numba_cache import drop_stale  # noqa: E402

drop_stale(__file__, "kernels.py", "greens.py")

INV8PI = 1.0 / (8.0 * math.pi)
PREFACTOR = -INV8PI  # velocity = PREFACTOR * point_sum.evaluate(*sources(f), points) + local
COINCIDENT = 1e-10   # a target this close to a far-rule point (in its element's diameters) is a self pair
_NO_ROWS = (np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros((0, 6)))  # _local_velocity mode 0


# --------------------------------------------------------------------------- numba cores
@njit(cache=True)
def _cell_range(x, k, periodic, box, lo, csize, ncell, reach, out, gap):
    """Write the cell indices along axis k to visit for target coordinate x into out; return count.

    Periodic: the 2 reach + 1 cells around x's cell, wrapped (all ncell cells when that many
    would repeat one). Free space: those cells clipped to [0, ncell); none if x is beyond.
    gap[i] receives the distance along k from x to cell out[i]'s nearest image (0 when all
    cells are visited, where the image is not tracked).
    """
    n = ncell[k]
    h = csize[k]
    if periodic:
        if 2 * reach[k] + 1 >= n:
            for i in range(n):
                out[i] = i
                gap[i] = 0.0
            return n
        xw = x - box[k] * math.floor(x / box[k])
        c = min(max(int(xw / h), 0), n - 1)
        for i in range(2 * reach[k] + 1):
            j = c - reach[k] + i  # unwrapped: the image within reach of xw
            out[i] = j % n
            gap[i] = max(0.0, j * h - xw, xw - (j + 1) * h)
        return 2 * reach[k] + 1
    u = (x - lo[k]) / h
    u = min(max(u, -1e9), 1e9)  # far-away targets: no overflow in the cast
    c = int(math.floor(u))
    a = max(c - reach[k], 0)
    b = min(c + reach[k], n - 1)
    cnt = 0
    for i in range(a, b + 1):
        out[cnt] = i
        gap[cnt] = max(0.0, lo[k] + i * h - x, x - (lo[k] + (i + 1) * h))
        cnt += 1
    return cnt


@njit(cache=True)
def _subtract_far(xx, xy, xz, verts, e, bary, w, scale, with_r, vals, h, buf, tol2, acc):
    """Subtract scale * sum_q w_q phi_m(y_q) [S (+ R if with_r)](x - y_q) from acc (3, 6).

    kernels._apply_rule with a minus sign, except for a quadrature point within sqrt(tol2) of
    x: its index q is returned (else -1) and its S is not subtracted, because the caller
    declares it a self pair of the point sum (self_index), which drops that pair's nearest
    Stokeslet and keeps R(0) (pbem.bem.pointsums' convention).
    """
    hit = -1
    for q in range(w.shape[0]):
        b0 = bary[q, 0]
        b1 = bary[q, 1]
        b2 = bary[q, 2]
        rx = xx - (b0 * verts[e, 0, 0] + b1 * verts[e, 1, 0] + b2 * verts[e, 2, 0])
        ry = xy - (b0 * verts[e, 0, 1] + b1 * verts[e, 1, 1] + b2 * verts[e, 2, 1])
        rz = xz - (b0 * verts[e, 0, 2] + b1 * verts[e, 1, 2] + b2 * verts[e, 2, 2])
        coincident = rx * rx + ry * ry + rz * rz <= tol2
        if coincident:
            hit = q
            if not with_r:
                continue
            g0 = g1 = g2 = g3 = g4 = g5 = 0.0
        else:
            g0, g1, g2, g3, g4, g5 = _k._g6(rx, ry, rz)
        if with_r:
            remainder_eval(vals, h, rx, ry, rz, buf)
            g0 += buf[0]
            g1 += buf[1]
            g2 += buf[2]
            g3 += buf[3]
            g4 += buf[4]
            g5 += buf[5]
        c = scale * w[q]
        for m in range(3):
            cm = c * bary[q, m]
            acc[m, 0] -= cm * g0
            acc[m, 1] -= cm * g1
            acc[m, 2] -= cm * g2
            acc[m, 3] -= cm * g3
            acc[m, 4] -= cm * g4
            acc[m, 5] -= cm * g5
    return hit


@njit(parallel=True, cache=True)
def _local_velocity(points, cstart, celems, lo, csize, ncell, reach, tris, verts, areas, cents,
                    diam2, periodic, box, vals, h, rcorr, f, gs, gw, grading, mid_b, mid_w, far_b,
                    far_w, near2, mid2, local2, coinc, u, nused, selfq, mode, rptr, rnode, racc):
    """Write the local correction (P, 3) to u; nused (P,) receives the local elements per target.

    mode 0: that alone. mode 1: count only (nused; no quadrature, u and selfq untouched).
    mode 2: also the correction's rows: target p's entries rptr[p]:rptr[p+1] (3 per local
    element, rptr from mode 1's counts) hold node rnode and the symmetric block racc
    (xx, yy, zz, xy, xz, yz), so that u_p = -sum racc . f[rnode] (LocalRows).

    selfq (P,) receives the source index e * nq + q of a far-rule point within coinc * diam_e
    of the target (a self pair for the point sum), else -1.

    Candidates are the elements binned (by wrapped centroid) in the cells around the target
    (cell ci*ny*nz + cj*nz + ck owns celems[cstart[c]:cstart[c+1]], ascending). Element e is
    local when its image nearest x (by centroid, as in kernels.velocity) has d2 < local2 *
    diam^2; it contributes -(1/8pi) [kernels.velocity's rule - the far rule] for S and, if
    rcorr, for R (mid rule - far rule), at that image. Visiting order is fixed by the cells,
    so every target's sum is summed in one order by one thread (deterministic).
    """
    ny = ncell[1]
    nz = ncell[2]
    # no element of a cell whose box lies this far from the target is local (its centroid is in
    # the box; local2 * diam^2 <= r2 for every element); the margin covers rounding
    r2 = 0.0
    for e in range(diam2.shape[0]):
        r2 = max(r2, local2 * diam2[e])
    r2 *= 1.0 + 1e-9
    for p in prange(points.shape[0]):
        x = np.empty(3)
        xs = np.empty(3)
        ne = np.empty(3)
        acc = np.empty((3, 6))
        buf = np.empty(6)
        ri = np.empty(max(ncell[0], 2 * reach[0] + 1), dtype=np.int64)
        rj = np.empty(max(ncell[1], 2 * reach[1] + 1), dtype=np.int64)
        rk = np.empty(max(ncell[2], 2 * reach[2] + 1), dtype=np.int64)
        gi = np.empty(ri.shape[0])
        gj = np.empty(rj.shape[0])
        gk = np.empty(rk.shape[0])
        for k in range(3):
            x[k] = points[p, k]
        ni = _cell_range(x[0], 0, periodic, box, lo, csize, ncell, reach, ri, gi)
        nj = _cell_range(x[1], 1, periodic, box, lo, csize, ncell, reach, rj, gj)
        nk = _cell_range(x[2], 2, periodic, box, lo, csize, ncell, reach, rk, gk)
        ux = 0.0
        uy = 0.0
        uz = 0.0
        nu = 0
        sq = -1
        nq = far_w.shape[0]
        for a in range(ni):
            ga = gi[a] * gi[a]
            if ga >= r2:
                continue
            for b in range(nj):
                gab = ga + gj[b] * gj[b]
                if gab >= r2:
                    continue
                for c in range(nk):
                    if gab + gk[c] * gk[c] >= r2:
                        continue
                    cell = (ri[a] * ny + rj[b]) * nz + rk[c]
                    for kk in range(cstart[cell], cstart[cell + 1]):
                        e = celems[kk]
                        _k._element_shift(x, cents[e], periodic, box, ne)
                        d2 = 0.0
                        for k in range(3):
                            xs[k] = x[k] - ne[k] * box[k]
                            d2 += (xs[k] - cents[e, k]) ** 2
                        if d2 >= local2 * diam2[e]:
                            continue
                        nu += 1
                        if mode == 1:
                            continue
                        acc[:, :] = 0.0
                        scale = areas[e] * INV8PI
                        # what kernels.velocity does with this element (the mid rule also
                        # beyond mid_ratio when local_ratio > mid_ratio) ...
                        if d2 < near2 * diam2[e]:
                            _k._near_singular(xs, verts, e, areas, gs, gw, grading, INV8PI, acc)
                        else:
                            _k._apply_rule(xs[0], xs[1], xs[2], verts, e, mid_b, mid_w, scale, acc)
                        if periodic and rcorr:
                            _k._apply_remainder(xs[0], xs[1], xs[2], verts, e, mid_b, mid_w, scale,
                                                vals, h, buf, acc)
                        # ... minus what the point sum counted (the far rule of S, with R too
                        # when kernels' R replaces it)
                        hit = _subtract_far(xs[0], xs[1], xs[2], verts, e, far_b, far_w, scale,
                                            periodic and rcorr, vals, h, buf,
                                            coinc * coinc * diam2[e], acc)
                        if hit >= 0 and sq < 0:
                            sq = e * nq + hit
                        if mode == 2:
                            base = rptr[p] + 3 * (nu - 1)
                            for m in range(3):
                                rnode[base + m] = tris[e, m]
                                for k in range(6):
                                    racc[base + m, k] = acc[m, k]
                        for m in range(3):
                            j = tris[e, m]
                            fx = f[j, 0]
                            fy = f[j, 1]
                            fz = f[j, 2]
                            ux -= acc[m, 0] * fx + acc[m, 3] * fy + acc[m, 4] * fz
                            uy -= acc[m, 3] * fx + acc[m, 1] * fy + acc[m, 5] * fz
                            uz -= acc[m, 4] * fx + acc[m, 5] * fy + acc[m, 2] * fz
        nused[p] = nu
        if mode != 1:
            u[p, 0] = ux
            u[p, 1] = uy
            u[p, 2] = uz
            selfq[p] = sq


@njit(parallel=True, cache=True)
def _rows_apply(start, size, rnode, racc, f, u):
    """Add to u (P, 3) the rows' correction -sum racc . f[rnode] (entries start[p]:start[p] + size[p])."""
    for p in prange(start.shape[0]):
        ux = 0.0
        uy = 0.0
        uz = 0.0
        for q in range(start[p], start[p] + size[p]):
            j = rnode[q]
            fx = f[j, 0]
            fy = f[j, 1]
            fz = f[j, 2]
            a = racc[q]
            ux -= a[0] * fx + a[3] * fy + a[4] * fz
            uy -= a[3] * fx + a[1] * fy + a[5] * fz
            uz -= a[4] * fx + a[5] * fy + a[2] * fz
        u[p, 0] += ux
        u[p, 1] += uy
        u[p, 2] += uz


# --------------------------------------------------------------------------- helpers
def _wrap(x: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Return x reduced into [0, L) per axis (np.mod can round a tiny negative up to L)."""
    y = np.mod(x, box)
    return np.where(y >= box, y - box, y)


class CubeRows:
    """Rows of a linear map of nodal values, memoised per key on a grid of cubes of side `reuse` (a).

    A key's rows (entries (node, 6 coefficients xx, yy, zz, xy, xz, yz) of symmetric 3x3
    blocks) are built at the centre of the cube that holds its point (so at most
    sqrt(3)/2 reuse away) and kept, with any per-key extras, until the point leaves that
    cube; the result is then a function of the points alone (a restart repeats the
    uninterrupted run bit for bit). Cubes are in the unwrapped coordinates the points come
    in. build(centres (P, 3)) -> (extras: tuple of arrays of first dimension P, rptr (P + 1,),
    rnode, racc (n, 6)). Rows live in an append-only pool, compacted when over half of it is
    stale. Used by LocalRows (the near-wall correction) and cells.blobs (the blob's).
    """

    def __init__(self, reuse: float, build: Callable):
        if not reuse > 0:
            raise ValueError(f"reuse must be > 0, got {reuse!r}")
        self.reuse = float(reuse)
        self.build = build
        self.keys = np.zeros(0, np.int64)  # sorted
        self.cube = np.zeros((0, 3), np.int64)
        self.extras: tuple = ()
        self.start = np.zeros(0, np.int64)  # each key's rows: pool entries start:start + size
        self.size = np.zeros(0, np.int64)
        self.rnode = np.zeros(0, np.int64)  # the pool
        self.racc = np.zeros((0, 6))
        self.built = 0  # rows built (cache misses) and reused, over all calls
        self.reused = 0

    def lookup(self, keys: np.ndarray, points: np.ndarray):
        """Return (order, extras, start, size) for keys (P,) at points (P, 3), built where missing.

        Entry i of extras, start and size belongs to keys[order[i]]; keys not given are forgotten.
        """
        keys = np.asarray(keys, np.int64)
        cube = np.floor(points / self.reuse).astype(np.int64)
        order = np.argsort(keys, kind="stable")
        k, c = keys[order], cube[order]
        at = np.minimum(np.searchsorted(self.keys, k), max(len(self.keys) - 1, 0))
        hit = (np.zeros(len(k), bool) if not len(self.keys)
               else (self.keys[at] == k) & (self.cube[at] == c).all(axis=1))
        miss = np.flatnonzero(~hit)
        nex, nptr, nnode, nacc = self.build((c[miss] + 0.5) * self.reuse)
        self.built += len(miss)
        self.reused += len(k) - len(miss)
        extras = []
        for i, new in enumerate(nex):
            e = np.empty((len(k),) + new.shape[1:], new.dtype)
            if len(self.extras):
                e[hit] = self.extras[i][at[hit]]
            e[miss] = new
            extras.append(e)
        start = np.empty(len(k), np.int64)
        size = np.empty(len(k), np.int64)
        start[hit], size[hit] = self.start[at[hit]], self.size[at[hit]]
        start[miss], size[miss] = nptr[:-1], np.diff(nptr)  # in the new rows, for now
        n_old = len(self.rnode)
        if 2 * int(size.sum()) < n_old + len(nnode):
            # over half the pool would be stale: make it the kept keys' rows, gathered, then the
            # new rows as built (a key's rows stay in their order; where they sit is free)
            kept = np.flatnonzero(hit)
            hsize = size[kept]
            hptr = np.zeros(len(kept) + 1, np.int64)
            np.cumsum(hsize, out=hptr[1:])
            if len(kept):
                take = np.repeat(start[kept] - hptr[:-1], hsize) + np.arange(hptr[-1])
                self.rnode = np.concatenate([self.rnode[take], nnode])
                self.racc = np.concatenate([self.racc[take], nacc])
            else:
                self.rnode, self.racc = nnode, nacc
            start[kept] = hptr[:-1]
            start[miss] += hptr[-1]
        else:
            start[miss] += n_old
            if len(miss):
                self.rnode = np.concatenate([self.rnode, nnode])
                self.racc = np.concatenate([self.racc, nacc])
        self.keys, self.cube, self.extras = k, c, tuple(extras)
        self.start, self.size = start, size
        return order, self.extras, start, size

    def apply(self, start, size, f: np.ndarray, u: np.ndarray) -> None:
        """Subtract from u (P, 3) the rows' map of f (N, 3): u_p -= sum racc . f[rnode] (lookup's order)."""
        _rows_apply(start, size, self.rnode, self.racc, np.ascontiguousarray(f, dtype=float), u)


class LocalRows:
    """The local correction at moving points, memoised per point on a grid of spacing `reuse` (a).

    A point's correction is taken at the centre of the cube of side reuse that holds it
    (CubeRows), where it is a fixed linear map of the nodal traction: its rows (3x3 blocks
    on the nodes of its local elements) and the base traction's part are kept per key (a
    cell's id) until the key's point leaves its cube. Error: the change of the correction
    over that distance (tools/local_reuse).
    """

    def __init__(self, wallflow: "WallFlow", reuse: float):
        self.wf = wallflow
        self.memo = CubeRows(reuse, self._build)
        self.reuse = self.memo.reuse

    @property
    def built(self) -> int:
        return self.memo.built

    @property
    def reused(self) -> int:
        return self.memo.reused

    @property
    def keys(self) -> np.ndarray:
        return self.memo.keys

    def _build(self, centres: np.ndarray):
        """Return ((base (P, 3), selfq (P,)), rptr (P + 1,), rnode, racc) of the correction at centres."""
        wf, P = self.wf, len(centres)
        f0 = wf._base_parts("LocalRows")[0]
        u = np.zeros((P, 3))
        nused = np.zeros(P, np.int64)
        selfq = np.full(P, -1, np.int64)
        args = wf._local_args(np.ascontiguousarray(centres), f0, u, nused, selfq)
        if P and wf.mesh.n_elements:
            _local_velocity(*args, 1, *_NO_ROWS)
        rptr = np.zeros(P + 1, np.int64)
        np.cumsum(3 * nused, out=rptr[1:])
        rnode = np.zeros(rptr[-1], np.int64)
        racc = np.zeros((rptr[-1], 6))
        if P and wf.mesh.n_elements:
            _local_velocity(*args, 2, rptr, rnode, racc)
        return (u, selfq), rptr, rnode, racc

    def correction(self, keys: np.ndarray, points: np.ndarray, fc: np.ndarray | None):
        """Return (local correction (P, 3) for the traction f0 + fc, self_index or None) at points (P, 3).

        keys (P,): distinct integers naming the points across calls; f0 is the wall flow's
        base traction (set_base); fc None: f0 alone. Keys not given are forgotten.
        """
        self.wf._base_parts("LocalRows")
        order, (base, selfq), start, size = self.memo.lookup(keys, points)
        u = base.copy()
        if fc is not None:
            self.memo.apply(start, size, fc, u)
        out = np.empty_like(u)
        out[order] = u
        sq = np.empty(len(order), np.int64)
        sq[order] = selfq
        return out, (sq if np.any(sq >= 0) else None)


class WallFlow:
    """Disturbance velocity of a wall traction at many points, ~kernels.velocity at a fraction of the cost.

    mesh, green, quad as for kernels.velocity; point_sum any object with
    evaluate(src (M, 3), F (M, 3), tgt (P, 3), self_index=None) -> (P, 3) returning
    sum_m G(t_p - s_m) . F_m without the 1/(8pi) (G = green's J^E, or the free Stokeslet).

    local_ratio (default quad.mid_ratio): elements with dist(x, centroid) < local_ratio *
    diameter get the local correction; kernels.velocity's tiers are reproduced exactly for
    local_ratio >= mid_ratio (beyond mid_ratio the mid rule is used). A smaller value
    (>= near_ratio) leaves kernels' outer mid-tier elements to the far rule: cheaper, and
    measured 3e-5 (3.0) to 2e-4 (1.5) of max|u| off kernels.velocity on the paper mesh.
    remainder_correction (default False): also integrate R = J^E - S with the mid rule on
    local elements as kernels.velocity does (R otherwise keeps the far rule everywhere; R is
    smooth on the box scale and the difference measured 1e-7 of max|u|; True costs 3.6x on
    near-wall targets).
    grading: the near-singular rule's panel grading, as kernels.velocity's argument.
    """

    def __init__(self, mesh, green, quad, point_sum, *, grading: float = 0.25,
                 local_ratio: float | None = None, remainder_correction: bool = False):
        t0 = time.perf_counter()
        self.mesh = mesh
        self.green = green
        self.quad = quad
        self.point_sum = point_sum
        # velocity_with_base's default sum for fc (None: point_sum): a sum, or a PointSums that
        # gives one per size class of the targets
        self.response_sum = None
        self.last_response_sum = None  # the sum velocity_with_base used last
        self.grading = float(grading)
        self.local_ratio = float(quad.mid_ratio if local_ratio is None else local_ratio)
        if not self.local_ratio >= quad.near_ratio:
            # targets on or next to an element must get its near-singular rule (and not the
            # singular far-rule sum); coincident sources are detected on local elements only
            raise ValueError(f"local_ratio must be >= near_ratio = {quad.near_ratio}, got {local_ratio!r}")
        self.remainder_correction = bool(remainder_correction)
        self.periodic = bool(getattr(green, "periodic", False))
        if self.periodic and self.remainder_correction:
            # R at the local elements' quadrature points (their centroid's image) must be in
            # the table; without the R correction the table is only the point sum's business
            _k._remainder_mode(green, mesh, "quadrature")
        periodic, box, vals, h = _k._green_arrays(green)
        self._box, self._vals, self._h = box, vals, h
        _, tris, verts, areas, cents, diam2, _ = _k._mesh_arrays(mesh, box)
        self._tris, self._verts, self._areas, self._cents, self._diam2 = tris, verts, areas, cents, diam2
        self._gs, self._gw = qd._gauss01(quad.singular_order)
        self._mid = qd.triangle_rule(quad.mid_degree)
        self._far = qd.triangle_rule(quad.far_degree)
        fb, fw = self._far
        nq = len(fw)
        E, N = mesh.n_elements, mesh.n_nodes
        # far-rule point sources and the (Q x N) interpolation-with-weights matrix
        y = np.einsum("qk,ekd->eqd", fb, verts).reshape(-1, 3)
        if self.periodic:
            y = _wrap(y, box)
        self._src = np.ascontiguousarray(y)
        self._src.setflags(write=False)
        rows = np.repeat(np.arange(E * nq), 3)
        cols = np.repeat(tris, nq, axis=0).reshape(-1)  # (E, nq, 3) node of vertex m
        vals_w = (areas[:, None, None] * (fw[:, None] * fb)[None]).reshape(-1)
        W = sp.csr_matrix((vals_w, (rows, cols)), shape=(E * nq, N))
        W.sum_duplicates()
        W.sort_indices()
        self._W = W
        # local pairs: cells of at least half the largest element's local radius, binned by
        # wrapped centroid; a target visits the cells within one radius of its own
        self._radius = self.local_ratio * float(np.sqrt(diam2.max())) if E else 0.0
        self._grid = self._build_grid(cents)
        self._base = None
        self.rows = None  # LocalRows: the memoised local correction at keyed points (or None)
        self.setup_s = time.perf_counter() - t0
        self.last: dict = {}

    # ----------------------------------------------------------------------- public API
    @property
    def n_sources(self) -> int:
        return self._src.shape[0]

    def sources(self, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (src (Q, 3), F (Q, 3)): far-rule points (wrapped into the box) and A_e w_q f(y_q).

        F_q is the force of the fluid on the wall around y_q (f the fluid's traction); the far
        part of the velocity is PREFACTOR * point_sum.evaluate(src, F, points). src is
        read-only and the same array on every call.
        """
        f = self._check_f(f)
        return self._src, np.ascontiguousarray(self._W @ f)

    def local_correction(self, points: np.ndarray, f: np.ndarray, *, return_self_index: bool = False):
        """Return the local correction (P, 3), a velocity (the -1/(8pi) is included).

        With return_self_index also return self_index (P,) int64 or None: for a target within
        1e-10 diameters of a far-rule point (e.g. a wall point chosen exactly at one), the
        index of that source, which the point sum must then be given as its self pair
        (pbem.bem.pointsums drops the pair's Stokeslet and keeps R(0); the correction leaves that
        point's S out accordingly). None when no target coincides with a source (the usual case).
        """
        pts = self._check_points(points)
        f = self._check_f(f)
        t0 = time.perf_counter()
        u = np.zeros_like(pts)
        nused = np.zeros(len(pts), dtype=np.int64)
        selfq = np.full(len(pts), -1, dtype=np.int64)
        if len(pts) and self.mesh.n_elements:
            _local_velocity(*self._local_args(pts, f, u, nused, selfq), 0, *_NO_ROWS)
        self.last.update({"points": len(pts), "local_pairs": int(nused.sum()),
                          "coincident": int(np.count_nonzero(selfq >= 0)),
                          "local_s": time.perf_counter() - t0})
        self._nused = nused
        if return_self_index:
            return u, (selfq if np.any(selfq >= 0) else None)
        return u

    def velocity(self, points: np.ndarray, f: np.ndarray) -> np.ndarray:
        """Return the disturbance velocity (P, 3) at points (v_inf not included).

        u, s = local_correction(points, f, return_self_index=True)
        velocity = PREFACTOR * point_sum.evaluate(*sources(f), points, self_index=s) + u
        (s is None unless a target sits on a far-rule point).
        """
        pts = self._check_points(points)
        t0 = time.perf_counter()
        src, F = self.sources(f)
        t1 = time.perf_counter()
        loc, s = self.local_correction(pts, f, return_self_index=True)
        t2 = time.perf_counter()
        far = self.point_sum.evaluate(src, F, pts, self_index=s)
        far = np.asarray(far, dtype=np.float64).reshape(-1, 3)
        self.last.update({"sources_s": t1 - t0, "point_sum_s": time.perf_counter() - t2,
                          "total_s": time.perf_counter() - t0})
        return PREFACTOR * far + loc

    def set_base(self, f0: np.ndarray, point_sum=None) -> None:
        """Fix a base traction f0 (N, 3) for velocity_base (e.g. the traction with no cell forces).

        The far-rule strengths W f0 are computed once and, if the point sum has prepare()
        (spectral.EwaldMeshSum), spread and transformed once, so that velocity_base costs the
        local correction, the real-space sum and the gather only. point_sum (default: the
        point sum of this WallFlow) may be a separate object tuned for fixed sources
        (spectral.EwaldMeshSum(..., fixed_sources=True): a finer grid, a shorter real space).
        f0 is copied; call again when it changes.
        """
        t0 = time.perf_counter()
        f0 = self._check_f(f0).copy()
        ps = self.point_sum if point_sum is None else point_sum
        src, F = self.sources(f0)
        prep = ps.prepare(src, F) if hasattr(ps, "prepare") else None
        self._base = (f0, F, ps, prep)
        self.last["set_base_s"] = time.perf_counter() - t0

    @property
    def base_sum(self):
        """The point sum of set_base's far part (its last_timings: the base grid's phases), or None before set_base."""
        return None if getattr(self, "_base", None) is None else self._base[2]

    def velocity_base(self, points: np.ndarray, keys: np.ndarray | None = None) -> np.ndarray:
        """Return velocity(points, f0) for the f0 of set_base (to the point sums' tolerance; equal bits
        when set_base used this WallFlow's own point sum). keys (P,): as velocity_with_base."""
        f0 = self._base_parts("velocity_base")[0]
        pts = self._check_points(points)
        t0 = time.perf_counter()
        loc, s = self._local(pts, f0, None, keys)
        t1 = time.perf_counter()
        far = self._far_base(pts, s)
        t2 = time.perf_counter()
        self.last.update({"sources_s": 0.0, "point_sum_s": t2 - t1, "base_s": t2 - t1,
                          "response_s": 0.0, "total_s": t2 - t0})
        return PREFACTOR * far + loc

    def velocity_with_base(self, points: np.ndarray, fc: np.ndarray, point_sum=None,
                           keys: np.ndarray | None = None, keep: dict | None = None) -> np.ndarray:
        """Return velocity(points, f0 + fc) (P, 3): f0's far part from set_base's grid, fc's by a point sum.

        One local correction for f0 + fc (it is linear in f). The far part of the correction
        traction fc (N, 3) goes through point_sum, else response_sum if set (a PointSums: its
        sum for this many points), else this WallFlow's point_sum; a mesh sum spreads fc
        through its node map (prepare_linear). It may be looser than the base's: fc's flow is
        a small part of the velocity (docs/performance.md). keys (P,) (distinct ints naming
        the points across calls, e.g. cell ids): with self.rows set (LocalRows), the local
        correction is memoised.
        keep: a dict that gets fc's far part with its sources fixed ("response",
        pointsums.freeze), for velocity_tracers at other points (same bits).
        """
        f0 = self._base_parts("velocity_with_base")[0]
        pts = self._check_points(points)
        fc = self._check_f(fc)
        t0 = time.perf_counter()
        loc, s = self._local(pts, f0, fc, keys)
        t1 = time.perf_counter()
        far = self._far_base(pts, s)
        t2 = time.perf_counter()
        ps = point_sum if point_sum is not None else self.response_sum
        ps = ps if ps is not None else self.point_sum
        if isinstance(ps, PointSums):       # one sum per size class of the targets (their real space)
            ps = ps(self.n_sources, len(pts))
        self.last_response_sum = ps
        # a mesh sum spreads fc through its node map (S W) rather than the far-rule sources
        frozen = (ps.prepare_linear(self._src, self._W, fc) if hasattr(ps, "prepare_linear")
                  else freeze(ps, self._src, self._W @ fc))
        if keep is not None:
            keep["fc"] = fc
            keep["response"] = frozen
        part = frozen.evaluate(pts, s)
        far = far + np.asarray(part, dtype=np.float64).reshape(-1, 3)
        t3 = time.perf_counter()
        self.last.update({"sources_s": 0.0, "point_sum_s": t3 - t1, "base_s": t2 - t1,
                          "response_s": t3 - t2, "total_s": t3 - t0})
        return PREFACTOR * far + loc

    def velocity_tracers(self, points: np.ndarray, kept: list, weights, keys=None,
                         rows: "LocalRows | None" = None) -> np.ndarray:
        """Return velocity(points, f0 + sum_i w_i fc_i) (P, 3) for kept stages of velocity_with_base.

        kept: their `keep` dicts (fc and its frozen far part, or None for a stage with no
        cell forces: fc = 0); weights: w_i, summing to 1 (the stages' flows interpolated in
        time). rows: a LocalRows for these points' keys (the stage's own would forget its keys).
        """
        f0 = self._base_parts("velocity_tracers")[0]
        pts = self._check_points(points)
        fc = None
        for kp, w in zip(kept, weights):
            if kp is not None and w != 0.0:
                fc = w * kp["fc"] if fc is None else fc + w * kp["fc"]
        if keys is not None and rows is not None:
            loc, s = rows.correction(keys, pts, fc)
        else:
            loc, s = self.local_correction(pts, f0 if fc is None else f0 + fc, return_self_index=True)
        far = self._far_base(pts, s)
        for kp, w in zip(kept, weights):
            if kp is not None and w != 0.0:
                far = far + w * np.asarray(kp["response"].evaluate(pts, s), np.float64).reshape(-1, 3)
        return PREFACTOR * far + loc

    def _local(self, pts: np.ndarray, f0: np.ndarray, fc, keys):
        """Return (local correction for f0 + fc (fc None: f0), self_index): memoised by keys if self.rows."""
        if keys is None or self.rows is None:
            return self.local_correction(pts, f0 if fc is None else f0 + fc, return_self_index=True)
        t0 = time.perf_counter()
        b0, r0 = self.rows.built, self.rows.reused
        out = self.rows.correction(keys, pts, fc)
        self.last.update({"points": len(pts), "rows_built": self.rows.built - b0,
                          "rows_reused": self.rows.reused - r0, "local_s": time.perf_counter() - t0})
        return out

    def _local_args(self, pts, f, u, nused, selfq) -> tuple:
        """Return _local_velocity's arguments up to its mode for targets pts and traction f (outputs u, nused, selfq)."""
        return (pts, *self._grid, self._tris, self._verts, self._areas, self._cents, self._diam2,
                self.periodic, self._box, self._vals, self._h, self.remainder_correction, f,
                self._gs, self._gw, self.grading, *self._mid, *self._far,
                self.quad.near_ratio ** 2, self.quad.mid_ratio ** 2, self.local_ratio ** 2,
                COINCIDENT, u, nused, selfq)

    def _base_parts(self, caller: str):
        if getattr(self, "_base", None) is None:
            raise RuntimeError(f"WallFlow.{caller}: call set_base(f0) first")
        return self._base

    def _far_base(self, pts: np.ndarray, s) -> np.ndarray:
        """Return the base traction's far part (P, 3) at pts: the prepared grid, or the point sum."""
        _, F, ps, prep = self._base
        far = prep.evaluate(pts, s) if prep is not None else ps.evaluate(self._src, F, pts, self_index=s)
        return np.asarray(far, dtype=np.float64).reshape(-1, 3)

    def describe(self) -> dict:
        """Return a JSON-ready description (sizes, rules, radii, set-up time, last call's split)."""
        return {"periodic": self.periodic, "n_nodes": int(self.mesh.n_nodes),
                "n_elements": int(self.mesh.n_elements), "n_sources": int(self.n_sources),
                "far_degree": int(self.quad.far_degree), "far_points_per_element": int(len(self._far[1])),
                "mid_degree": int(self.quad.mid_degree), "near_ratio": float(self.quad.near_ratio),
                "mid_ratio": float(self.quad.mid_ratio), "local_ratio": self.local_ratio,
                "local_radius": float(self._radius), "remainder_correction": self.remainder_correction,
                "grading": self.grading, "point_sum": type(self.point_sum).__name__,
                "response_sum": (self.response_sum.describe() if hasattr(self.response_sum, "describe")
                                 else None),
                "setup_s": self.setup_s, "last_call": dict(self.last)}

    # ----------------------------------------------------------------------- internals
    def _check_points(self, points) -> np.ndarray:
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        if not np.all(np.isfinite(pts)):
            raise ValueError("WallFlow: points must be finite")
        return pts

    def _check_f(self, f) -> np.ndarray:
        f = np.asarray(f, dtype=np.float64)
        if f.size != 3 * self.mesh.n_nodes:
            raise ValueError(f"f must have shape ({self.mesh.n_nodes}, 3), got {f.shape}")
        return np.ascontiguousarray(f.reshape(self.mesh.n_nodes, 3))

    def _build_grid(self, cents: np.ndarray):
        """Return (cstart, celems, lo, csize, ncell, reach): centroids binned in a cell grid.

        Cells are >= radius/2 wide (so a target visits at most 5 per axis), at most ~8 per
        element in all (a coarse grid for a large free-space extent), elements ascending
        within a cell.
        """
        E = len(cents)
        r = max(self._radius, 1e-12)
        if self.periodic:
            lo = np.zeros(3)
            ext = self._box.copy()
            pos = _wrap(cents, self._box)
        else:
            lo = cents.min(axis=0) if E else np.zeros(3)
            ext = (cents.max(axis=0) - lo if E else np.zeros(3)) * (1 + 1e-12) + 1e-9
            pos = cents
        target = 0.5 * r
        while np.prod(np.maximum(np.floor(ext / target), 1.0)) > 8 * max(E, 1) + 64:
            target *= 1.25
        ncell = np.maximum(np.floor(ext / target), 1).astype(np.int64)
        csize = ext / ncell
        reach = np.ceil(r / csize * (1 + 1e-12)).astype(np.int64)
        idx = np.minimum(np.floor((pos - lo) / csize).astype(np.int64), ncell - 1)
        idx = np.maximum(idx, 0)
        cell = (idx[:, 0] * ncell[1] + idx[:, 1]) * ncell[2] + idx[:, 2]
        order = np.argsort(cell, kind="stable")  # elements ascending within each cell
        cstart = np.zeros(int(np.prod(ncell)) + 1, dtype=np.int64)
        np.add.at(cstart, cell + 1, 1)
        cstart = np.cumsum(cstart)
        return (cstart, np.ascontiguousarray(order.astype(np.int64)), lo.astype(np.float64),
                csize.astype(np.float64), ncell, reach)

"""Cell-wall coupling through a blob of the mesh size: a symmetric, positive definite mobility.

A point force a from a wall meshed at h = 2-3a is not resolved by collocation: the no-slip
response eq. 2.11 gives it is too strong and not symmetric, and the coupled mobility of
cells near the walls gets negative eigenvalues (docs/journal.md, "Dense clusters"). Here a
cell's force is spread, for its coupling with the walls only, over the blob

    b = (4/3) shell(eps) - (1/3) shell(2 eps)

(uniform force densities on spheres of radius eps and 2 eps). b has zero second moment, so
its flow equals the point Stokeslet exactly beyond 2 eps: cells farther than 2 eps from the
walls are coupled exactly as before, and the correction is local. The velocity a cell takes
from the walls' response is averaged over the same blob. Both sides use one kernel and the
Fourier transform of the blob-blob kernel, G^(k) b^(k)^2, is positive: in the continuum the
coupled mobility is then a Schur complement of a positive Gram matrix, hence positive
definite, even where a blob overlaps a wall.

Kernels here are in the normalisation G(d) = I/r + d d^T/r^3 (the caller applies 1/(8 pi mu)).
numpy and scipy; the surface integral at the cells is one numba loop (its rows, applied by
bem.wallflow's, and memoised per cell as the near-wall correction is with quadrature.cell_reuse).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange
from scipy.spatial import cKDTree

from pbem.bem.quadrature import subdivided_rule
from pbem.bem.wallflow import CubeRows, _rows_apply
from pbem.bem.greens import minimum_image
from pbem.cells.periodic import wrap

from pbem.numba_cache import drop_stale  # noqa: E402

drop_stale(__file__, "periodic.py")  # _surface_sum compiles periodic.wrap into this cache


@njit(cache=True)
def _shell_coef(r, rad):
    """Return (A, C) of the shell kernel A I + C e e at distance r from a shell of radius rad."""
    if r >= rad:
        return 1.0 / r + rad * rad / (3.0 * r ** 3), 1.0 / r - rad * rad / r ** 3
    return 4.0 / (3.0 * rad), 0.0


@njit(cache=True)
def _coef(r, eps):
    """Return (A, C) of (b - G)(d) = A I + C e e at distance r > 0 (0, 0 beyond 2 eps)."""
    if r >= 2.0 * eps:
        return 0.0, 0.0
    a1, c1 = _shell_coef(r, eps)
    a2, c2 = _shell_coef(r, 2.0 * eps)
    return (4.0 / 3.0) * a1 - (1.0 / 3.0) * a2 - 1.0 / r, (4.0 / 3.0) * c1 - (1.0 / 3.0) * c2 - 1.0 / r


@njit(cache=True)
def _tensors(d, eps, blob):
    """Return (p, 3, 3): the shell kernel (blob False) or b - G (blob True) at each row of d."""
    out = np.zeros((d.shape[0], 3, 3))
    for p in range(d.shape[0]):
        r = np.sqrt(d[p, 0] ** 2 + d[p, 1] ** 2 + d[p, 2] ** 2)
        if blob:
            A, C = _coef(r, eps)
        else:
            A, C = _shell_coef(r, eps)
        if C != 0.0:
            C /= r * r
        for i in range(3):
            out[p, i, i] += A
            for k in range(3):
                out[p, i, k] += C * d[p, i] * d[p, k]
    return out


def shell_kernel(d: np.ndarray, eps: float) -> np.ndarray:
    """Return K (p, 3, 3): flow at d (p, 3) of a unit force spread uniformly on a sphere of radius eps.

    Outside: (1/r + eps^2/(3 r^3)) I + (1/r - eps^2/r^3) e e; inside: (4/(3 eps)) I (the
    flow of a translating rigid sphere, uniform inside).
    """
    return _tensors(np.ascontiguousarray(d, dtype=float).reshape(-1, 3), float(eps), False)


def blob_minus_stokeslet(d: np.ndarray, eps: float) -> np.ndarray:
    """Return (4/3) K_eps - (1/3) K_2eps - G at d (p, 3) as (p, 3, 3); exactly 0 for r >= 2 eps.

    Not defined at d = 0 (G is singular there); callers keep cells at least a from walls.
    """
    return _tensors(np.ascontiguousarray(d, dtype=float).reshape(-1, 3), float(eps), True)


@njit(parallel=True, cache=True)
def _surface_rows(tgt, start, el, verts, tris, bary, w, eps, box, periodic, cen, rad, rptr,
                  rnode, racc, mode):
    """Rows of the surface sum: for each target t, int_e (b - G)(x_t - y) f(y) dS_y over its
    elements el[start[t]:start[t+1]] as entries (node, xx, yy, zz, xy, xz, yz) with
    u_t = sum racc . f[rnode] (P1 f, the rule bary, w on each element).

    mode 1: rptr[t + 1] = the number of entries of t (3 per element that may reach t);
    mode 2: fill rnode, racc at rptr[t]:rptr[t + 1]. An element whose points are all beyond
    2 eps (by its centroid cen (E, 3) and the radius rad (E,) of the sphere about it that
    holds the element, and by its plane) is skipped before its quadrature."""
    reach2 = 2.0 * eps
    for t in prange(tgt.shape[0]):
        d = np.empty(3)
        acc = np.zeros((3, 6))
        nu = 0
        for p in range(start[t], start[t + 1]):
            e = el[p]
            v0, v1, v2 = verts[e, 0], verts[e, 1], verts[e, 2]
            ax = (v1[1] - v0[1]) * (v2[2] - v0[2]) - (v1[2] - v0[2]) * (v2[1] - v0[1])
            ay = (v1[2] - v0[2]) * (v2[0] - v0[0]) - (v1[0] - v0[0]) * (v2[2] - v0[2])
            az = (v1[0] - v0[0]) * (v2[1] - v0[1]) - (v1[1] - v0[1]) * (v2[0] - v0[0])
            an = np.sqrt(ax * ax + ay * ay + az * az)
            area = 0.5 * an
            # lower bounds of the target's distance to the element: centroid minus radius, plane
            for c in range(3):
                d[c] = tgt[t, c] - cen[e, c]
                if periodic:
                    d[c] = wrap(d[c], box[c])
            dc = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            if dc - rad[e] >= reach2 or abs(d[0] * ax + d[1] * ay + d[2] * az) >= reach2 * an:
                continue
            nu += 1
            if mode == 1:
                continue
            # the element's image nearest the target (by centroid: the element is far smaller
            # than half the box), so that its points need no rounding of their own
            sx = d[0] - (tgt[t, 0] - cen[e, 0])
            sy = d[1] - (tgt[t, 1] - cen[e, 1])
            sz = d[2] - (tgt[t, 2] - cen[e, 2])
            acc[:, :] = 0.0
            for q in range(w.shape[0]):
                bq = (bary[q, 0], bary[q, 1], bary[q, 2])
                d[0] = tgt[t, 0] + sx - (bq[0] * v0[0] + bq[1] * v1[0] + bq[2] * v2[0])
                d[1] = tgt[t, 1] + sy - (bq[0] * v0[1] + bq[1] * v1[1] + bq[2] * v2[1])
                d[2] = tgt[t, 2] + sz - (bq[0] * v0[2] + bq[1] * v1[2] + bq[2] * v2[2])
                r = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
                A, C = _coef(r, eps)
                if A == 0.0 and C == 0.0:
                    continue
                C /= r * r
                s = w[q] * area
                for m in range(3):
                    sm = s * bq[m]
                    acc[m, 0] += sm * (A + C * d[0] * d[0])
                    acc[m, 1] += sm * (A + C * d[1] * d[1])
                    acc[m, 2] += sm * (A + C * d[2] * d[2])
                    acc[m, 3] += sm * C * d[0] * d[1]
                    acc[m, 4] += sm * C * d[0] * d[2]
                    acc[m, 5] += sm * C * d[1] * d[2]
            at = rptr[t] + 3 * (nu - 1)
            for m in range(3):
                rnode[at + m] = tris[e, m]
                for k in range(6):
                    racc[at + m, k] = acc[m, k]
        if mode == 1:
            rptr[t + 1] = 3 * nu


class BlobCoupling:
    """Local corrections that turn a cell's point-force coupling with a mesh into the blob's.

    mesh: SurfaceMesh (P1 tractions on flat triangles); eps (a-units): blob radius; box:
    period (3,) or None. Elements are integrated with a degree-5 rule on 16 sub-triangles.
    """

    def __init__(self, mesh, eps: float, box=None, reuse: float = 0.0):
        if not eps > 0:
            raise ValueError("blob radius eps must be > 0")
        self.mesh, self.eps = mesh, float(eps)
        # at_cells' rows memoised per cell on cubes of side reuse (a), as the near-wall correction
        self.memo = CubeRows(reuse, self.rows) if reuse > 0 else None
        self.box = None if box is None else np.asarray(box, float)
        self.reach = 2.0 * self.eps
        self._bary, self._w = subdivided_rule(5, 2)
        cen = mesh.centroids
        self._circ = float(np.linalg.norm(mesh.verts - cen[:, None, :], axis=2).max())
        self._node_tree = self._tree(mesh.nodes)
        self._elem_tree = self._tree(cen)
        self._tris = np.ascontiguousarray(mesh.tris, dtype=np.int64)  # once, not per stage
        self._cen = np.ascontiguousarray(cen, dtype=float)
        self._rad = np.ascontiguousarray(np.linalg.norm(mesh.verts - cen[:, None, :], axis=2).max(axis=1))

    def _wrap(self, p: np.ndarray) -> np.ndarray:
        if self.box is None:
            return p
        q = np.mod(p, self.box)
        return np.where(q >= self.box, 0.0, q)

    def _tree(self, p: np.ndarray) -> cKDTree:
        return cKDTree(self._wrap(p), boxsize=self.box) if self.box is not None else cKDTree(p)

    def at_nodes(self, src: np.ndarray, F: np.ndarray) -> np.ndarray:
        """Return (N, 3): sum over cells of (b - G)(y_n - x_k) F_k at the nodes (to add to the point sum)."""
        src, F = np.asarray(src, float).reshape(-1, 3), np.asarray(F, float).reshape(-1, 3)
        out = np.zeros((self.mesh.n_nodes, 3))
        if len(src) == 0:
            return out
        lists = self._node_tree.query_ball_point(self._wrap(src), self.reach)
        k = np.repeat(np.arange(len(src)), [len(x) for x in lists])
        if len(k) == 0:
            return out
        n = np.concatenate([np.asarray(x, np.int64) for x in lists])
        K = blob_minus_stokeslet(minimum_image(self.mesh.nodes[n] - src[k], self.box), self.eps)
        v = np.einsum("pij,pj->pi", K, F[k])
        for c in range(3):
            out[:, c] = np.bincount(n, weights=v[:, c], minlength=self.mesh.n_nodes)
        return out

    def rows(self, tgt: np.ndarray):
        """Return ((), rptr (P + 1,), rnode, racc) of at_cells' map of the nodal traction at tgt (P, 3)."""
        tgt = np.ascontiguousarray(tgt, dtype=float).reshape(-1, 3)
        P = len(tgt)
        rptr = np.zeros(P + 1, np.int64)
        if P == 0:
            return (), rptr, np.zeros(0, np.int64), np.zeros((0, 6))
        lists = self._elem_tree.query_ball_point(self._wrap(tgt), self.reach + self._circ)
        counts = np.array([len(x) for x in lists], np.int64)
        start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        el = (np.concatenate([np.asarray(x, np.int64) for x in lists if len(x)])
              if counts.sum() else np.zeros(0, np.int64))
        box = self.box if self.box is not None else np.ones(3)
        args = (tgt, start, el, self.mesh.verts, self._tris, self._bary, self._w, self.eps, box,
                self.box is not None, self._cen, self._rad)
        _surface_rows(*args, rptr, np.zeros(0, np.int64), np.zeros((0, 6)), 1)
        np.cumsum(rptr, out=rptr)
        rnode = np.zeros(rptr[-1], np.int64)
        racc = np.zeros((rptr[-1], 6))
        _surface_rows(*args, rptr, rnode, racc, 2)
        return (), rptr, rnode, racc

    def at_cells(self, tgt: np.ndarray, f: np.ndarray, keys: np.ndarray | None = None) -> np.ndarray:
        """Return (P, 3): integral over the walls of (b - G)(x_p - y) f(y) dS_y for P1 tractions f (N, 3).

        keys (P,): the targets' cell ids; with reuse > 0 the map is then memoised per key on
        cubes of side reuse (bem.wallflow.CubeRows: taken at the cube's centre)."""
        tgt = np.asarray(tgt, float).reshape(-1, 3)
        out = np.zeros((len(tgt), 3))
        if len(tgt) == 0:
            return out
        if keys is not None and self.memo is not None:
            order, _, start, size = self.memo.lookup(keys, tgt)
            u = np.zeros((len(tgt), 3))
            self.memo.apply(start, size, f, u)
            out[order] = -u
            return out
        _, rptr, rnode, racc = self.rows(tgt)
        _rows_apply(rptr[:-1].copy(), np.diff(rptr), rnode, racc, np.ascontiguousarray(f, dtype=float), out)
        return -out

"""Numba loops of the single-layer operator: operator rows at the nodes, velocity at points.

Conventions (docs/design.md): G = I/r + r r^T/r^3 without prefactor, f the traction of the
fluid on the wall (P1 nodal), and

    operator rows   out[3a+al, 3j+be] = (1/8pi) int G_al,be(x_{i0+a} - y) phi_j(y) dS(y)
    velocity        u(x) = -(1/8pi) int G(x - y) f(y) dS(y)          (v_inf not included)

Periodic G is J^E = S + R (design.md). S, the free-space Stokeslet of the image of each
element nearest the target, is integrated per (target, element) with tiered quadrature:
Duffy at a vertex the target sits on, a subdivided rule for near elements, a mid and a far
rule. R is smooth on the scale of the box, so remainder="nodes" uses it P1-interpolated: its
values at node pairs R(x_i - y_j - s_ij) (s_ij the minimum-image shift of the pair)
contracted with the consistent mass matrix. That differs from 'R of the element's image'
only on the rare (target, element) pairs where a vertex's minimum image is not the
element's image; those pairs get the exact correction G(r - s_ij) - G(r - s_e) (computed
in the S loop, where the element's shift is known). remainder="quadrature" instead evaluates R
at every quadrature point of the element's image; "edges" does so on near and mid elements and
integrates R on far elements by the edge-midpoint rule (degree 2), from one value per unique
mesh edge and target (half the look-ups of three points per element), corrected in the same
way where a midpoint's minimum image is not the element's.

The numba cores see arrays only; the Python wrappers below unpack SurfaceMesh, the Green
object and QuadratureParams. All cores are compiled with cache=True. Numba invalidates
that cache only when this file changes, not when pbem/greens.py (whose remainder_eval is
compiled into the periodic cores) does, so `numba_cache.drop_stale` below removes this module's
cache files whenever the source of greens.py or kernels.py differs from the one they were
compiled from.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from pbem.bem import quadrature as qd
from pbem.bem.greens import remainder_eval


from pbem.numba_cache import drop_stale  # noqa: E402

drop_stale(__file__, "greens.py")

INV8PI = 1.0 / (8.0 * math.pi)


# --------------------------------------------------------------------------- small helpers
@njit(cache=True, inline="always")
def _g6(rx, ry, rz):
    """Return the free-space Stokeslet (Gxx, Gyy, Gzz, Gxy, Gxz, Gyz) at r (no prefactor)."""
    # a tuple (not an out array) so LLVM keeps the six values in registers in the hot loops
    ir = 1.0 / math.sqrt(rx * rx + ry * ry + rz * rz)
    ir3 = ir * ir * ir
    return (ir + rx * rx * ir3, ir + ry * ry * ir3, ir + rz * rz * ir3,
            rx * ry * ir3, rx * rz * ir3, ry * rz * ir3)


@njit(cache=True, inline="always")
def _add_point(acc, c0, c1, c2, g0, g1, g2, g3, g4, g5):
    """Add c_m (g0..g5) to row m of acc (3, 6): one quadrature point's Stokeslet, P1-weighted."""
    for m in range(3):
        cm = c0 if m == 0 else (c1 if m == 1 else c2)
        acc[m, 0] += cm * g0
        acc[m, 1] += cm * g1
        acc[m, 2] += cm * g2
        acc[m, 3] += cm * g3
        acc[m, 4] += cm * g4
        acc[m, 5] += cm * g5


@njit(cache=True, inline="always")
def _nint(v):
    """Return the nearest integer to v as float (ties up; the same rule everywhere)."""
    return math.floor(v + 0.5)


@njit(cache=True)
def _apply_rule(xx, xy, xz, verts, e, bary, w, scale, acc):
    """Add scale * sum_q w_q phi_m(y_q) G(x - y_q) to acc (3, 6) for element e (x pre-shifted)."""
    for q in range(w.shape[0]):
        b0 = bary[q, 0]
        b1 = bary[q, 1]
        b2 = bary[q, 2]
        yx = b0 * verts[e, 0, 0] + b1 * verts[e, 1, 0] + b2 * verts[e, 2, 0]
        yy = b0 * verts[e, 0, 1] + b1 * verts[e, 1, 1] + b2 * verts[e, 2, 1]
        yz = b0 * verts[e, 0, 2] + b1 * verts[e, 1, 2] + b2 * verts[e, 2, 2]
        g0, g1, g2, g3, g4, g5 = _g6(xx - yx, xy - yy, xz - yz)
        c = scale * w[q]
        _add_point(acc, c * bary[q, 0], c * bary[q, 1], c * bary[q, 2], g0, g1, g2, g3, g4, g5)


@njit(cache=True)
def _apply_remainder(xx, xy, xz, verts, e, bary, w, scale, vals, h, buf, acc):
    """Add scale * sum_q w_q phi_m(y_q) R(x - y_q) to acc (3, 6) (x pre-shifted to the element image)."""
    for q in range(w.shape[0]):
        b0 = bary[q, 0]
        b1 = bary[q, 1]
        b2 = bary[q, 2]
        yx = b0 * verts[e, 0, 0] + b1 * verts[e, 1, 0] + b2 * verts[e, 2, 0]
        yy = b0 * verts[e, 0, 1] + b1 * verts[e, 1, 1] + b2 * verts[e, 2, 1]
        yz = b0 * verts[e, 0, 2] + b1 * verts[e, 1, 2] + b2 * verts[e, 2, 2]
        remainder_eval(vals, h, xx - yx, xy - yy, xz - yz, buf)
        c = scale * w[q]
        for m in range(3):
            cm = c * bary[q, m]
            for k in range(6):
                acc[m, k] += cm * buf[k]


@njit(cache=True)
def _scatter_block(out, a, col, g, c):
    """Add c * (symmetric 3x3 given as 6 components g) to out[3a:3a+3, col:col+3]."""
    out[3 * a, col] += c * g[0]
    out[3 * a, col + 1] += c * g[3]
    out[3 * a, col + 2] += c * g[4]
    out[3 * a + 1, col] += c * g[3]
    out[3 * a + 1, col + 1] += c * g[1]
    out[3 * a + 1, col + 2] += c * g[5]
    out[3 * a + 2, col] += c * g[4]
    out[3 * a + 2, col + 1] += c * g[5]
    out[3 * a + 2, col + 2] += c * g[2]


@njit(cache=True)
def _element_shift(x, point, periodic, box, n):
    """Set n (3,) to the lattice index of the image of `point` nearest x (zeros if not periodic)."""
    for k in range(3):
        n[k] = _nint((x[k] - point[k]) / box[k]) if periodic else 0.0


@njit(cache=True)
def _shift_correction(x, e, tris, nodes, verts, lam, areas, ne, box, dg):
    """Fill dg (3, 6) with G(x-v_m-t_m L) - G(x-v_m-n_e L) for vertices whose minimum image t_m differs.

    Return True when any vertex needed it. t_m = nint((x - node)/L) + lam[e, m] is the image the
    node-pair remainder used; n_e the element's image used for S.
    """
    any_diff = False
    for m in range(3):
        j = tris[e, m]
        t0 = _nint((x[0] - nodes[j, 0]) / box[0]) + lam[e, m, 0]
        t1 = _nint((x[1] - nodes[j, 1]) / box[1]) + lam[e, m, 1]
        t2 = _nint((x[2] - nodes[j, 2]) / box[2]) + lam[e, m, 2]
        for c in range(6):
            dg[m, c] = 0.0
        if t0 == ne[0] and t1 == ne[1] and t2 == ne[2]:
            continue
        any_diff = True
        rx = x[0] - verts[e, m, 0]
        ry = x[1] - verts[e, m, 1]
        rz = x[2] - verts[e, m, 2]
        a = _g6(rx - t0 * box[0], ry - t1 * box[1], rz - t2 * box[2])
        b = _g6(rx - ne[0] * box[0], ry - ne[1] * box[1], rz - ne[2] * box[2])
        for c in range(6):
            dg[m, c] = a[c] - b[c]
    return any_diff


@njit(cache=True)
def _quadrature_remainder(far, xs, verts, e, far_b, far_w, mid_b, mid_w, scale, vals, h, buf, acc):
    """Add R integrated with the far rule (far elements) or the mid rule (others) to acc."""
    if far:
        _apply_remainder(xs[0], xs[1], xs[2], verts, e, far_b, far_w, scale, vals, h, buf, acc)
    else:
        _apply_remainder(xs[0], xs[1], xs[2], verts, e, mid_b, mid_w, scale, vals, h, buf, acc)


@njit(cache=True)
def _edge_values(x, periodic, box, vals, h, mids, rbuf):
    """Fill rbuf (G, 6) with R(x - m_g - t_g L) at every edge midpoint m_g (t_g its minimum image)."""
    for g in range(mids.shape[0]):
        rx = x[0] - mids[g, 0]
        ry = x[1] - mids[g, 1]
        rz = x[2] - mids[g, 2]
        if periodic:
            rx -= box[0] * _nint(rx / box[0])
            ry -= box[1] * _nint(ry / box[1])
            rz -= box[2] * _nint(rz / box[2])
        remainder_eval(vals, h, rx, ry, rz, rbuf[g])


@njit(cache=True)
def _edge_remainder(x, e, ne, box, mids, eids, moff, rbuf, scale, acc):
    """Add R of element e's image ne, by the edge-midpoint rule (w 1/3, phi 1/2, 1/2, 0), to acc."""
    c6 = scale / 6.0  # weight 1/3 times phi 1/2, for both vertices k, k+1 of edge k
    for k in range(3):
        k1 = (k + 1) % 3
        g = eids[e, k]
        for c in range(6):
            acc[k, c] += c6 * rbuf[g, c]
            acc[k1, c] += c6 * rbuf[g, c]
        # the midpoint of this element's edge k is m_g + moff L; rbuf holds R for its minimum
        # image t, which in this element's frame is the image t - moff
        dx = x[0] - mids[g, 0] - moff[e, k, 0] * box[0]
        dy = x[1] - mids[g, 1] - moff[e, k, 1] * box[1]
        dz = x[2] - mids[g, 2] - moff[e, k, 2] * box[2]
        t0 = _nint(dx / box[0])
        t1 = _nint(dy / box[1])
        t2 = _nint(dz / box[2])
        if t0 != ne[0] or t1 != ne[1] or t2 != ne[2]:
            # R of image ne = R(r - tL) + G(r - tL) - G(r - ne L): J^E is the same either way
            ga = _g6(dx - t0 * box[0], dy - t1 * box[1], dz - t2 * box[2])
            gb = _g6(dx - ne[0] * box[0], dy - ne[1] * box[1], dz - ne[2] * box[2])
            for c in range(6):
                acc[k, c] += c6 * (ga[c] - gb[c])
                acc[k1, c] += c6 * (ga[c] - gb[c])


# --------------------------------------------------------------------------- operator rows
@njit(parallel=True, cache=True)
def _single_layer_rows(nodes, tris, verts, areas, cents, diam2, lam, periodic, rmode, box, vals, h,
                       mids, eids, moff, duffy_b, duffy_w, near_b, near_w, mid_b, mid_w, far_b, far_w,
                       near2, mid2, i0, i1, out, ncorr):
    """Add the S part of rows i0..i1 to out (3(i1-i0), 3N), plus the per-element R work of rmode.

    rmode 1 (node pairs): add the image-shift corrections; ncorr (i1-i0,) receives the number
    of corrected (target, element) pairs per row. rmode 2 (quadrature): add R integrated at
    the far rule on far elements and the mid rule on all others. rmode 3 (edges): as 2, but R
    on far elements by the edge-midpoint rule, from one evaluation per unique edge midpoint
    (mids (G, 3), eids (E, 3) edge k = vertices k, k+1, moff (E, 3, 3) lattice offsets).
    rmode 0: free space.
    """
    n_el = tris.shape[0]
    for a in prange(i1 - i0):
        i = i0 + a
        x = np.empty(3)
        xs = np.empty(3)
        ne = np.empty(3)
        acc = np.empty((3, 6))
        dg = np.empty((3, 6))
        buf = np.empty(6)
        # per-target midpoint values: allocated per row, so each thread owns its buffer
        rbuf = np.empty((mids.shape[0] if rmode == 3 else 1, 6))
        for k in range(3):
            x[k] = nodes[i, k]
        if rmode == 3:
            _edge_values(x, periodic, box, vals, h, mids, rbuf)
        nc = 0
        for e in range(n_el):
            kv = -1
            for m in range(3):
                if tris[e, m] == i:
                    kv = m
            if kv >= 0:
                # the target is vertex kv (up to a lattice vector): image that puts it on x
                _element_shift(x, verts[e, kv], periodic, box, ne)
            else:
                _element_shift(x, cents[e], periodic, box, ne)
            for k in range(3):
                xs[k] = x[k] - ne[k] * box[k]
            acc[:, :] = 0.0
            scale = areas[e] * INV8PI
            far = False
            if kv >= 0:
                _apply_rule(xs[0], xs[1], xs[2], verts, e, duffy_b[kv], duffy_w, scale, acc)
            else:
                d2 = 0.0
                for k in range(3):
                    d2 += (xs[k] - cents[e, k]) ** 2
                if d2 < near2 * diam2[e]:
                    _apply_rule(xs[0], xs[1], xs[2], verts, e, near_b, near_w, scale, acc)
                elif d2 < mid2 * diam2[e]:
                    _apply_rule(xs[0], xs[1], xs[2], verts, e, mid_b, mid_w, scale, acc)
                else:
                    far = True
                    _apply_rule(xs[0], xs[1], xs[2], verts, e, far_b, far_w, scale, acc)
            if rmode == 2 or (rmode == 3 and not far):
                _quadrature_remainder(far, xs, verts, e, far_b, far_w, mid_b, mid_w, scale, vals, h,
                                      buf, acc)
            elif rmode == 3:
                _edge_remainder(x, e, ne, box, mids, eids, moff, rbuf, scale, acc)
            for m in range(3):
                _scatter_block(out, a, 3 * tris[e, m], acc[m], 1.0)
            if rmode == 1:
                if _shift_correction(x, e, tris, nodes, verts, lam, areas, ne, box, dg):
                    nc += 1
                    # consistent element mass matrix: area/12 * (1 + delta_mm')
                    c0 = areas[e] / 12.0 * INV8PI
                    for m in range(3):
                        for mp in range(3):
                            cm = c0 * (2.0 if m == mp else 1.0)
                            _scatter_block(out, a, 3 * tris[e, mp], dg[m], cm)
        ncorr[a] = nc


@njit(parallel=True, cache=True)
def _remainder_rows(nodes, box, vals, h, mptr, mind, mval, i0, i1, out):
    """Add (1/8pi) sum_j R(x_i - y_j - s_ij) M_jk to out rows of targets i0..i1 (node pairs)."""
    n = nodes.shape[0]
    for a in prange(i1 - i0):
        i = i0 + a
        buf = np.empty(6)
        for j in range(n):
            rx = nodes[i, 0] - nodes[j, 0]
            ry = nodes[i, 1] - nodes[j, 1]
            rz = nodes[i, 2] - nodes[j, 2]
            rx -= box[0] * _nint(rx / box[0])
            ry -= box[1] * _nint(ry / box[1])
            rz -= box[2] * _nint(rz / box[2])
            remainder_eval(vals, h, rx, ry, rz, buf)
            for p in range(mptr[j], mptr[j + 1]):
                _scatter_block(out, a, 3 * mind[p], buf, mval[p] * INV8PI)


# --------------------------------------------------------------------------- velocity
@njit(cache=True)
def _graded_edges(center, width, grading, edges):
    """Write panel edges of [0, 1] graded geometrically towards `center` (smallest panel `width`).

    Return the number of panels. Panels grow by 1/grading away from center; width >= 0.5
    (or a non-positive width) gives the single panel [0, 1].
    """
    if width >= 0.5 or width <= 0.0:
        edges[0] = 0.0
        edges[1] = 1.0
        return 1
    width = max(width, 1e-9)
    # left of center, walking down to 0: count the edges first, then write them ascending
    nl = 0
    cur = width
    while center - cur > 0.0 and nl < 30:
        nl += 1
        cur /= grading
    edges[0] = 0.0
    cur = width
    for k in range(nl):
        edges[nl - k] = center - cur
        cur /= grading
    m = nl + 1
    if center > 0.0 and center < 1.0:
        edges[m] = center
        m += 1
    cur = width
    while center + cur < 1.0 and m < edges.shape[0] - 2:
        edges[m] = center + cur
        m += 1
        cur /= grading
    edges[m] = 1.0
    return m


@njit(cache=True)
def _near_singular(x, verts, e, areas, gs, gw, grading, scale, acc):
    """Add the near-singular integral of phi_m G(x - y) over element e to acc (3, 6).

    Split the triangle at the point p of the element closest to x into three sub-triangles
    (p, v_k, v_k+1), each with a Duffy map at p (radial s, angular t). The radial direction
    uses geometric panels towards s = 0 down to |x - p|, the angular direction panels towards
    the point of the far edge closest to p (where the integrand peaks when p is near the
    element's boundary). For x on the element (|x - p| ~ 0) it is the plain Duffy split.
    Scalar arithmetic throughout: the wall flow calls this for every near (cell, element)
    pair, where array temporaries cost more than the quadrature (docs/performance.md).
    """
    x0, x1, x2 = x[0], x[1], x[2]
    v00, v01, v02 = verts[e, 0, 0], verts[e, 0, 1], verts[e, 0, 2]
    v10, v11, v12 = verts[e, 1, 0], verts[e, 1, 1], verts[e, 1, 2]
    v20, v21, v22 = verts[e, 2, 0], verts[e, 2, 1], verts[e, 2, 2]
    # barycentric coordinates of the projection of x onto the plane
    e10, e11, e12 = v10 - v00, v11 - v01, v12 - v02
    e20, e21, e22 = v20 - v00, v21 - v01, v22 - v02
    d0, d1, d2 = x0 - v00, x1 - v01, x2 - v02
    a11 = e10 * e10 + e11 * e11 + e12 * e12
    a12 = e10 * e20 + e11 * e21 + e12 * e22
    a22 = e20 * e20 + e21 * e21 + e22 * e22
    det = a11 * a22 - a12 * a12
    r1 = d0 * e10 + d1 * e11 + d2 * e12
    r2 = d0 * e20 + d1 * e21 + d2 * e22
    l1 = (a22 * r1 - a12 * r2) / det
    l2 = (a11 * r2 - a12 * r1) / det
    bp0, bp1, bp2 = 1.0 - l1 - l2, l1, l2
    if bp0 < 0.0 or bp1 < 0.0 or bp2 < 0.0:
        # outside: closest point on the boundary (closest to x and to its projection alike)
        best = 1e300
        for k in range(3):
            ka = k
            kb = (k + 1) % 3
            pa0, pa1, pa2 = verts[e, ka, 0], verts[e, ka, 1], verts[e, ka, 2]
            ed0, ed1, ed2 = verts[e, kb, 0] - pa0, verts[e, kb, 1] - pa1, verts[e, kb, 2] - pa2
            t = ((x0 - pa0) * ed0 + (x1 - pa1) * ed1 + (x2 - pa2) * ed2) / (ed0 * ed0 + ed1 * ed1 + ed2 * ed2)
            t = min(1.0, max(0.0, t))
            q0, q1, q2 = pa0 + t * ed0, pa1 + t * ed1, pa2 + t * ed2
            dist = (x0 - q0) ** 2 + (x1 - q1) ** 2 + (x2 - q2) ** 2
            if dist < best:
                best = dist
                if k == 0:
                    bp0, bp1, bp2 = 1.0 - t, t, 0.0
                elif k == 1:
                    bp0, bp1, bp2 = 0.0, 1.0 - t, t
                else:
                    bp0, bp1, bp2 = t, 0.0, 1.0 - t
    p0 = bp0 * v00 + bp1 * v10 + bp2 * v20
    p1 = bp0 * v01 + bp1 * v11 + bp2 * v21
    p2 = bp0 * v02 + bp1 * v12 + bp2 * v22
    delta = math.sqrt((x0 - p0) ** 2 + (x1 - p1) ** 2 + (x2 - p2) ** 2)
    area = areas[e]
    ns = gs.shape[0]
    sedges = np.empty(64)
    tedges = np.empty(64)
    for k in range(3):
        ka = k
        kb = (k + 1) % 3
        pa0, pa1, pa2 = verts[e, ka, 0], verts[e, ka, 1], verts[e, ka, 2]
        pb0, pb1, pb2 = verts[e, kb, 0], verts[e, kb, 1], verts[e, kb, 2]
        ua0, ua1, ua2 = pa0 - p0, pa1 - p1, pa2 - p2
        ub0, ub1, ub2 = pb0 - p0, pb1 - p1, pb2 - p2
        c0 = ua1 * ub2 - ua2 * ub1
        c1 = ua2 * ub0 - ua0 * ub2
        c2 = ua0 * ub1 - ua1 * ub0
        sub = 0.5 * math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        # a target on (or within rounding of) an edge makes a sliver whose integral vanishes
        if sub <= 1e-9 * area:
            continue
        rmax = math.sqrt(max(ua0 * ua0 + ua1 * ua1 + ua2 * ua2, ub0 * ub0 + ub1 * ub1 + ub2 * ub2))
        nsp = _graded_edges(0.0, delta / rmax, grading, sedges)
        # angular peak: point of edge (pa, pb) closest to p, width ~ its distance (and delta)
        ab0, ab1, ab2 = pb0 - pa0, pb1 - pa1, pb2 - pa2
        lab2 = ab0 * ab0 + ab1 * ab1 + ab2 * ab2
        lab = math.sqrt(lab2)
        tc = min(1.0, max(0.0, -(ua0 * ab0 + ua1 * ab1 + ua2 * ab2) / lab2))
        dc2 = (ua0 + tc * ab0) ** 2 + (ua1 + tc * ab1) ** 2 + (ua2 + tc * ab2) ** 2
        ntp = _graded_edges(tc, math.sqrt(dc2 + delta * delta) / lab, grading, tedges)
        # barycentric coordinates of the vertices pa and pb
        ea0, ea1, ea2 = 1.0 if ka == 0 else 0.0, 1.0 if ka == 1 else 0.0, 1.0 if ka == 2 else 0.0
        eb0, eb1, eb2 = 1.0 if kb == 0 else 0.0, 1.0 if kb == 1 else 0.0, 1.0 if kb == 2 else 0.0
        for ip in range(nsp):
            s0 = sedges[ip]
            ds = sedges[ip + 1] - s0
            for qs in range(ns):
                s = s0 + ds * gs[qs]
                for it in range(ntp):
                    t0 = tedges[it]
                    dt = tedges[it + 1] - t0
                    for qt in range(ns):
                        t = t0 + dt * gs[qt]
                        # barycentric of y = p + s((1-t)(pa-p) + t(pb-p))
                        wa = s * (1.0 - t)
                        wb = s * t
                        b0 = (1.0 - s) * bp0 + wa * ea0 + wb * eb0
                        b1 = (1.0 - s) * bp1 + wa * ea1 + wb * eb1
                        b2 = (1.0 - s) * bp2 + wa * ea2 + wb * eb2
                        rx = x0 - (b0 * v00 + b1 * v10 + b2 * v20)
                        ry = x1 - (b0 * v01 + b1 * v11 + b2 * v21)
                        rz = x2 - (b0 * v02 + b1 * v12 + b2 * v22)
                        if rx * rx + ry * ry + rz * rz == 0.0:
                            continue  # a measure-zero point of an integrable singularity
                        g0, g1, g2, g3, g4, g5 = _g6(rx, ry, rz)
                        c = scale * 2.0 * sub * s * ds * dt * gw[qs] * gw[qt]
                        _add_point(acc, c * b0, c * b1, c * b2, g0, g1, g2, g3, g4, g5)


@njit(parallel=True, cache=True)
def _velocity_s(points, nodes, tris, verts, areas, cents, diam2, lam, periodic, rmode, box, vals, h,
                mids, eids, moff, f, mfe, gs, gw, grading, mid_b, mid_w, far_b, far_w, near2, mid2, u):
    """Add -(1/8pi) int G(x-y) f(y) dS (S part + the per-element R work of rmode) to u (P, 3).

    mfe (E, 3, 3): element mass matrix applied to the element's nodal f (for corrections).
    rmode as in _single_layer_rows.
    """
    n_el = tris.shape[0]
    for p in prange(points.shape[0]):
        x = np.empty(3)
        xs = np.empty(3)
        ne = np.empty(3)
        acc = np.empty((3, 6))
        dg = np.empty((3, 6))
        buf = np.empty(6)
        rbuf = np.empty((mids.shape[0] if rmode == 3 else 1, 6))
        for k in range(3):
            x[k] = points[p, k]
        if rmode == 3:
            _edge_values(x, periodic, box, vals, h, mids, rbuf)
        ux = 0.0
        uy = 0.0
        uz = 0.0
        for e in range(n_el):
            _element_shift(x, cents[e], periodic, box, ne)
            for k in range(3):
                xs[k] = x[k] - ne[k] * box[k]
            acc[:, :] = 0.0
            d2 = 0.0
            for k in range(3):
                d2 += (xs[k] - cents[e, k]) ** 2
            scale = areas[e] * INV8PI
            far = False
            if d2 < near2 * diam2[e]:
                _near_singular(xs, verts, e, areas, gs, gw, grading, INV8PI, acc)
            elif d2 < mid2 * diam2[e]:
                _apply_rule(xs[0], xs[1], xs[2], verts, e, mid_b, mid_w, scale, acc)
            else:
                far = True
                _apply_rule(xs[0], xs[1], xs[2], verts, e, far_b, far_w, scale, acc)
            if rmode == 2 or (rmode == 3 and not far):
                _quadrature_remainder(far, xs, verts, e, far_b, far_w, mid_b, mid_w, scale, vals, h,
                                      buf, acc)
            elif rmode == 3:
                _edge_remainder(x, e, ne, box, mids, eids, moff, rbuf, scale, acc)
            for m in range(3):
                j = tris[e, m]
                fx = f[j, 0]
                fy = f[j, 1]
                fz = f[j, 2]
                ux -= acc[m, 0] * fx + acc[m, 3] * fy + acc[m, 4] * fz
                uy -= acc[m, 3] * fx + acc[m, 1] * fy + acc[m, 5] * fz
                uz -= acc[m, 4] * fx + acc[m, 5] * fy + acc[m, 2] * fz
            if rmode == 1:
                if _shift_correction(x, e, tris, nodes, verts, lam, areas, ne, box, dg):
                    for m in range(3):
                        fx = mfe[e, m, 0] * INV8PI
                        fy = mfe[e, m, 1] * INV8PI
                        fz = mfe[e, m, 2] * INV8PI
                        ux -= dg[m, 0] * fx + dg[m, 3] * fy + dg[m, 4] * fz
                        uy -= dg[m, 3] * fx + dg[m, 1] * fy + dg[m, 5] * fz
                        uz -= dg[m, 4] * fx + dg[m, 5] * fy + dg[m, 2] * fz
        u[p, 0] += ux
        u[p, 1] += uy
        u[p, 2] += uz


@njit(parallel=True, cache=True)
def _velocity_r(points, nodes, box, vals, h, mf, u):
    """Add -(1/8pi) sum_j R(x - y_j - s_j) (M f)_j to u (P, 3) (P1-interpolated remainder)."""
    n = nodes.shape[0]
    for p in prange(points.shape[0]):
        buf = np.empty(6)
        ux = 0.0
        uy = 0.0
        uz = 0.0
        for j in range(n):
            rx = points[p, 0] - nodes[j, 0]
            ry = points[p, 1] - nodes[j, 1]
            rz = points[p, 2] - nodes[j, 2]
            rx -= box[0] * _nint(rx / box[0])
            ry -= box[1] * _nint(ry / box[1])
            rz -= box[2] * _nint(rz / box[2])
            remainder_eval(vals, h, rx, ry, rz, buf)
            fx = mf[j, 0]
            fy = mf[j, 1]
            fz = mf[j, 2]
            ux += buf[0] * fx + buf[3] * fy + buf[4] * fz
            uy += buf[3] * fx + buf[1] * fy + buf[5] * fz
            uz += buf[4] * fx + buf[5] * fy + buf[2] * fz
        u[p, 0] -= ux * INV8PI
        u[p, 1] -= uy * INV8PI
        u[p, 2] -= uz * INV8PI


# --------------------------------------------------------------------------- Python wrappers
def _mesh_arrays(mesh, box):
    """Return the contiguous per-element arrays the cores read (verts, areas, centroids, diam^2, lam)."""
    verts = np.ascontiguousarray(mesh.verts, dtype=np.float64)
    nodes = np.ascontiguousarray(mesh.nodes, dtype=np.float64)
    tris = np.ascontiguousarray(mesh.tris, dtype=np.int64)
    # lattice index of node minus unwrapped vertex (0 in free space)
    lam = np.rint((nodes[tris] - verts) / box).astype(np.float64)
    return (nodes, tris, verts, np.ascontiguousarray(mesh.areas), np.ascontiguousarray(mesh.centroids),
            np.ascontiguousarray(mesh.diameters ** 2), lam)


REMAINDER_MODES = {"nodes": 1, "quadrature": 2, "edges": 3}


def _edge_arrays(mesh, box, lam, build: bool):
    """Return (mids (G, 3), eids (E, 3), moff (E, 3, 3)) of the unique edges, or dummies unless build.

    Edge k of element e joins its vertices k and k+1. Two elements share an edge when they share
    its node pair and the lattice offset between its two nodes (a coarse periodic mesh could
    join the same pair twice, in different images). mids holds the midpoint from the unwrapped
    verts of the first owning element; moff[e, k] is element e's midpoint minus it, in units
    of L (nonzero across a periodic seam). Edges are numbered in order of first appearance so
    the element pass reads the midpoint buffer nearly in order.
    """
    if not build:
        return np.zeros((1, 3)), np.zeros((1, 3), dtype=np.int64), np.zeros((1, 3, 3))
    tris = np.asarray(mesh.tris, dtype=np.int64)
    verts = np.asarray(mesh.verts, dtype=np.float64)
    nxt = [1, 2, 0]
    a, b = tris, tris[:, nxt]
    la, lb = lam.astype(np.int64), lam[:, nxt].astype(np.int64)
    swap = (a > b)[..., None]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    dl = np.where(swap, la - lb, lb - la)  # lam(hi) - lam(lo): the pair's image offset
    key = np.column_stack([lo.reshape(-1), hi.reshape(-1), dl.reshape(-1, 3)])
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    eflat = rank[inv]
    emid = 0.5 * (verts + verts[:, nxt]).reshape(-1, 3)  # (3E, 3), row 3e+k
    mids = emid[np.sort(first)]  # from the first owner; the offsets below are relative to it
    moff = np.rint((emid - mids[eflat]) / box)
    return (np.ascontiguousarray(mids), np.ascontiguousarray(eflat.reshape(-1, 3)),
            np.ascontiguousarray(moff.reshape(-1, 3, 3)))


def _green_arrays(green):
    """Return (periodic, box (3,), vals, h) for a Green object: the table's arrays as remainder_eval reads them."""
    if getattr(green, "periodic", False):
        box = np.asarray(green.box, dtype=np.float64).reshape(3)
        vals, h = green.table.kernel_arrays()
        return (True, box, np.ascontiguousarray(vals, dtype=np.float64),
                np.ascontiguousarray(h, dtype=np.float64))
    return False, np.ones(3), np.zeros((1, 1, 1, 6)), np.ones(3)


def _remainder_mode(green, mesh, remainder: str) -> int:
    """Return the core's rmode (0 free space, 1 node pairs, 2 quadrature, 3 edges); check the table reach."""
    if not getattr(green, "periodic", False):
        return 0
    if remainder not in REMAINDER_MODES:
        raise ValueError(f"remainder must be one of {sorted(REMAINDER_MODES)}, got {remainder!r}")
    mode = REMAINDER_MODES[remainder]
    margin = np.min(getattr(green.table, "margin", 0.125 * np.min(green.box)))
    if mode >= 2 and mesh.n_elements and mesh.diameters.max() >= margin:
        # quadrature points of the centroid-nearest image reach |r_k| <= L_k/2 + diameter
        raise ValueError(f"remainder={remainder!r} needs element diameters < table margin {margin:g}")
    return mode


def operator_rules(quad):
    """Return the quadrature arrays of the operator: duffy (3, q, 3) per vertex, w, near, mid, far."""
    db, dw = qd.duffy_rule(quad.singular_order)
    duffy = np.ascontiguousarray(np.stack([qd.rotate_rule(db, k) for k in range(3)]))
    nb_, nw = qd.subdivided_rule(quad.near_degree, quad.near_levels)
    mb, mw = qd.triangle_rule(quad.mid_degree)
    fb, fw = qd.triangle_rule(quad.far_degree)
    return duffy, dw, nb_, nw, mb, mw, fb, fw


def assemble_rows(mesh, green, quad, i0: int, i1: int, out: np.ndarray | None = None,
                  *, remainder: str = "nodes", return_corrections: bool = False):
    """Fill out (3*(i1-i0), 3N) with operator rows of nodes i0..i1 (1/8pi int G phi_j dS) and return it.

    out may be C-ordered, F-ordered (e.g. a PETSc MatDense local array) or any strided float64
    view; it is overwritten. Rows are written by the thread owning the target, so there are
    no races in any layout (C order is fastest; numba compiles one specialisation per layout).
    Periodic green: remainder="nodes" (default) uses R at node pairs with the P1 mass matrix
    (O(h^2) in R, cost ~N per row); "quadrature" evaluates R at the element quadrature points
    (converged to the table tolerance, several times slower); "edges" is "quadrature" with R on
    far elements at the edge midpoints, evaluated once per unique edge (about half the
    look-ups). With return_corrections also
    return the number of (target, element) pairs that received an image-shift correction.
    """
    n = mesh.n_nodes
    if not (0 <= i0 <= i1 <= n):
        raise ValueError(f"row range [{i0}, {i1}) outside [0, {n}]")
    if out is None:
        out = np.zeros((3 * (i1 - i0), 3 * n))
    if out.shape != (3 * (i1 - i0), 3 * n) or out.dtype != np.float64:
        raise ValueError(f"out must be float64 of shape {(3 * (i1 - i0), 3 * n)}, got {out.dtype} {out.shape}")
    out[...] = 0.0
    rmode = _remainder_mode(green, mesh, remainder)
    periodic, box, vals, h = _green_arrays(green)
    nodes, tris, verts, areas, cents, diam2, lam = _mesh_arrays(mesh, box)
    rules = operator_rules(quad)
    edges = _edge_arrays(mesh, box, lam, rmode == 3)
    ncorr = np.zeros(i1 - i0, dtype=np.int64)
    _single_layer_rows(nodes, tris, verts, areas, cents, diam2, lam, periodic, rmode, box, vals, h,
                       *edges, *rules, quad.near_ratio ** 2, quad.mid_ratio ** 2, i0, i1, out, ncorr)
    if rmode == 1:
        M = mesh.mass_matrix().tocsr()
        M.sort_indices()
        _remainder_rows(nodes, box, vals, h, M.indptr.astype(np.int64), M.indices.astype(np.int64),
                        M.data.astype(np.float64), i0, i1, out)
    if return_corrections:
        return out, int(ncorr.sum())
    return out


def assemble(mesh, green, quad, *, remainder: str = "nodes") -> np.ndarray:
    """Return the full dense (3N, 3N) operator (C order)."""
    return assemble_rows(mesh, green, quad, 0, mesh.n_nodes, remainder=remainder)


def velocity(points, mesh, f, green, quad, *, remainder: str = "nodes",
             grading: float = 0.25) -> np.ndarray:
    """Return the disturbance velocity -(1/8pi) int G(x - y) f(y) dS at points (P, 3): (P, 3).

    f (N, 3) nodal P1 traction. Elements with dist(x, centroid) < near_ratio*diameter use the
    near-singular split rule (singular_order^2 points per radial panel, panels shrinking by
    `grading` down to the distance from x to the element); points on the wall are allowed.
    """
    points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    f = np.ascontiguousarray(np.asarray(f, dtype=np.float64).reshape(mesh.n_nodes, 3))
    rmode = _remainder_mode(green, mesh, remainder)
    periodic, box, vals, h = _green_arrays(green)
    nodes, tris, verts, areas, cents, diam2, lam = _mesh_arrays(mesh, box)
    gs, gw = qd._gauss01(quad.singular_order)
    mb, mw = qd.triangle_rule(quad.mid_degree)
    fb, fw = qd.triangle_rule(quad.far_degree)
    fe = f[tris]  # (E, 3, 3)
    mfe = np.ascontiguousarray((areas / 12.0)[:, None, None] * (fe + fe.sum(axis=1, keepdims=True)))
    u = np.zeros_like(points)
    edges = _edge_arrays(mesh, box, lam, rmode == 3)
    _velocity_s(points, nodes, tris, verts, areas, cents, diam2, lam, periodic, rmode, box, vals, h,
                *edges, f, mfe, gs, gw, grading, mb, mw, fb, fw, quad.near_ratio ** 2, quad.mid_ratio ** 2, u)
    if rmode == 1:
        mf = np.ascontiguousarray(mesh.mass_matrix() @ f)
        _velocity_r(points, nodes, box, vals, h, mf, u)
    return u

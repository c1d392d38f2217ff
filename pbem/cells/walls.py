"""Distances from points to the scene's bodies, and keeping cells out of them.

Pillars (square or circular, z-spanning) and spheres are handled analytically with their
periodic images: vectorised numpy, and the same projection compiled (`body_table`,
`push_out_cell`; `push_out_rows` loops it over rows) for the time step's sub-steps; no
meshing needed. Closed imported meshes are handled through their triangles (`MeshBodies`,
`mesh_distance`, `push_out_mesh`: the nearest point on the triangles, the sign from the
winding number), between steps only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from pbem.bem.greens import minimum_image
from pbem.cells.periodic import wrap
from pbem.scene import Body

from pbem.numba_cache import drop_stale  # noqa: E402

drop_stale(__file__, "periodic.py")  # nearest_body compiles periodic.wrap into this cache

SPHERE, CIRCLE, SQUARE = 0, 1, 2  # body kinds of body_table


def signed_distance(b: Body, p: np.ndarray, box) -> tuple[np.ndarray, np.ndarray]:
    """Return (distance (P,), outward unit normal of the nearest surface point (P, 3)) of body b.

    Negative distances are inside. For points on a square pillar's axis-aligned diagonal the
    normal is one of the two faces (any is valid).
    """
    p = np.asarray(p, float).reshape(-1, 3)
    nrm = np.zeros_like(p)
    if b.kind == "sphere":
        d = minimum_image(p - np.asarray(b.center, float), box)
        r = np.linalg.norm(d, axis=1)
        safe = np.where(r > 0, r, 1.0)
        nrm = np.where((r > 0)[:, None], d / safe[:, None], np.array([1.0, 0.0, 0.0]))
        return r - b.radius, nrm
    if b.kind != "pillar":
        return np.full(len(p), np.inf), nrm
    d = minimum_image(p - np.array([b.center[0], b.center[1], 0.0]), box)
    dx, dy = d[:, 0], d[:, 1]
    if b.section == "circle":
        r = np.hypot(dx, dy)
        safe = np.where(r > 0, r, 1.0)
        nrm[:, 0] = np.where(r > 0, dx / safe, 1.0)
        nrm[:, 1] = np.where(r > 0, dy / safe, 0.0)
        return r - b.radius, nrm
    h = b.side / 2
    ox, oy = np.abs(dx) - h, np.abs(dy) - h
    sx, sy = np.where(dx >= 0, 1.0, -1.0), np.where(dy >= 0, 1.0, -1.0)
    inside = (ox <= 0) & (oy <= 0)
    ex, ey = np.maximum(ox, 0.0), np.maximum(oy, 0.0)
    out_d = np.hypot(ex, ey)
    dist = np.where(inside, np.maximum(ox, oy), out_d)
    safe = np.where(out_d > 0, out_d, 1.0)
    nx = np.where(inside, np.where(ox >= oy, sx, 0.0), sx * ex / safe)
    ny = np.where(inside, np.where(ox >= oy, 0.0, sy), sy * ey / safe)
    nrm[:, 0], nrm[:, 1] = nx, ny
    return dist, nrm


def faxen_parallel(d: np.ndarray, a: float) -> np.ndarray:
    """Return the mobility (P,) of spheres of radius a at centre distances d (P,) from a plane
    no-slip wall, parallel to it, over 1/(6 pi mu a): Faxen's 1 - 9/16 s + 1/8 s^3 - 45/256 s^4
    - 1/16 s^5, s = a/d (<= 1); 1 at d = inf. The larger of the parallel and normal factors."""
    s = np.clip(a / np.maximum(np.asarray(d, float), a), 0.0, 1.0)
    return 1 - 9 / 16 * s + 1 / 8 * s**3 - 45 / 256 * s**4 - 1 / 16 * s**5


def nearest_wall(bodies, p: np.ndarray, box) -> tuple[np.ndarray, np.ndarray]:
    """Return (signed distance (P,), outward normal (P, 3)) to the nearest analytic body."""
    p = np.asarray(p, float).reshape(-1, 3)
    best = np.full(len(p), np.inf)
    nrm = np.zeros_like(p)
    for b in bodies:
        d, n = signed_distance(b, p, box)
        closer = d < best
        best = np.where(closer, d, best)
        nrm[closer] = n[closer]
    return best, nrm


def push_out(bodies, p: np.ndarray, box, clearance: float) -> tuple[np.ndarray, int]:
    """Return (points moved to at least `clearance` from every analytic body, number moved).

    A cell of radius a may touch a wall but not cross it: a centre closer than a is moved
    along the outward normal of the nearest surface point. Repeated (at most 4 times) for
    points near two bodies at once.
    """
    p = np.array(p, float).reshape(-1, 3)
    moved = np.zeros(len(p), bool)
    for _ in range(4):
        d, n = nearest_wall(bodies, p, box)
        bad = d < clearance * (1.0 - 1e-12)
        if not bad.any():
            break
        p[bad] += (clearance - d[bad])[:, None] * n[bad]
        moved |= bad
    return p, int(moved.sum())


def downstream_face(bodies, box) -> float | None:
    """Return the largest x of any analytic body's footprint (the paper's third-row face), or None."""
    xs = []
    for b in bodies:
        if b.kind in ("pillar", "sphere"):
            hx = b.half_extent_xy()[0]
            xs.append(b.center[0] + hx)
    return max(xs) if xs else None


def body_table(bodies) -> tuple[np.ndarray, np.ndarray]:
    """Return (kinds (B,) int64, params (B, 4): centre x, y, z and radius or half side) of the
    analytic bodies, in scene order, for push_out_cell and push_out_rows."""
    kinds, par = [], []
    for b in bodies:
        if b.kind == "sphere":
            kinds.append(SPHERE)
            par.append([b.center[0], b.center[1], b.center[2], b.radius])
        elif b.kind == "pillar":
            circle = b.section == "circle"
            kinds.append(CIRCLE if circle else SQUARE)
            par.append([b.center[0], b.center[1], 0.0, b.radius if circle else b.side / 2])
    return np.array(kinds, np.int64), np.array(par, float).reshape(-1, 4)


@njit(cache=True)
def nearest_body(x, y, z, kinds, par, box):
    """Return (signed distance, outward normal nx, ny, nz) of (x, y, z) to the nearest body."""
    best, bx, by, bz = np.inf, 0.0, 0.0, 0.0
    for b in range(kinds.shape[0]):
        dx = wrap(x - par[b, 0], box[0])
        dy = wrap(y - par[b, 1], box[1])
        nx = ny = nz = 0.0
        if kinds[b] == SPHERE:
            dz = wrap(z - par[b, 2], box[2])
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            if r > 0.0:
                nx, ny, nz = dx / r, dy / r, dz / r
            else:
                nx = 1.0
            d = r - par[b, 3]
        elif kinds[b] == CIRCLE:
            r = math.hypot(dx, dy)
            if r > 0.0:
                nx, ny = dx / r, dy / r
            else:
                nx = 1.0
            d = r - par[b, 3]
        else:
            h = par[b, 3]
            ox, oy = abs(dx) - h, abs(dy) - h
            sx = 1.0 if dx >= 0.0 else -1.0
            sy = 1.0 if dy >= 0.0 else -1.0
            if ox <= 0.0 and oy <= 0.0:
                d = max(ox, oy)
                if ox >= oy:
                    nx = sx
                else:
                    ny = sy
            else:
                ex, ey = max(ox, 0.0), max(oy, 0.0)
                d = math.hypot(ex, ey)
                nx, ny = sx * ex / d, sy * ey / d
        if d < best:
            best, bx, by, bz = d, nx, ny, nz
    return best, bx, by, bz


@njit(cache=True)
def push_out_cell(p, i, kinds, par, box, clearance) -> bool:
    """Move p[i] (in place) to at least `clearance` from every body, as push_out; return whether it moved."""
    hit = False
    for _ in range(4):
        d, nx, ny, nz = nearest_body(p[i, 0], p[i, 1], p[i, 2], kinds, par, box)
        if not d < clearance * (1.0 - 1e-12):
            break
        hit = True
        p[i, 0] += (clearance - d) * nx
        p[i, 1] += (clearance - d) * ny
        p[i, 2] += (clearance - d) * nz
    return hit


@njit(cache=True)
def push_out_rows(p, rows, kinds, par, box, clearance) -> int:
    """Move p[rows] (in place) to at least `clearance` from every body, as push_out; return how many moved.

    box (3,): the periodic lengths, 0 where not periodic.
    """
    moved = 0
    for i in rows:
        moved += push_out_cell(p, i, kinds, par, box, clearance)
    return moved


# --------------------------------------------------------------------------- imported meshes
@dataclass
class MeshBodies:
    """The closed imported bodies' triangles, for distances to them (mesh_distance).

    Triangles of body b are verts[start[b]:start[b + 1]]; centre and half are its bounding
    box. A body is one unit under the periodic images: a point is taken to the image nearest
    the box centre, so a body must be smaller than half the domain in each periodic direction
    (scene.py checks overlaps; a body that wraps around is not closed on its own).
    """

    names: list
    verts: np.ndarray   # (T, 3, 3)
    start: np.ndarray   # (B + 1,) int64
    centre: np.ndarray  # (B, 3)
    half: np.ndarray    # (B, 3)

    @property
    def n(self) -> int:
        return len(self.names)


def mesh_bodies(bodies, mesh) -> MeshBodies | None:
    """Return the closed imported bodies of a scene from its wall mesh (SurfaceMesh), or None.

    Open imported surfaces have no inside and are left out (cells are not kept off them).
    """
    if mesh is None:
        return None
    names, verts, start = [], [], [0]
    for i, b in enumerate(bodies):
        if b.kind != "mesh" or not mesh.body_closed[i]:
            continue
        v = mesh.verts[mesh.body == i]
        names.append(b.name)
        verts.append(v)
        start.append(start[-1] + len(v))
    if not names:
        return None
    lo = np.array([v.reshape(-1, 3).min(axis=0) for v in verts])
    hi = np.array([v.reshape(-1, 3).max(axis=0) for v in verts])
    return MeshBodies(names, np.ascontiguousarray(np.concatenate(verts)), np.array(start, np.int64),
                      0.5 * (lo + hi), 0.5 * (hi - lo))


@njit(cache=True, inline="always")
def _closest_on_triangle(px, py, pz, v):
    """Return the point of triangle v (3, 3) nearest to p (Ericson's region tests)."""
    ax, ay, az = v[0, 0], v[0, 1], v[0, 2]
    abx, aby, abz = v[1, 0] - ax, v[1, 1] - ay, v[1, 2] - az
    acx, acy, acz = v[2, 0] - ax, v[2, 1] - ay, v[2, 2] - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az
    bpx, bpy, bpz = px - v[1, 0], py - v[1, 1], pz - v[1, 2]
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return v[1, 0], v[1, 1], v[1, 2]
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        return ax + t * abx, ay + t * aby, az + t * abz
    cpx, cpy, cpz = px - v[2, 0], py - v[2, 1], pz - v[2, 2]
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return v[2, 0], v[2, 1], v[2, 2]
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        return ax + t * acx, ay + t * acy, az + t * acz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return (v[1, 0] + t * (v[2, 0] - v[1, 0]), v[1, 1] + t * (v[2, 1] - v[1, 1]),
                v[1, 2] + t * (v[2, 2] - v[1, 2]))
    den = 1.0 / (va + vb + vc)
    s, t = vb * den, vc * den
    return ax + s * abx + t * acx, ay + s * aby + t * acy, az + s * abz + t * acz


@njit(cache=True, inline="always")
def _solid_angle(px, py, pz, v):
    """Return the solid angle of triangle v (3, 3) seen from p, signed by its orientation
    (van Oosterom and Strackee 1983)."""
    ax, ay, az = v[0, 0] - px, v[0, 1] - py, v[0, 2] - pz
    bx, by, bz = v[1, 0] - px, v[1, 1] - py, v[1, 2] - pz
    cx, cy, cz = v[2, 0] - px, v[2, 1] - py, v[2, 2] - pz
    la = math.sqrt(ax * ax + ay * ay + az * az)
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    lc = math.sqrt(cx * cx + cy * cy + cz * cz)
    det = ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)
    den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (bx * cx + by * cy + bz * cz) * la
           + (cx * ax + cy * ay + cz * az) * lb)
    return 2.0 * math.atan2(det, den)


@njit(cache=True)
def mesh_nearest(x, y, z, verts, start, centre, half, box, cutoff):
    """Return (signed distance, outward normal nx, ny, nz, body) of (x, y, z) to the nearest mesh body.

    Negative inside (winding number |w| > 1/2, so either orientation works). Bodies whose
    bounding box is farther than cutoff are skipped: (inf, 0, 0, 0, -1) when all are.
    box (3,): periodic lengths, 0 where not periodic.
    """
    best, bx, by, bz, bb = np.inf, 0.0, 0.0, 0.0, -1
    for b in range(len(start) - 1):
        # the point's image nearest the body, then its distance to the bounding box
        qx = centre[b, 0] + wrap(x - centre[b, 0], box[0])
        qy = centre[b, 1] + wrap(y - centre[b, 1], box[1])
        qz = centre[b, 2] + wrap(z - centre[b, 2], box[2])
        ex = max(abs(qx - centre[b, 0]) - half[b, 0], 0.0)
        ey = max(abs(qy - centre[b, 1]) - half[b, 1], 0.0)
        ez = max(abs(qz - centre[b, 2]) - half[b, 2], 0.0)
        if ex * ex + ey * ey + ez * ez > cutoff * cutoff:
            continue
        d2, cx, cy, cz, tn = np.inf, 0.0, 0.0, 0.0, -1
        w = 0.0
        for t in range(start[b], start[b + 1]):
            sx, sy, sz = _closest_on_triangle(qx, qy, qz, verts[t])
            e = (qx - sx) ** 2 + (qy - sy) ** 2 + (qz - sz) ** 2
            if e < d2:
                d2, cx, cy, cz, tn = e, sx, sy, sz, t
            w += _solid_angle(qx, qy, qz, verts[t])
        inside = abs(w) > 2.0 * math.pi  # |winding number| > 1/2
        d = math.sqrt(d2)
        if d > 0.0:
            s = -1.0 if inside else 1.0
            nx, ny, nz = s * (qx - cx) / d, s * (qy - cy) / d, s * (qz - cz) / d
        else:  # on the surface: the triangle's normal, pointing away from the winding side
            v = verts[tn]
            ux, uy, uz = v[1, 0] - v[0, 0], v[1, 1] - v[0, 1], v[1, 2] - v[0, 2]
            wx, wy, wz = v[2, 0] - v[0, 0], v[2, 1] - v[0, 1], v[2, 2] - v[0, 2]
            nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
            nn = math.sqrt(nx * nx + ny * ny + nz * nz)
            sgn = 1.0 if w >= 0.0 else -1.0  # w > 0 near the surface: normals point outward
            nx, ny, nz = sgn * nx / nn, sgn * ny / nn, sgn * nz / nn
        sd = -d if inside else d
        if sd < best:
            best, bx, by, bz, bb = sd, nx, ny, nz, b
    return best, bx, by, bz, bb


@njit(cache=True)
def _mesh_distances(p, verts, start, centre, half, box, cutoff, d, n, body):
    for i in range(p.shape[0]):
        d[i], n[i, 0], n[i, 1], n[i, 2], body[i] = mesh_nearest(
            p[i, 0], p[i, 1], p[i, 2], verts, start, centre, half, box, cutoff)


def mesh_distance(mb: MeshBodies, p: np.ndarray, box, cutoff: float = np.inf
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (signed distance (P,), outward normal (P, 3), body (P,)) of p (P, 3) to mb's bodies.

    Distances beyond cutoff (to a body's bounding box) are reported as inf, body -1.
    """
    p = np.ascontiguousarray(np.asarray(p, float).reshape(-1, 3))
    d, n, body = np.empty(len(p)), np.zeros((len(p), 3)), np.empty(len(p), np.int64)
    L = np.array(box if box is not None else (0.0, 0.0, 0.0), float)
    _mesh_distances(p, mb.verts, mb.start, mb.centre, mb.half, L, float(cutoff), d, n, body)
    return d, n, body


def push_out_mesh(mb: MeshBodies, p: np.ndarray, box, clearance: float) -> tuple[np.ndarray, int]:
    """Return (points moved to at least `clearance` from every mesh body, number moved): push_out."""
    p = np.array(p, float).reshape(-1, 3)
    moved = np.zeros(len(p), bool)
    todo = np.arange(len(p))
    for _ in range(4):
        d, n, _ = mesh_distance(mb, p[todo], box, cutoff=clearance)
        bad = d < clearance * (1.0 - 1e-12)
        if not bad.any():
            break
        rows = todo[bad]
        p[rows] += (clearance - d[bad])[:, None] * n[bad]
        moved[rows] = True
        todo = rows
    return p, int(moved.sum())


class CellBodies:
    """The scene's bodies as the cells meet them: analytic ones, closed meshes, the compiled table.

    analytic: the pillars and spheres (exact distances); meshed: the closed imported bodies
    through their triangles (MeshBodies or None); table: (kinds, params, periodic lengths (0:
    none)) for the compiled sub-steps; x_face: the downstream face of the bodies (l_st's
    origin) or None.
    """

    def __init__(self, scene, mesh=None):
        self.box = scene.box
        self.analytic = [b for b in scene.bodies if b.kind in ("pillar", "sphere")]
        # closed imported bodies: cells are kept off them between steps (push_out_mesh)
        self.meshed = mesh_bodies(scene.bodies, mesh)
        self.table = (*body_table(self.analytic),
                      np.array(scene.box if scene.box is not None else (0.0, 0.0, 0.0), float))
        self.x_face = downstream_face(scene.bodies, scene.box)

    @property
    def any(self) -> bool:
        return bool(self.analytic) or self.meshed is not None

    def distance(self, p: np.ndarray, cutoff: float) -> np.ndarray:
        """Return the signed distance (P,) of points p (P, 3) to the nearest body; inf beyond cutoff of a mesh."""
        d = np.full(len(p), np.inf)
        if self.analytic:
            d = nearest_wall(self.analytic, p, self.box)[0]
        if self.meshed is not None:
            d = np.minimum(d, mesh_distance(self.meshed, p, self.box, cutoff)[0])
        return d

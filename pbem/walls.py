"""Distances from points to the scene's bodies, and keeping cells out of them.

Pillars (square or circular, z-spanning) and spheres are handled analytically with their
periodic images; imported meshes are not (cells near them are not projected). Vectorised
numpy, and the same projection compiled (`body_table`, `push_out_cell`; `push_out_rows` loops it over rows) for the time step's
sub-steps; no meshing needed.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .scene import Body

SPHERE, CIRCLE, SQUARE = 0, 1, 2  # body kinds of body_table


def _wrap(d: np.ndarray, L: float | None) -> np.ndarray:
    return d - L * np.rint(d / L) if L else d


def signed_distance(b: Body, p: np.ndarray, box) -> tuple[np.ndarray, np.ndarray]:
    """Return (distance (P,), outward unit normal of the nearest surface point (P, 3)) of body b.

    Negative distances are inside. For points on a square pillar's axis-aligned diagonal the
    normal is one of the two faces (any is valid).
    """
    p = np.asarray(p, float).reshape(-1, 3)
    L = box if box is not None else (None, None, None)
    nrm = np.zeros_like(p)
    if b.kind == "sphere":
        d = np.column_stack([_wrap(p[:, k] - b.center[k], L[k]) for k in range(3)])
        r = np.linalg.norm(d, axis=1)
        safe = np.where(r > 0, r, 1.0)
        nrm = np.where((r > 0)[:, None], d / safe[:, None], np.array([1.0, 0.0, 0.0]))
        return r - b.radius, nrm
    if b.kind != "pillar":
        return np.full(len(p), np.inf), nrm
    dx = _wrap(p[:, 0] - b.center[0], L[0])
    dy = _wrap(p[:, 1] - b.center[1], L[1])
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


@njit(cache=True, inline="always")
def _wrapped(d, L):
    return d - L * np.rint(d / L) if L > 0.0 else d


@njit(cache=True)
def nearest_body(x, y, z, kinds, par, box):
    """Return (signed distance, outward normal nx, ny, nz) of (x, y, z) to the nearest body."""
    best, bx, by, bz = np.inf, 0.0, 0.0, 0.0
    for b in range(kinds.shape[0]):
        dx = _wrapped(x - par[b, 0], box[0])
        dy = _wrapped(y - par[b, 1], box[1])
        nx = ny = nz = 0.0
        if kinds[b] == SPHERE:
            dz = _wrapped(z - par[b, 2], box[2])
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

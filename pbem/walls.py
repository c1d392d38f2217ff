"""Distances from points to the scene's bodies, and keeping cells out of them.

Pillars (square or circular, z-spanning) and spheres are handled analytically with their
periodic images; imported meshes are not (cells near them are not projected). Vectorised
numpy; no meshing needed.
"""

from __future__ import annotations

import numpy as np

from .scene import Body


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

"""Quadrature rules on a triangle, in barycentric coordinates (plain numpy).

Every rule is a pair (bary, w): bary (q, 3) barycentric points (rows sum to 1), w (q,)
weights summing to 1, so that  integral over T of g dS  ~=  area(T) * sum_q w_q g(y_q)  with
y_q = bary[q] @ verts (verts (3, 3), one vertex a row).

The symmetric rules (degrees 2, 4, 5, 6) are derived here by solving the moment equations
for their orbit parameters (Gauss-Newton on the exact monomial integrals); the other
degrees use a collapsed (conical) product of Gauss-Legendre rules. Nothing is tabulated
except the starting guesses, which only select the solution branch.
"""

from __future__ import annotations

from functools import lru_cache
from math import factorial

import numpy as np

MAX_SYMMETRIC_DEGREE = 6


def _gauss01(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Return n-point Gauss-Legendre nodes (n,) and weights (n,) on [0, 1] (weights sum to 1)."""
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (x + 1.0), 0.5 * w


def monomial_integral(p: int, q: int) -> float:
    """Return the area-normalised integral of b1**p * b2**q over a triangle (exact)."""
    # integral over the reference triangle (area 1/2) is p! q! / (p+q+2)!; divide by 1/2
    return 2.0 * factorial(p) * factorial(q) / factorial(p + q + 2)


def conical_rule(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Return a collapsed Gauss-Legendre product rule exact to `degree`: bary (q, 3), w (q,)."""
    # (u, v) in [0,1]^2 -> b1 = u, b2 = (1-u) v; Jacobian (1-u) raises the u-degree by one
    nu = (degree + 2 + 1) // 2
    nv = (degree + 1 + 1) // 2
    u, wu = _gauss01(max(nu, 1))
    v, wv = _gauss01(max(nv, 1))
    U, V = np.meshgrid(u, v, indexing="ij")
    W = np.outer(wu, wv) * (1.0 - U) * 2.0  # factor 2: normalise by the reference area 1/2
    b1 = U.ravel()
    b2 = ((1.0 - U) * V).ravel()
    bary = np.column_stack([1.0 - b1 - b2, b1, b2])
    return bary, W.ravel()


def _orbit_points(params: np.ndarray, n21: int, n111: int, centroid: bool):
    """Expand orbit parameters into barycentric points (q, 3) and weights (q,)."""
    pts, wts = [], []
    k = 0
    if centroid:
        pts.append([1 / 3, 1 / 3, 1 / 3])
        wts.append(params[k])
        k += 1
    for _ in range(n21):
        a, w = params[k], params[k + 1]
        k += 2
        b = 1.0 - 2.0 * a
        pts += [[b, a, a], [a, b, a], [a, a, b]]
        wts += [w] * 3
    for _ in range(n111):
        a, c, w = params[k], params[k + 1], params[k + 2]
        k += 3
        b = 1.0 - a - c
        pts += [[a, c, b], [a, b, c], [c, a, b], [c, b, a], [b, a, c], [b, c, a]]
        wts += [w] * 6
    return np.array(pts), np.array(wts)


def _moment_residual(bary: np.ndarray, w: np.ndarray, degree: int) -> np.ndarray:
    """Return rule-minus-exact integrals of all monomials b1^p b2^q with p+q <= degree."""
    res = []
    for p in range(degree + 1):
        for q in range(degree + 1 - p):
            res.append(np.sum(w * bary[:, 1] ** p * bary[:, 2] ** q) - monomial_integral(p, q))
    return np.array(res)


def _solve_symmetric(degree, n21, n111, centroid, guess):
    """Solve the moment equations for a fully symmetric rule by Gauss-Newton; return (bary, w)."""
    x = np.array(guess, dtype=float)

    def f(y):
        return _moment_residual(*_orbit_points(y, n21, n111, centroid), degree)

    for _ in range(100):
        r = f(x)
        if np.max(np.abs(r)) < 1e-15:
            break
        J = np.empty((len(r), len(x)))
        for k in range(len(x)):
            dx = np.zeros_like(x)
            dx[k] = 1e-7
            J[:, k] = (f(x + dx) - f(x - dx)) / 2e-7
        x = x - np.linalg.lstsq(J, r, rcond=None)[0]
    bary, w = _orbit_points(x, n21, n111, centroid)
    if np.max(np.abs(_moment_residual(bary, w, degree))) > 1e-13 or np.any(w <= 0) or np.any(bary < 0):
        raise RuntimeError(f"symmetric degree-{degree} rule did not converge")
    return bary, w


@lru_cache(maxsize=None)
def _triangle_rule_cached(degree: int):
    if degree <= 1:
        return np.array([[1 / 3, 1 / 3, 1 / 3]]), np.array([1.0])
    if degree == 2:
        # one S21 orbit: the interior 3-point rule (a = 1/6 solves the moments exactly)
        return _orbit_points(np.array([1 / 6, 1 / 3]), 1, 0, False)
    if degree in (3, 4):
        # 6 points, two S21 orbits, all weights positive (degree 3 has no cheaper positive rule)
        return _solve_symmetric(4, 2, 0, False, [0.45, 0.22, 0.09, 0.11])
    if degree == 5:
        # 7 points: centroid and two S21 orbits
        return _solve_symmetric(5, 2, 0, True, [0.22, 0.47, 0.13, 0.10, 0.13])
    if degree == 6:
        # 12 points: two S21 orbits and one S111 orbit
        return _solve_symmetric(6, 2, 1, False, [0.25, 0.12, 0.06, 0.05, 0.05, 0.31, 0.08])
    return conical_rule(degree)


def triangle_rule(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Return a rule exact for polynomials of total degree <= `degree`: bary (q, 3), w (q,)."""
    if degree < 0:
        raise ValueError("degree must be >= 0")
    bary, w = _triangle_rule_cached(int(degree))
    return bary.copy(), w.copy()


def duffy_rule(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Return an n*n Duffy rule for a 1/r singularity at vertex 0: bary (n*n, 3), w (n*n,).

    The square (s, t) in [0,1]^2 is collapsed onto vertex 0: y = v0 + s*((1-t)(v1-v0) + t(v2-v0)).
    The Jacobian 2*area*s cancels the 1/r singularity, so n*n Gauss-Legendre points integrate
    (smooth)/r to spectral accuracy. Weights include the Jacobian and sum to 1.
    """
    x, wx = _gauss01(n)
    S, T = np.meshgrid(x, x, indexing="ij")
    W = 2.0 * S * np.outer(wx, wx)  # 2*s: Jacobian divided by the area
    s, t = S.ravel(), T.ravel()
    bary = np.column_stack([1.0 - s, s * (1.0 - t), s * t])
    return bary, W.ravel()


def rotate_rule(bary: np.ndarray, k: int) -> np.ndarray:
    """Return bary (q, 3) with vertex 0 of the rule moved to vertex k (cyclic relabelling)."""
    out = np.empty_like(bary)
    for m in range(3):
        out[:, (k + m) % 3] = bary[:, m]
    return out


def subdivided_rule(degree: int, levels: int) -> tuple[np.ndarray, np.ndarray]:
    """Return a degree-`degree` rule on each of the 4**levels congruent sub-triangles: (q, 3), (q,)."""
    corners = [np.eye(3)]  # each entry: (3, 3) barycentric coordinates of a sub-triangle's vertices
    for _ in range(levels):
        nxt = []
        for c in corners:
            m01, m12, m20 = (c[0] + c[1]) / 2, (c[1] + c[2]) / 2, (c[2] + c[0]) / 2
            nxt += [np.array([c[0], m01, m20]), np.array([m01, c[1], m12]),
                    np.array([m20, m12, c[2]]), np.array([m12, m20, m01])]
        corners = nxt
    b, w = triangle_rule(degree)
    bary = np.concatenate([b @ c for c in corners])
    weights = np.tile(w, len(corners)) / len(corners)
    return bary, weights


def integrate(rule: tuple[np.ndarray, np.ndarray], verts: np.ndarray, g) -> float:
    """Return area * sum w g(y) for a callable g on points (q, 3) and a triangle verts (3, 3)."""
    bary, w = rule
    area = 0.5 * np.linalg.norm(np.cross(verts[1] - verts[0], verts[2] - verts[0]))
    return area * np.sum(w * g(bary @ verts))

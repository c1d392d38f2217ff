"""Coefficients of the second-order Runge-Kutta-Chebyshev method RKC2 (time.local = "rkc").

RKC2 (van der Houwen and Sommeijer 1980; Sommeijer, Shampine and Verwer 1997) is explicit
and stable on a stretch [-beta(s), 0] of the negative real axis that grows as ~0.65 s^2 with
its number of stages s: a step of s stages costs s evaluations where Heun sub-steps covering
the same stretch cost ~0.65 s^2. It suits the multirate step's local part (bonds and
dashpots), a gradient flow whose Jacobian has real eigenvalues. With damping eps the
stability polynomial stays within 1 - eps/3 or so of zero on the stretch, so stiff modes are
damped every step. A stage Y_j (Y_0 the step's start, F the rate, h the step):

    Y_1 = Y_0 + mut_1 h F(t + c_0 h, Y_0)
    Y_j = (1 - mu_j - nu_j) Y_0 + mu_j Y_{j-1} + nu_j Y_{j-2}
          + mut_j h F(t + c_{j-1} h, Y_{j-1}) + gt_j h F(t, Y_0),     j = 2..s;

the result is Y_s. c_j is stage j's time (from the recurrence applied to y' = 1), c_s = 1.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

DAMPING = 2.0 / 13.0  # eps: Sommeijer, Shampine and Verwer's choice


def _chebyshev(s: int, w: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (T_j(w), T_j'(w), T_j''(w)) for j = 0..s, arrays (s+1,)."""
    T, d1, d2 = np.zeros(s + 1), np.zeros(s + 1), np.zeros(s + 1)
    T[0], T[1], d1[1] = 1.0, w, 1.0
    for j in range(2, s + 1):
        T[j] = 2.0 * w * T[j - 1] - T[j - 2]
        d1[j] = 2.0 * T[j - 1] + 2.0 * w * d1[j - 1] - d1[j - 2]
        d2[j] = 4.0 * d1[j - 1] + 2.0 * w * d2[j - 1] - d2[j - 2]
    return T, d1, d2


def rkc_coefficients(s: int, eps: float | None = None) -> tuple[np.ndarray, ...]:
    """Return (mu, nu, mut, gt, c) (s+1,) each, index j the stage, for s >= 2 stages."""
    return _coefficients(s, DAMPING if eps is None else eps)


@lru_cache(maxsize=None)
def _coefficients(s: int, eps: float) -> tuple[np.ndarray, ...]:
    if s < 2:
        raise ValueError(f"RKC2 needs at least 2 stages, got {s}")
    w0 = 1.0 + eps / s**2
    T, d1, d2 = _chebyshev(s, w0)
    w1 = d1[s] / d2[s]
    b = np.zeros(s + 1)
    b[2:] = d2[2:] / d1[2:] ** 2
    b[0] = b[1] = b[2]
    a = 1.0 - b * T
    mu, nu, mut, gt, c = (np.zeros(s + 1) for _ in range(5))
    mut[1] = b[1] * w1
    c[1] = mut[1]
    for j in range(2, s + 1):
        mu[j] = 2.0 * w0 * b[j] / b[j - 1]
        nu[j] = -b[j] / b[j - 2]
        mut[j] = 2.0 * w1 * b[j] / b[j - 1]
        gt[j] = -a[j - 1] * mut[j]
        c[j] = mu[j] * c[j - 1] + nu[j] * c[j - 2] + mut[j] + gt[j]
    return mu, nu, mut, gt, c


def rkc_boundary(s: int, eps: float | None = None) -> float:
    """Return beta(s): RKC2 with s stages is stable for h lambda in [-beta, 0]."""
    eps = DAMPING if eps is None else eps
    w0 = 1.0 + eps / s**2
    _, d1, d2 = _chebyshev(s, w0)
    return (w0 + 1.0) * d2[s] / d1[s]


def rkc_plan(rho_h: float, max_stages: int, eps: float | None = None) -> tuple[int, int]:
    """Return (steps m, stages s): the fewest steps of at most max_stages stages, then the
    fewest stages, with h rho / m within beta(s); rho_h is the spectral radius times the step."""
    m = max(1, int(np.ceil(rho_h / rkc_boundary(max_stages, eps))))
    s = 2
    while s < max_stages and rkc_boundary(s, eps) < rho_h / m:
        s += 1
    return m, s


def rkc_polynomial(s: int, z: np.ndarray, eps: float | None = None) -> np.ndarray:
    """Return the stability function R_s(z) of one RKC2 step (for tests), by the recurrence."""
    mu, nu, mut, gt, _ = rkc_coefficients(s, eps)
    z = np.asarray(z, dtype=complex)
    y0 = np.ones_like(z)
    y2, y1 = y0, y0 + mut[1] * z * y0
    for j in range(2, s + 1):
        y2, y1 = y1, (1 - mu[j] - nu[j]) * y0 + mu[j] * y1 + nu[j] * y2 + mut[j] * z * y1 + gt[j] * z * y0
    return y1

"""RKC2's coefficients (cells.rkc): stability on its stretch, order 2, stage times, the plan."""

import math

import numpy as np
import pytest

from pbem.cells.rkc import DAMPING, rkc_boundary, rkc_coefficients, rkc_plan, rkc_polynomial


@pytest.mark.parametrize("s", [2, 3, 5, 8, 16, 33, 64])
def test_stable_and_damped_on_the_stretch(s):
    """|R_s(z)| <= 1 on [-beta(s), 0] (Sommeijer, Shampine and Verwer 1997), and the stiff part is damped."""
    b = rkc_boundary(s)
    z = np.linspace(-b, 0.0, 20001)
    R = np.abs(rkc_polynomial(s, z))
    assert R.max() <= 1.0 + 1e-12
    # the damping eps keeps the stiff part off |R| = 1
    assert R[z < -b / 4].max() < 1.0 - DAMPING / 5
    # beta ~ 2/3 (s^2 - 1)(1 - 2 eps / 15) for eps -> 0; the damped one is shorter
    assert b <= 2.0 / 3.0 * (s * s - 1) * 1.001 + 1e-9


@pytest.mark.parametrize("s", [2, 4, 16])
def test_second_order(s):
    """R_s(z) - exp(z) = O(z^3): the observed order of the polynomial's local error is 3."""
    z = -np.array([1e-2, 5e-3, 2.5e-3])
    e = np.abs(rkc_polynomial(s, z).real - np.exp(z))
    rate = np.polyfit(np.log(-z), np.log(e), 1)[0]
    assert abs(rate - 3.0) < 0.1, rate


@pytest.mark.parametrize("s", [2, 7, 16])
def test_stage_times(s):
    """c_s = 1 (y' = 1 is integrated exactly), c increasing within [0, 1]."""
    c = rkc_coefficients(s)[4]
    assert c[0] == 0.0 and abs(c[-1] - 1.0) < 1e-12
    assert (np.diff(c) > 0).all() and c.max() <= 1.0 + 1e-12


def test_linear_forcing_exact():
    """y' = -lam (y - t): RKC2 reproduces the exact solution's particular part y = t - 1/lam."""
    lam, h, s = 50.0, 1.0, 16
    mu, nu, mut, gt, c = rkc_coefficients(s)
    assert rkc_boundary(s) >= lam * h
    f = lambda t, y: -lam * (y - t)  # noqa: E731
    y0 = 2.0 - 1.0 / lam  # on the particular solution at t = 2
    Y = [y0, y0 + mut[1] * h * f(2.0, y0)]
    for j in range(2, s + 1):
        Y.append((1 - mu[j] - nu[j]) * y0 + mu[j] * Y[-1] + nu[j] * Y[-2]
                 + mut[j] * h * f(2.0 + c[j - 1] * h, Y[-1]) + gt[j] * h * f(2.0, y0))
    assert abs(Y[-1] - (3.0 - 1.0 / lam)) < 1e-12


@pytest.mark.parametrize("rho_h, most", [(1.5, 16), (40.0, 16), (1454.0, 16), (1454.0, 40), (3.0, 2)])
def test_plan_covers_the_spectrum(rho_h, most):
    m, s = rkc_plan(rho_h, most)
    assert 2 <= s <= most and rkc_boundary(s) >= rho_h / m - 1e-12
    assert m == max(1, math.ceil(rho_h / rkc_boundary(most)))
    assert s == 2 or rkc_boundary(s - 1) < rho_h / m


def test_needs_two_stages():
    with pytest.raises(ValueError, match="at least 2 stages"):
        rkc_coefficients(1)

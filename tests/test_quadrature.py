"""Triangle rules: exactness on polynomials, Duffy rule on 1/r, subdivided rules."""

from math import factorial

import numpy as np
import pytest

from pbem.bem import quadrature as qd

TRI = np.array([[0.3, -0.2, 0.1], [1.4, 0.1, -0.3], [0.2, 0.9, 0.5]])  # a generic 3D triangle


def _exact_monomial(p, q):
    """Area-normalised integral of b1^p b2^q (independent formula: Dirichlet integral)."""
    return 2.0 * factorial(p) * factorial(q) / factorial(p + q + 2)


@pytest.mark.parametrize("degree", range(1, 11))
def test_rule_exact_to_its_degree(degree):
    bary, w = qd.triangle_rule(degree)
    assert bary.shape == (len(w), 3)
    assert np.allclose(bary.sum(axis=1), 1.0, atol=1e-15)
    assert np.all(bary >= 0) and np.all(w > 0)  # interior points, positive weights
    assert abs(w.sum() - 1.0) < 1e-14
    worst = max(abs(np.sum(w * bary[:, 1] ** p * bary[:, 2] ** q) - _exact_monomial(p, q))
                for p in range(degree + 1) for q in range(degree + 1 - p))
    assert worst < 1e-14


@pytest.mark.parametrize("degree", [1, 2, 4, 5, 6])
def test_rule_not_exact_beyond_its_degree(degree):
    # the degree claim is sharp: some monomial of degree+1 is missed
    bary, w = qd.triangle_rule(degree)
    d = degree + 1
    worst = max(abs(np.sum(w * bary[:, 1] ** p * bary[:, 2] ** (d - p)) - _exact_monomial(p, d - p))
                for p in range(d + 1))
    assert worst > 1e-8


def test_point_counts_of_symmetric_rules():
    assert [len(qd.triangle_rule(d)[1]) for d in (1, 2, 3, 4, 5, 6)] == [1, 3, 6, 6, 7, 12]


def test_rule_on_physical_triangle_integrates_cubic_in_xyz():
    # x^2 y + z over TRI by degree 3 vs. degree 10 (both exact for a cubic)
    g = lambda y: y[:, 0] ** 2 * y[:, 1] + y[:, 2]
    assert abs(qd.integrate(qd.triangle_rule(3), TRI, g) - qd.integrate(qd.triangle_rule(10), TRI, g)) < 1e-14


@pytest.mark.parametrize("levels", [0, 1, 2])
def test_subdivided_rule_exact_and_normalised(levels):
    bary, w = qd.subdivided_rule(5, levels)
    assert len(w) == 7 * 4 ** levels
    assert abs(w.sum() - 1.0) < 1e-14
    worst = max(abs(np.sum(w * bary[:, 1] ** p * bary[:, 2] ** q) - _exact_monomial(p, q))
                for p in range(6) for q in range(6 - p))
    assert worst < 1e-14


def test_subdivision_improves_a_non_polynomial():
    g = lambda y: np.exp(3 * y[:, 0]) * np.cos(2 * y[:, 1])
    ref = qd.integrate(qd.subdivided_rule(10, 3), TRI, g)
    e0 = abs(qd.integrate(qd.subdivided_rule(2, 0), TRI, g) - ref)
    e2 = abs(qd.integrate(qd.subdivided_rule(2, 2), TRI, g) - ref)
    assert e2 < e0 / 30  # composite degree-2 rule: error ~ h^3, h halved twice -> ~64x


def _inv_r_from_vertex0(v):
    """Closed form of int_T 1/|y - v0| dS: in polar coordinates around v0, h*ln(sec+tan) over the angle."""
    a, b, c = v
    e = c - b
    foot = b + np.dot(a - b, e) / np.dot(e, e) * e  # foot of the perpendicular from v0 onto line bc
    h = np.linalg.norm(a - foot)
    u = e / np.linalg.norm(e)
    tb, tc = np.dot(b - foot, u), np.dot(c - foot, u)  # signed positions along the line
    # angle phi from the perpendicular: tan(phi) = t/h; int sec(phi) dphi = asinh(tan(phi))
    return h * (np.arcsinh(tc / h) - np.arcsinh(tb / h))


@pytest.mark.parametrize("tri", [TRI, np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]),
                                 np.array([[0, 0, 0], [3.0, 0.2, 0], [2.9, 0.5, 0.1]])])
def test_duffy_integrates_inverse_distance_from_vertex(tri):
    bary, w = qd.duffy_rule(16)
    assert abs(w.sum() - 1.0) < 1e-14
    val = qd.integrate((bary, w), tri, lambda y: 1.0 / np.linalg.norm(y - tri[0], axis=1))
    ref = _inv_r_from_vertex0(tri)
    assert abs(val - ref) < 1e-12 * ref, (val, ref)


def test_duffy_converges_fast_where_plain_rules_do_not():
    g = lambda y: 1.0 / np.linalg.norm(y - TRI[0], axis=1)
    ref = _inv_r_from_vertex0(TRI)
    errs = [abs(qd.integrate(qd.duffy_rule(n), TRI, g) - ref) / ref for n in (4, 6, 8, 10)]
    plain = abs(qd.integrate(qd.subdivided_rule(5, 2), TRI, g) - ref) / ref  # 112 points
    assert errs[1] < 1e-5 and plain > 1e-3  # 36 Duffy points beat 112 regular ones by 1000x
    assert all(b < a / 10 for a, b in zip(errs, errs[1:]))  # spectral convergence


def test_rotated_duffy_puts_singular_point_at_vertex_k():
    bary, w = qd.duffy_rule(16)
    for k in range(3):
        rb = qd.rotate_rule(bary, k)
        g = lambda y: 1.0 / np.linalg.norm(y - TRI[k], axis=1)
        ref = _inv_r_from_vertex0(np.roll(TRI, -k, axis=0))
        assert abs(qd.integrate((rb, w), TRI, g) - ref) < 1e-12 * ref

"""Physics and exactness checks of pbem.bem.greens: Stokeslet, Beenakker Ewald sum, remainder table.

Errors are absolute, in units of g_scale(box) = 2/min(L) unless stated otherwise.
"""

import json
import math

import numpy as np
import pytest

from pbem.bem.ewald import EwaldParams, choose_ewald, default_xi, g_scale, paper_ewald
from pbem.bem.greens import (FreeSpace, Periodic, RemainderTable, TableTooLarge, ewald_direct,
                             make_green, minimum_image, remainder_direct, remainder_eval, stokeslet,
                             stokeslet_eval)

PAPER_BOX = (175.0, 50.0, 50.0)
CUBE = (50.0, 50.0, 50.0)
HASIMOTO_SC = 2.837297       # simple cubic lattice: mobility (1/6 pi a)(1 - 2.837297 a/L + ...)


def _points(box, n, seed, frac=0.5):
    """Return n points in the cell |r_k| <= frac*L_k (uniform)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (n, 3)) * np.asarray(box) * frac


def _table_points(table, n, seed):
    """Return n points in the table's valid region, half of them with coordinates in the outer 10%."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0, 1, (n, 3))
    near = rng.uniform(0.9, 1.0, (n // 2, 3))
    u[: n // 2] = np.where(rng.uniform(size=(n // 2, 3)) < 0.5, near, u[: n // 2])
    return u * table.upper * rng.choice([-1.0, 1.0], size=(n, 3))


@pytest.fixture(scope="module")
def ref_paper_box():
    """Return tight Ewald parameters (1e-11) for the paper box."""
    return choose_ewald(PAPER_BOX, 1e-11)


# ---------------------------------------------------------------- free-space Stokeslet
def test_stokeslet_is_divergence_free_and_njit_matches():
    """dS_ij/dx_i = 0 (incompressibility) by central differences; stokeslet_eval equals stokeslet."""
    r = np.array([0.7, -1.3, 0.4])
    eps = 1e-5
    div = sum((stokeslet(r + eps * e) - stokeslet(r - eps * e))[i] / (2 * eps)
              for i, e in enumerate(np.eye(3)))
    assert np.abs(div).max() < 1e-8
    out = np.empty(6)
    stokeslet_eval(*r, out)
    S = stokeslet(r)
    assert np.allclose(out, [S[0, 0], S[1, 1], S[2, 2], S[0, 1], S[0, 2], S[1, 2]], rtol=1e-15, atol=0)
    # trace of I/r + rr/r^3 is 4/r
    assert np.trace(S) == pytest.approx(4 / np.linalg.norm(r), rel=1e-14)


# ---------------------------------------------------------------- parameters
def test_choose_ewald_defaults_and_dict():
    """Default xi for a cube is ~ sqrt(pi)/V^(1/3); explicit xi is honoured; to_dict is JSON-ready."""
    p = choose_ewald(CUBE, 1e-6)
    assert p.xi == pytest.approx(math.sqrt(math.pi) / 50.0, rel=0.1)
    q = choose_ewald(PAPER_BOX, 1e-6, xi=0.1)
    assert q.xi == 0.1 and q.mode == "tol" and q.rc > 0 and q.kc > 0
    d = json.loads(json.dumps(paper_ewald(PAPER_BOX).to_dict()))
    assert d["mode"] == "paper" and d["images"] == 3
    assert d["xi"] == pytest.approx(default_xi(PAPER_BOX))
    with pytest.raises(ValueError):
        EwaldParams(box=CUBE, xi=0.1, mode="tol")


# ---------------------------------------------------------------- direct Ewald sum
def test_xi_independence(ref_paper_box):
    """J^E does not depend on the splitting parameter: xi x3 and x0.4 agree to 1e-9 at tol 1e-10."""
    r = _points(PAPER_BOX, 150, 1)
    p = choose_ewald(PAPER_BOX, 1e-10)
    J = ewald_direct(r, p)
    for f in (3.0, 0.4):
        Jf = ewald_direct(r, choose_ewald(PAPER_BOX, 1e-10, xi=f * p.xi))
        assert np.abs(Jf - J).max() / g_scale(PAPER_BOX) < 1e-9


def test_symmetries():
    """J(r) = J(-r) and J_ab = J_ba (reciprocity of the periodic Stokeslet)."""
    p = choose_ewald(PAPER_BOX, 1e-10)
    r = _points(PAPER_BOX, 100, 2)
    J = ewald_direct(r, p)
    assert np.abs(J - ewald_direct(-r, p)).max() / g_scale(PAPER_BOX) < 1e-12
    assert np.abs(J - np.swapaxes(J, -1, -2)).max() == 0.0


@pytest.mark.parametrize("box", [PAPER_BOX, CUBE])
def test_periodicity(box):
    """J(r + L_k e_k) = J(r) summed without wrapping (the image sums themselves are periodic)."""
    p = choose_ewald(box, 1e-10)
    r = _points(box, 60, 3)
    J = ewald_direct(r, p, wrap=False)
    for k in range(3):
        shift = np.zeros(3)
        shift[k] = box[k]
        Js = ewald_direct(r + shift, p, wrap=False)
        assert np.abs(Js - J).max() / g_scale(box) < 1e-9


@pytest.mark.parametrize("L", [1.0, 50.0])
def test_cubic_lattice_self_mobility(L):
    """R(0) = -(4/3) 2.837297/L I for a simple cubic lattice (Hasimoto), to 1e-6 relative."""
    R0 = remainder_direct(np.zeros(3), choose_ewald((L, L, L), 1e-12))
    expected = -(4.0 / 3.0) * HASIMOTO_SC / L
    assert np.allclose(np.diag(R0), expected, rtol=1e-6, atol=0)
    assert np.abs(R0 - np.diag(np.diag(R0))).max() < 1e-12 / L


def test_remainder_near_origin():
    """J^I - S: the series (xi r < 1) matches eqs 2.5-2.6, is continuous at xi r = 1; R is smooth at 0."""
    p = choose_ewald(PAPER_BOX, 1e-12)
    e = np.array([0.6, -0.48, 0.64])                    # unit vector
    R0 = remainder_direct(np.zeros(3), p)
    # the series/closed-form switch sits at xi r = 1: values just either side agree
    r1 = np.array([(1 - 1e-12) / p.xi * e, (1 + 1e-12) / p.xi * e])
    Ra, Rb = remainder_direct(r1, p)
    assert np.abs(Ra - Rb).max() / g_scale(PAPER_BOX) < 1e-11
    # series route (remainder_direct) against the closed-form route J^E - S (ewald_direct uses
    # eqs 2.5-2.6 for every image) where the latter has not yet lost digits
    for x in (0.3, 0.5, 0.9):
        r = x / p.xi * e
        assert np.abs(remainder_direct(r, p) - (ewald_direct(r, p) - stokeslet(r))).max() \
            / g_scale(PAPER_BOX) < 1e-12
    # smooth at 0: R(eps e) - R(0) = O(eps^2), and J^E - S reproduces R at moderate r
    for eps in (1e-3, 1e-2):
        assert np.abs(remainder_direct(eps * e, p) - R0).max() < 1e-3 * eps ** 2 + 1e-15
    r5 = 5.0 * e
    assert np.abs(remainder_direct(r5, p) - (ewald_direct(r5, p) - stokeslet(r5))).max() < 1e-13


def test_paper_mode_converges(ref_paper_box):
    """The paper's truncation (images=3) is within 1% of the converged sum and converges with images."""
    r = _points(PAPER_BOX, 150, 4)
    J = ewald_direct(r, ref_paper_box)
    errs = [np.abs(ewald_direct(r, paper_ewald(PAPER_BOX, images=n)) - J).max() / g_scale(PAPER_BOX)
            for n in (2, 3, 4, 5)]
    assert errs[1] < 1e-2                       # the paper: "less than 1%" at lambda_max = 3
    assert all(b < 0.1 * a for a, b in zip(errs, errs[1:]))
    assert errs[-1] < 1e-6
    Jc = ewald_direct(_points(CUBE, 50, 5), choose_ewald(CUBE, 1e-11))
    Jp = ewald_direct(_points(CUBE, 50, 5), paper_ewald(CUBE, images=2))
    assert np.abs(Jp - Jc).max() / g_scale(CUBE) < 1e-6


# ---------------------------------------------------------------- remainder table
@pytest.mark.parametrize("box,tol", [(PAPER_BOX, 1e-4), (PAPER_BOX, 1e-6), (CUBE, 1e-4), (CUBE, 1e-6)])
def test_table_accuracy(box, tol):
    """Tricubic table vs remainder_direct below tol over the whole valid region, faces included."""
    table = RemainderTable(choose_ewald(box, tol), tol)
    assert table.vals.flags.c_contiguous and table.vals.shape[-1] == 6
    assert table.max_error_estimate < tol
    r = _table_points(table, 3000, 6)
    ref = remainder_direct(r, choose_ewald(box, 1e-3 * tol))
    assert np.abs(table.eval(r) - ref).max() / g_scale(box) < tol


def test_table_paper_mode():
    """A paper-mode table reproduces the paper's own truncated sum (not the converged one)."""
    p = paper_ewald(PAPER_BOX, images=2)
    table = RemainderTable(p, 1e-4)
    r = _table_points(table, 500, 7)
    assert np.abs(table.eval(r) - remainder_direct(r, p)).max() / g_scale(PAPER_BOX) < 1e-4


def test_remainder_eval_exact_for_cubics_and_matches_eval():
    """remainder_eval reproduces tricubic polynomials exactly, with the reflection signs; equals table.eval."""
    table = RemainderTable(choose_ewald(CUBE, 1e-3), 1e-3)
    X = np.meshgrid(*[table.lo[k] + table.h[k] * np.arange(table.shape[k]) for k in range(3)],
                    indexing="ij")

    def poly(x, y, z):
        return [1 + x - 2 * y * y + x * y * z, x ** 3 - z, y ** 3 * x, x * y * z ** 2 + 3,
                z ** 3 - x * x * y, 0.5 * x * y * z]

    fake = RemainderTable.__new__(RemainderTable)
    fake.vals = np.ascontiguousarray(np.stack(poly(*X), axis=-1))
    fake.h = table.h
    rng = np.random.default_rng(8)
    out = np.empty(6)
    for r in rng.uniform(-1, 1, (50, 3)) * table.upper:
        remainder_eval(fake.vals, fake.h, r[0], r[1], r[2], out)
        a = np.abs(r)
        s = np.sign(r)
        want = np.array(poly(*a)) * [1, 1, 1, s[0] * s[1], s[0] * s[2], s[1] * s[2]]
        assert np.abs(out - want).max() < 1e-9
    pts = _table_points(table, 200, 9)
    R = table.eval(pts)
    for r, Rr in zip(pts, R):
        remainder_eval(table.vals, table.h, r[0], r[1], r[2], out)
        assert np.array_equal(out, [Rr[0, 0], Rr[1, 1], Rr[2, 2], Rr[0, 1], Rr[0, 2], Rr[1, 2]])


# ---------------------------------------------------------------- high-order tables, direct sum (issue 23)
LONG_BOX = (17.5, 5.0, 5.0)  # a sphere in it at ewald.tol 1e-9 needed 2.5e8 tricubic nodes


@pytest.mark.parametrize("order", [6, 8])
def test_lagrange_table_exact_for_polynomials(order):
    """The p-point stencil reproduces polynomials of degree p - 1 per axis exactly, with the reflection signs."""
    table = RemainderTable(choose_ewald(CUBE, 1e-3), 1e-3, order=order)
    X = np.meshgrid(*[table.lo[k] + table.h[k] * np.arange(table.shape[k]) for k in range(3)],
                    indexing="ij")
    q = order - 1

    def poly(x, y, z):
        return [1 + x ** q - 2 * y ** q + x * y * z, x ** 3 - z ** q, y ** 3 * x, x * y * z ** 2 + 3,
                z ** q - x * x * y, 0.5 * (x * y * z) ** q]

    u = table.upper  # coordinates scaled to O(1), so that degree p - 1 loses no digits
    vals = np.ascontiguousarray(np.stack(poly(*[X[k] / u[k] for k in range(3)]), axis=-1))
    _, h = table.kernel_arrays()
    out = np.empty(6)
    for r in np.random.default_rng(8).uniform(-1, 1, (100, 3)) * u:
        remainder_eval(vals, h, r[0], r[1], r[2], out)
        a, s = np.abs(r) / u, np.sign(r)
        want = np.array(poly(*a)) * [1, 1, 1, s[0] * s[1], s[0] * s[2], s[1] * s[2]]
        assert np.abs(out - want).max() < 1e-11


@pytest.mark.parametrize("box,tol,order", [(LONG_BOX, 1e-8, 6), (LONG_BOX, 1e-9, 8), (CUBE, 1e-9, 6),
                                           (PAPER_BOX, 1e-7, 8), (LONG_BOX, 1e-6, 0), (CUBE, 1e-8, 0)])
def test_high_order_and_direct_remainder_match_direct_sum(box, tol, order):
    """6- and 8-point tables and the direct mode (order 0) vs remainder_direct below tol, faces included."""
    table = RemainderTable(choose_ewald(box, tol), tol, order=order)
    assert table.summary()["order"] == order and table.max_error_estimate < tol
    r = _table_points(table, 2000, 11)
    ref = remainder_direct(r, choose_ewald(box, max(1e-3 * tol, 1e-13)))
    assert np.abs(table.eval(r) - ref).max() / g_scale(box) < tol


def test_interpolation_falls_back_by_size(monkeypatch):
    """Tricubic where it fits _MAX_NODES, else the 6-point, else the 8-point table, else the direct sum."""
    p = choose_ewald(LONG_BOX, 1e-9)
    first = RemainderTable(p, 1e-9, n_check=20)
    s = first.summary()
    # the tricubic rule's grid (the ValueError of issue 23) would have 2.5e8 nodes
    assert s["interpolation"] == "lagrange6" and s["nodes"] <= RemainderTable._MAX_NODES
    for cap, name in ((s["nodes"] - 1, "lagrange8"), (1e4, "direct")):
        monkeypatch.setattr(RemainderTable, "_MAX_NODES", cap)
        t = RemainderTable(p, 1e-9, n_check=20)
        assert t.summary()["interpolation"] == name and t.max_error_estimate < 1e-9
    # a forced order that does not fit is a ValueError with one line, not a silent switch
    with pytest.raises(TableTooLarge, match="exceed") as e:
        RemainderTable(p, 1e-9, order=6)
    assert isinstance(e.value, ValueError) and "\n" not in str(e.value)
    monkeypatch.setattr(RemainderTable, "_MAX_NODES", 5e7)
    assert RemainderTable(choose_ewald(LONG_BOX, 1e-6), 1e-6).summary()["interpolation"] == "tricubic"


_SPHERE_LONG_BOX = """[domain]
box = [17.5, 5.0, 5.0]
flow = [1.0, 0.0, 0.0]
[ewald]
tol = {tol}
[mesh]
size = {size}
[[bodies]]
kind = "sphere"
center = [8.75, 2.5, 2.5]
radius = 1.0
"""


def _drag_in_long_box(tmp_path, tol: str, size: float = 0.6) -> tuple[np.ndarray, dict]:
    """Run `pbem run` on a unit sphere in LONG_BOX; return (force on it (3,), summary.json's ewald.table)."""
    from pbem.cli import main

    scene = tmp_path / f"s{tol}_{size}.toml"
    scene.write_text(_SPHERE_LONG_BOX.format(tol=tol, size=size))
    out = tmp_path / f"o{tol}_{size}"
    assert main(["run", str(scene), "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    return np.array(s["bodies"][0]["force"]), s["ewald"]["table"]


def test_scene_with_no_table_that_fits_runs_on_the_direct_sum(tmp_path, monkeypatch):
    """With every table over the cap, pbem run uses the direct sum (summary.json says so); same drag to 1e-6."""
    F_table, t_table = _drag_in_long_box(tmp_path, "1e-6", 1.25)
    monkeypatch.setattr(RemainderTable, "_MAX_NODES", 1e3)
    F_direct, t_direct = _drag_in_long_box(tmp_path, "1e-6", 1.25)
    # (the margin of 1.25 element diameters leaves d = 0.73: the tricubic grid would have 1e8 nodes)
    assert t_table["interpolation"] != "direct" and t_direct["interpolation"] == "direct"
    assert t_direct["nodes"] == 0 and t_direct["images"] > 0 and t_direct["wave_vectors"] > 0
    assert np.linalg.norm(F_direct - F_table) < 1e-6 * np.linalg.norm(F_table)


@pytest.mark.slow
def test_sphere_drag_in_long_box_at_tight_tolerances(tmp_path):
    """Issue 23: the drag at ewald.tol 1e-9 and 1e-10 (reference) agrees to 1e-8, and the default 1e-6's to 1e-6."""
    F10, t10 = _drag_in_long_box(tmp_path, "1e-10")
    F9, t9 = _drag_in_long_box(tmp_path, "1e-9")
    F6, t6 = _drag_in_long_box(tmp_path, "1e-6")
    assert t6["interpolation"] == "tricubic"
    assert t9["interpolation"] != "tricubic" and t10["interpolation"] != "tricubic"
    scale = np.linalg.norm(F10)
    assert np.linalg.norm(F9 - F10) < 1e-8 * scale
    assert np.linalg.norm(F6 - F10) < 1e-6 * scale


# ---------------------------------------------------------------- Green objects
def test_make_green_and_periodic_evaluate(ref_paper_box):
    """Periodic.evaluate = S(r_min) + R(r_min) equals ewald_direct to tol and is lattice periodic."""
    g0 = make_green(None)
    assert isinstance(g0, FreeSpace) and not g0.periodic
    r = _points(PAPER_BOX, 300, 10)
    assert np.array_equal(g0.evaluate(r), stokeslet(r))

    g = make_green(PAPER_BOX, tol=1e-6)
    assert isinstance(g, Periodic) and g.periodic and g.params.mode == "tol"
    assert np.array_equal(g.box, PAPER_BOX)
    G = g.evaluate(r)
    assert np.abs(G - ewald_direct(r, ref_paper_box)).max() / g_scale(PAPER_BOX) < 1e-6
    assert np.abs(g.direct(r[:20]) - ewald_direct(r[:20], ref_paper_box)).max() / g_scale(PAPER_BOX) < 1e-6
    shift = np.array([2 * PAPER_BOX[0], -PAPER_BOX[1], 3 * PAPER_BOX[2]])
    assert np.abs(g.evaluate(r + shift) - G).max() / g_scale(PAPER_BOX) < 1e-10
    assert np.allclose(minimum_image(r + shift, PAPER_BOX), r, atol=1e-12)

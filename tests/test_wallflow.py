"""WallFlow (point-sum far part + local correction) against kernels.velocity, and its contracts."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from pbem.bem import kernels
from pbem.bem.greens import FreeSpace, make_green
from pbem.parameters import QuadratureParams
from pbem.bem.wallflow import PREFACTOR, WallFlow
from test_kernels import geodesic_sphere, periodic_sphere

BOX = np.array([4.0, 4.0, 4.0])
CENTER = np.array([3.7, 3.8, 2.0])  # the sphere crosses the x and y faces of the box
RADIUS = 1.3
QUAD = QuadratureParams()


class RefSum:
    """Direct O(MP) point sum by green.evaluate (numpy): sum_m G(t_p - s_m) . F_m, no 1/(8pi).

    pbem.bem.pointsums' conventions: self_index[p] = m (or -1) declares target p to be source m,
    whose nearest-image Stokeslet is dropped (its periodic images R kept); any other pair at
    exactly zero distance contributes nothing.
    """

    def __init__(self, green, chunk: int = 2 ** 20):
        self.green = green
        self.chunk = chunk

    def evaluate(self, src, F, tgt, self_index=None):
        src = np.asarray(src, float)
        F = np.asarray(F, float)
        tgt = np.asarray(tgt, float).reshape(-1, 3)
        out = np.zeros((len(tgt), 3))
        step = max(1, self.chunk // max(len(src), 1))
        for a in range(0, len(tgt), step):
            r = tgt[a:a + step, None, :] - src[None]
            if self.green.periodic:
                r = r - self.green.box * np.round(r / self.green.box)
            zero = ~np.any(r != 0.0, axis=-1)
            with np.errstate(divide="ignore", invalid="ignore"):
                G = self.green.evaluate(r)  # (p, M, 3, 3)
            G[zero] = 0.0
            if self_index is not None:
                si = np.asarray(self_index)[a:a + step]
                rows = np.flatnonzero(si >= 0)
                keep = self.green.table.eval(r[rows, si[rows]]) if self.green.periodic else 0.0
                G[rows, si[rows]] = keep
            out[a:a + step] = np.einsum("pmab,mb->pa", G, F)
        return out


def smooth_traction(m, c=(0.0, 0.0, 0.0)):
    x = m.nodes - np.asarray(c)
    return np.column_stack([1.5 + 0.3 * np.sin(2 * x[:, 2]), np.sin(3 * x[:, 2]), 0.4 * x[:, 0] ** 2])


def shell_points(m, center, radius, seed, dists=(0.05, 0.3, 1.0, 3.0, 10.0, 40.0), per=8):
    """Return points at distances d * h from a sphere (h the mean element diameter), per each."""
    rng = np.random.default_rng(seed)
    h = float(m.diameters.mean())
    d = rng.normal(size=(per * len(dists), 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    r = radius + h * np.repeat(np.asarray(dists, float), per)
    return np.asarray(center) + d * r[:, None]


def brute_local_count(m, pts, ratio, box=None):
    """Return per target the number of elements with |x - centroid image| < ratio * diameter."""
    d = pts[:, None, :] - m.centroids[None]
    if box is not None:
        d -= box * np.floor(d / box + 0.5)
    return (np.einsum("pek,pek->pe", d, d) < ratio ** 2 * m.diameters[None] ** 2).sum(axis=1)


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def free_case():
    m = geodesic_sphere(6)  # 362 nodes, 720 triangles
    return m, FreeSpace(), smooth_traction(m)


@pytest.fixture(scope="module")
def periodic_green():
    return make_green(BOX, tol=1e-6)


@pytest.fixture(scope="module")
def periodic_case(periodic_green):
    m = periodic_sphere(6, BOX, CENTER, RADIUS)  # extent 2.6 > L/2: images of the body matter
    return m, periodic_green, smooth_traction(m, CENTER)


# ----------------------------------------------------------------------------- against kernels
def test_free_space_matches_kernels_from_far_to_on_the_wall(free_case):
    m, g, f = free_case
    x = np.vstack([shell_points(m, (0, 0, 0), 1.0, 1), m.nodes[::37], m.centroids[::41],
                   [[0.0, 0.0, 0.0], [0.2, -0.1, 0.3]]])  # on the wall, inside the body
    wf = WallFlow(m, g, QUAD, RefSum(g))
    u = wf.velocity(x, f)
    ref = kernels.velocity(x, m, f, g, QUAD)
    err = np.abs(u - ref).max() / np.abs(ref).max()
    print(f"free space: max |WallFlow - kernels.velocity| / max|u| = {err:.1e}")
    assert np.all(np.isfinite(u))
    assert err < 1e-11  # the same quadrature, summed in another order (measured 5e-15)


# measured (sphere in a periodic cube, tol 1e-6, smooth f), max|WallFlow - kernels| / max|u|:
#   remainder_correction True:  quadrature 1.0e-9, edges 4.8e-6
#   remainder_correction False: quadrature 9.7e-8, edges 4.8e-6
@pytest.mark.parametrize("rcorr, mode, bound", [(True, "quadrature", 1e-8), (True, "edges", 3e-5),
                                                (False, "quadrature", 1e-6), (False, "edges", 3e-5)])
def test_periodic_matches_kernels(periodic_case, rcorr, mode, bound):
    m, g, f = periodic_case
    x = np.vstack([shell_points(m, CENTER, RADIUS, 2, dists=(0.05, 0.3, 1.0, 3.0, 6.0)),
                   m.nodes[::29], CENTER + [0.1, 0.2, -0.3], [[0.1, 0.2, 0.3], [-7.0, 9.5, 3.0]]])
    wf = WallFlow(m, g, QUAD, RefSum(g), remainder_correction=rcorr)
    u = wf.velocity(x, f)
    ref = kernels.velocity(x, m, f, g, QUAD, remainder=mode)
    err = np.abs(u - ref).max(axis=1) / np.abs(ref).max()
    print(f"periodic, remainder_correction={rcorr}, vs {mode}: max rel error {err.max():.1e}")
    assert err.max() < bound


def test_local_radius_below_mid_ratio_is_less_accurate(periodic_case):
    # the measurement behind local_ratio = mid_ratio: shrinking it leaves kernels' outer mid tier
    # to the far rule (the 3-point rule at 1.5-4 diameters), a visible error
    m, g, f = periodic_case
    x = shell_points(m, CENTER, RADIUS, 3, dists=(0.3, 1.0, 3.0))
    ref = kernels.velocity(x, m, f, g, QUAD, remainder="quadrature")
    errs = [np.abs(WallFlow(m, g, QUAD, RefSum(g), local_ratio=r).velocity(x, f) - ref).max()
            / np.abs(ref).max() for r in (QUAD.near_ratio, QUAD.mid_ratio)]
    print(f"local_ratio {QUAD.near_ratio}: {errs[0]:.1e}, {QUAD.mid_ratio}: {errs[1]:.1e}")
    assert errs[1] < 1e-6 < errs[0]


# ----------------------------------------------------------------------------- contracts
def test_split_identity_and_sign(periodic_case):
    m, g, f = periodic_case
    ps = RefSum(g)
    wf = WallFlow(m, g, QUAD, ps)
    x = shell_points(m, CENTER, RADIUS, 4, dists=(0.1, 2.0))
    src, F = wf.sources(f)
    u = wf.velocity(x, f)
    assert PREFACTOR == -1.0 / (8.0 * np.pi)
    loc, si = wf.local_correction(x, f, return_self_index=True)
    assert si is None  # no target on a far-rule point
    assert np.array_equal(PREFACTOR * ps.evaluate(src, F, x) + loc, u)
    # far from the body the local correction vanishes and u is the plain -(1/8pi) point sum
    far = CENTER + BOX / 2  # half a box away from the centre in every axis
    assert np.count_nonzero(wf.local_correction(far[None], f)) == 0
    # sources: the far rule integrates P1 exactly, so sum F = integral of f; points in [0, L)
    assert np.abs(F.sum(axis=0) - m.integrate(f)[0]).max() < 1e-13 * np.abs(f).max() * m.areas.sum()
    assert src.shape == (3 * m.n_elements, 3) and np.all((src >= 0) & (src < BOX))
    assert not src.flags.writeable


def test_point_sum_sign_merges_with_point_forces(free_case):
    # a point force B ON the fluid gives +(1/8pi) G B: appended as -B to the wall sources, one
    # point-sum call times PREFACTOR reproduces wall velocity + Stokeslet
    m, g, f = free_case
    ps = RefSum(g)
    wf = WallFlow(m, g, QUAD, ps)
    x = np.array([[2.0, 0.5, -0.3], [0.0, 1.4, 0.2]])
    y, B = np.array([[3.0, -1.0, 0.5]]), np.array([[0.2, -0.7, 1.1]])
    src, F = wf.sources(f)
    merged = PREFACTOR * ps.evaluate(np.vstack([src, y]), np.vstack([F, -B]), x) + wf.local_correction(x, f)
    stokeslet = np.einsum("pab,b->pa", g.evaluate(x - y), B[0]) / (8 * np.pi)
    assert np.allclose(merged, wf.velocity(x, f) + stokeslet, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("periodic", [False, True])
def test_targets_on_far_rule_points(free_case, periodic_case, periodic):
    # a wall point exactly at (or 1e-13 from) a far-rule source: a self pair of the point sum
    m, g, f = periodic_case if periodic else free_case
    for rcorr in (False, True):
        wf = WallFlow(m, g, QUAD, RefSum(g), remainder_correction=rcorr)
        src, _ = wf.sources(f)
        k = np.array([5, 301, 1000])
        x = np.vstack([src[k], src[k[:1]] + 1e-13, m.nodes[:2]])
        if periodic:
            x[1] += BOX * [1, 0, -1]  # an image of the source point
        u, si = wf.local_correction(x, f, return_self_index=True)
        assert np.array_equal(si, np.r_[k, k[0], -1, -1])
        u = wf.velocity(x, f)
        ref = kernels.velocity(x, m, f, g, QUAD, remainder="quadrature" if periodic else "nodes")
        err = np.abs(u - ref).max() / np.abs(ref).max()
        assert np.all(np.isfinite(u)) and err < (1e-6 if periodic and not rcorr else 1e-8), (rcorr, err)


def test_with_pbem_pointsums(periodic_case):
    # the real point sums (pbem.bem.pointsums) plugged in: DirectSum as the reference here,
    # EwaldMeshSum within its tolerance
    pointsums = pytest.importorskip("pbem.bem.pointsums")
    m, g, f = periodic_case
    x = np.vstack([shell_points(m, CENTER, RADIUS, 12, dists=(0.05, 1.0, 5.0)), m.nodes[:5]])
    u = WallFlow(m, g, QUAD, RefSum(g)).velocity(x, f)
    ud = WallFlow(m, g, QUAD, pointsums.DirectSum(g)).velocity(x, f)
    assert np.abs(ud - u).max() < 1e-12 * np.abs(u).max()
    tol = 1e-6
    wf = WallFlow(m, g, QUAD, pointsums.EwaldMeshSum(BOX, tol, n_src_hint=3 * m.n_elements,
                                                     n_tgt_hint=len(x)))
    src, F = wf.sources(f)
    far = RefSum(g).evaluate(src, F, x)
    ue = wf.velocity(x, f)
    # the point-sum contract: max error <= tol * max |far part|, scaled by 1/(8pi)
    assert np.abs(ue - u).max() < 2 * tol * np.abs(far).max() / (8 * np.pi)


def test_linearity_in_f(periodic_case):
    m, g, f1 = periodic_case
    f2 = np.random.default_rng(5).standard_normal(f1.shape)
    wf = WallFlow(m, g, QUAD, RefSum(g))
    x = shell_points(m, CENTER, RADIUS, 6, dists=(0.05, 1.0, 5.0))
    a, b = 0.7, -2.3
    u = wf.velocity(x, a * f1 + b * f2)
    lin = a * wf.velocity(x, f1) + b * wf.velocity(x, f2)
    assert np.abs(u - lin).max() < 1e-13 * np.abs(u).max()


def test_lattice_periodicity(periodic_case):
    m, g, f = periodic_case
    wf = WallFlow(m, g, QUAD, RefSum(g))
    x = np.vstack([shell_points(m, CENTER, RADIUS, 7, dists=(0.05, 0.5, 2.0)), [[0.5, 1.0, 1.5]]])
    u0 = wf.velocity(x, f)
    for shift in ([1, 0, 0], [-1, 2, 0], [0, -1, -3]):
        u1 = wf.velocity(x + BOX * np.array(shift), f)
        assert np.abs(u1 - u0).max() < 1e-11 * np.abs(u0).max(), shift


def test_deterministic_across_calls_and_threads(periodic_case):
    m, g, f = periodic_case
    wf = WallFlow(m, g, QUAD, RefSum(g))
    x = shell_points(m, CENTER, RADIUS, 8, dists=(0.05, 0.3, 1.0, 3.0), per=25)
    u0 = wf.velocity(x, f)
    assert np.array_equal(wf.velocity(x, f), u0)
    n = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        u1 = wf.velocity(x, f)
    finally:
        numba.set_num_threads(n)
    assert np.array_equal(u1, u0)
    assert np.array_equal(WallFlow(m, g, QUAD, RefSum(g)).velocity(x, f), u0)  # a fresh set-up


@pytest.mark.parametrize("periodic", [False, True])
def test_local_pairs_match_brute_force(free_case, periodic_case, periodic):
    # the cell scan must find exactly kernels' non-far elements, whatever the target's image
    m, g, f = periodic_case if periodic else free_case
    c, rad = (CENTER, RADIUS) if periodic else (np.zeros(3), 1.0)
    rng = np.random.default_rng(9)
    x = np.vstack([shell_points(m, c, rad, 10, dists=(0.0, 0.05, 1.0, 3.0, 4.5, 8.0)),
                   rng.uniform(-6, 10, (40, 3))])
    for ratio in (QUAD.mid_ratio, 2.0):
        wf = WallFlow(m, g, QUAD, RefSum(g), local_ratio=ratio)
        wf.local_correction(x, f)
        ref = brute_local_count(m, x, ratio, BOX if periodic else None)
        assert ref.sum() > 0 and np.array_equal(wf._nused, ref), ratio


def test_empty_and_bad_inputs(free_case):
    m, g, f = free_case
    wf = WallFlow(m, g, QUAD, RefSum(g))
    assert wf.velocity(np.zeros((0, 3)), f).shape == (0, 3)
    with pytest.raises(ValueError):
        wf.velocity(np.zeros((2, 3)), f[:-1])
    d = wf.describe()
    assert d["n_sources"] == 3 * m.n_elements and d["local_ratio"] == QUAD.mid_ratio
    assert set(d["last_call"]) >= {"local_s", "point_sum_s", "sources_s", "local_pairs"}


# ----------------------------------------------------------------------------- a solved pillar
@pytest.fixture(scope="module")
def pillar_solution(mesh_cache):
    from pbem.bem.solver import solve_scene
    from pbem.scene import parse_scene

    raw = {"domain": {"box": [12.0, 12.0, 6.0], "flow": [1.0, 0.0, 0.0]}, "mesh": {"size": 1.0},
           "ewald": {"tol": 1e-6},
           "bodies": [{"kind": "pillar", "section": "square", "center": [6.0, 6.0], "side": 5.0}]}
    with pytest.MonkeyPatch.context() as mp:  # module scope: no monkeypatch fixture
        mp.setenv("PBEM_MESH_DIR", str(mesh_cache))
        return solve_scene(parse_scene(raw), progress=lambda msg: None)


# measured on this coarse pillar (h / Lz = 0.19; the paper mesh has 0.05), max error / max|u|
# vs kernels "quadrature": 3e-10 with the R correction, 1.0e-5 without; kernels' own "edges"
# differs from "quadrature" by 1.1e-4 here (9.5e-6 on the paper mesh)
def test_solved_pillar_no_slip_and_kernels(pillar_solution):
    sol = pillar_solution
    m, g, f, quad = sol.mesh, sol.green, sol.traction, sol.quad
    v_inf = np.asarray(sol.scene.flow, float)
    wf = WallFlow(m, g, quad, RefSum(g))
    # no slip at the nodes (collocation points): disturbance = -v_inf
    slip = np.abs(wf.velocity(m.nodes, f) + v_inf).max()
    # fluid points from 0.05 h to 3 h off the wall, two far ones, points inside the pillar
    rng = np.random.default_rng(11)
    nn = m.nodal_normals()
    h = float(m.diameters.mean())
    idx = rng.integers(0, m.n_nodes, 60)
    x = m.nodes[idx] + nn[idx] * (h * np.repeat([0.05, 0.3, 1.0, 3.0], 15))[:, None]
    inside = np.column_stack([rng.uniform(4.5, 7.5, 5), rng.uniform(4.5, 7.5, 5), rng.uniform(0, 6, 5)])
    x = np.vstack([x, [[0.5, 0.5, 1.0], [0.0, 6.0, 3.0]], inside])
    ref = kernels.velocity(x, m, f, g, quad, remainder="quadrature")
    u = wf.velocity(x, f)
    u_r = WallFlow(m, g, quad, RefSum(g), remainder_correction=True).velocity(x, f)
    err, err_r = (np.abs(v - ref).max() / np.abs(ref).max() for v in (u, u_r))
    print(f"pillar: no-slip residual at nodes {slip:.1e}; vs kernels quadrature {err:.1e} "
          f"(with R correction {err_r:.1e}); inside |u + v_inf| {np.abs(u[-5:] + v_inf).max():.1e}")
    assert slip < 1e-4
    assert err < 5e-5 and err_r < 1e-8
    # inside the body the total velocity vanishes too (to the discretisation error)
    assert np.abs(u[-5:] + v_inf).max() < 2e-2


def test_velocity_base_matches_velocity(periodic_case, free_case):
    """set_base(f0) + velocity_base(x) == velocity(x, f0): bit for bit with the WallFlow's own
    EwaldMeshSum (prepared grid), to tol with a separate fixed-sources sum, and by fallback with a
    point sum without prepare(); velocity(x, f) is unaffected."""
    pointsums = pytest.importorskip("pbem.bem.pointsums")
    m, g, f = periodic_case
    x = np.vstack([shell_points(m, CENTER, RADIUS, 14, dists=(0.05, 1.0, 5.0)), m.nodes[:3]])
    es = pointsums.EwaldMeshSum(BOX, 1e-6, n_src_hint=3 * m.n_elements, n_tgt_hint=len(x))
    wf = WallFlow(m, g, QUAD, es)
    with pytest.raises(RuntimeError):
        wf.velocity_base(x)
    assert wf.base_sum is None
    u = wf.velocity(x, f)
    wf.set_base(f)
    assert wf.base_sum is es                               # the base's far part is this sum's
    assert np.array_equal(wf.velocity_base(x), u)
    assert np.array_equal(wf.velocity_base(x), u)          # repeatable
    f2 = f + 0.3
    assert np.array_equal(wf.velocity(x, f2), WallFlow(m, g, QUAD, es).velocity(x, f2))
    tol = 1e-5
    fixed = pointsums.EwaldMeshSum(BOX, tol, n_src_hint=3 * m.n_elements, n_tgt_hint=len(x),
                                   fixed_sources=True)
    wf.set_base(f, point_sum=fixed)
    assert wf.base_sum is fixed
    src, F = wf.sources(f)
    far = RefSum(g).evaluate(src, F, x)
    assert np.abs(wf.velocity_base(x) - u).max() < 2 * tol * np.abs(far).max() / (8 * np.pi)
    mf, gf, ff = free_case
    wfr = WallFlow(mf, gf, QUAD, RefSum(gf))
    xf = shell_points(mf, (0, 0, 0), 1.0, 3, dists=(0.05, 1.0))
    wfr.set_base(ff)
    assert np.array_equal(wfr.velocity_base(xf), wfr.velocity(xf, ff))


def test_velocity_with_base_is_velocity_of_the_sum(periodic_case, free_case):
    """velocity_with_base(x, fc) == velocity(x, f0 + fc): to rounding with the WallFlow's own sum for
    both parts, and within the response sum's tolerance (relative to fc's far field) when looser."""
    pointsums = pytest.importorskip("pbem.bem.pointsums")
    m, g, f0 = periodic_case
    x = np.vstack([shell_points(m, CENTER, RADIUS, 15, dists=(0.05, 1.0, 5.0)), m.nodes[:3]])
    fc = 0.2 * smooth_traction(m, CENTER + 0.4)[:, ::-1].copy()
    es = pointsums.EwaldMeshSum(BOX, 1e-6, n_src_hint=3 * m.n_elements, n_tgt_hint=len(x))
    wf = WallFlow(m, g, QUAD, es)
    with pytest.raises(RuntimeError):
        wf.velocity_with_base(x, fc)
    wf.set_base(f0)
    u = wf.velocity(x, f0 + fc)
    scale = np.abs(u).max()
    assert np.abs(wf.velocity_with_base(x, fc) - u).max() < 1e-12 * scale
    src, F = wf.sources(fc)
    far_c = np.abs(RefSum(g).evaluate(src, F, x)).max() / (8 * np.pi)
    for tol in (1e-4, 1e-3):
        loose = pointsums.EwaldMeshSum(BOX, tol, n_src_hint=3 * m.n_elements, n_tgt_hint=len(x))
        wf.response_sum = loose
        err = np.abs(wf.velocity_with_base(x, fc) - u).max()
        assert err < 2 * tol * far_c, f"response tol {tol:g}: error {err / far_c:.2e} of fc's far field"
        assert err > 1e-9 * scale  # the loose sum is in use
    # per size class of the targets (build_flow's response sum): the class's sum, within its tol
    wf.response_sum = pointsums.PointSums(g, 1e-3)
    err = np.abs(wf.velocity_with_base(x, fc) - u).max()
    assert wf.last_response_sum is wf.response_sum(wf.n_sources, len(x))
    assert 1e-9 * scale < err < 2e-3 * far_c, f"per class: error {err / far_c:.2e} of fc's far field"
    mf, gf, ff = free_case  # no prepare(): the base falls back to the point sum
    wfr = WallFlow(mf, gf, QUAD, RefSum(gf))
    xf = shell_points(mf, (0, 0, 0), 1.0, 3, dists=(0.05, 1.0))
    wfr.set_base(ff)
    assert np.abs(wfr.velocity_with_base(xf, 0.5 * ff) - wfr.velocity(xf, 1.5 * ff)).max() \
        < 1e-12 * np.abs(wfr.velocity(xf, 1.5 * ff)).max()


def test_local_rows_are_the_correction_at_the_cube_centre(periodic_case):
    """LocalRows: at a point the correction equals local_correction at the centre of its cube of side
    reuse (to rounding, for f0 + fc and for f0 alone); a point that stays in its cube reuses its rows
    (none rebuilt), one that leaves is rebuilt; forgotten keys are dropped; within a cube the error
    against the correction at the point itself is below reuse times its largest gradient."""
    from pbem.bem.wallflow import LocalRows
    m, g, f0 = periodic_case
    x = shell_points(m, CENTER, RADIUS, 21, dists=(0.05, 0.3, 1.0))
    fc = 0.2 * smooth_traction(m, CENTER + 0.4)[:, ::-1].copy()
    wf = WallFlow(m, g, QUAD, RefSum(g))
    wf.set_base(f0)
    reuse = 0.01
    rows = LocalRows(wf, reuse)
    keys = np.arange(len(x)) * 7 + 3
    centres = (np.floor(x / reuse) + 0.5) * reuse
    ref = wf.local_correction(centres, f0 + fc)
    scale = np.abs(ref).max()
    u, _ = rows.correction(keys, x, fc)
    assert np.abs(u - ref).max() < 1e-12 * scale
    assert rows.built == len(x) and rows.reused == 0
    # the same cubes, shuffled order, f0 alone: all reused
    perm = np.random.default_rng(0).permutation(len(x))
    y = centres[perm] + 0.3 * reuse * np.sin(np.arange(len(x)))[:, None]
    u2, _ = rows.correction(keys[perm], y, None)
    assert rows.built == len(x) and rows.reused == len(x)
    assert np.abs(u2 - wf.local_correction(centres[perm], f0)).max() < 1e-12 * scale
    # half the points move by 3 cubes, a third of the keys are forgotten
    keep = np.arange(len(x))[: 2 * len(x) // 3]
    z = x[keep].copy()
    z[::2] += 3 * reuse
    u3, _ = rows.correction(keys[keep], z, fc)
    assert rows.built == len(x) + len(keep[::2]) and len(rows.keys) == len(keep)
    cz = (np.floor(z / reuse) + 0.5) * reuse
    assert np.abs(u3 - wf.local_correction(cz, f0 + fc)).max() < 1e-12 * scale
    # against the correction at the point itself: within a cube, |du| <= (sqrt 3 / 2) reuse |grad|
    exact = wf.local_correction(z, f0 + fc)
    d = 1e-3
    grad = max(np.abs(wf.local_correction(z + d * e, f0 + fc) - exact).max() / d for e in np.eye(3))
    err = np.abs(u3 - exact).max()
    assert 0 < err < 1.5 * 0.87 * reuse * grad * np.sqrt(3)
    zz = z
    # the pool made of the live rows alone: most points move (a few kept), then all of them
    for moved in (zz.copy(), None):
        w = zz + 5 * reuse if moved is None else moved
        if moved is not None:
            w[3:] += 5 * reuse
        uw, _ = rows.correction(keys[keep], w, fc)
        cw = (np.floor(w / reuse) + 0.5) * reuse
        assert np.abs(uw - wf.local_correction(cw, f0 + fc)).max() < 1e-12 * scale
        assert len(rows.memo.rnode) == rows.memo.size.sum()  # no stale rows left
        zz = w

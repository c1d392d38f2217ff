"""Checks of pbem.bem.pointsums (DirectSum, EwaldMeshSum) against direct Beenakker sums.

u_p = sum_m J^E(t_p - s_m) F_m without 1/(8 pi). The accuracy contract is
max_p |u_p - u_ref_p| <= tol * max_p |u_ref_p|, u_ref from greens.ewald_direct with
choose_ewald(box, 1e-12) over all pairs (remainder_direct's R(0) for self pairs).
"""

import json

import numba
import numpy as np
import pytest

from pbem.bem import ewald, greens
from pbem.bem import pointsums as ps
from pbem.bem import spectral as sp

CUBE = (20.0, 20.0, 20.0)
PAPER_BOX = (175.0, 50.0, 50.0)


def _ref(src, F, tgt, box, self_index=None, skip=None):
    """Return u_ref (P,3): ewald_direct(1e-12) summed over all pairs; R(0) for self pairs, 0 for `skip` pairs."""
    p = ewald.choose_ewald(box, 1e-12)
    r = (tgt[:, None, :] - src[None, :, :]).reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        J = greens.ewald_direct(r, p).reshape(len(tgt), len(src), 3, 3)
    if self_index is not None:
        R0 = greens.remainder_direct(np.zeros(3), p)
        for q, m in enumerate(self_index):
            if m >= 0:
                J[q, m] = R0
    for q, m in (skip or []):
        J[q, m] = 0.0
    return np.einsum("pmij,mj->pi", J, F)


def _err(u, ref):
    """Return max |u - ref| / max |ref|."""
    return float(np.max(np.abs(u - ref)) / np.max(np.abs(ref)))


def _config(box, m, n, seed, spread=True):
    """Return (src (m,3), F (m,3), tgt (n,3)); with spread the points lie in [-1.5 L, 2.5 L) (wrapping)."""
    rng = np.random.default_rng(seed)
    L = np.asarray(box)
    lo, hi = (-1.5, 2.5) if spread else (0.0, 1.0)
    return (rng.uniform(lo, hi, (m, 3)) * L, rng.normal(size=(m, 3)), rng.uniform(lo, hi, (n, 3)) * L)


_GREENS = {}


def _green(box, tol):
    """Return make_green(box, tol), built once per (box, tol) for the module."""
    if (box, tol) not in _GREENS:
        _GREENS[(box, tol)] = greens.make_green(box, tol)
    return _GREENS[(box, tol)]


_CASES = [(CUBE, 1e-4), (CUBE, 1e-7), (PAPER_BOX, 1e-4), (PAPER_BOX, 1e-7)]


# ---------------------------------------------------------------- accuracy contract
@pytest.mark.parametrize("box,tol", _CASES)
def test_both_methods_meet_tol_against_ewald_direct(box, tol):
    """Random sources / targets (anywhere, wrapped internally): error <= tol vs ewald_direct(1e-12), both windows."""
    src, F, tgt = _config(box, 150, 100, seed=int(-np.log10(tol)) + len(str(box)))
    ref = _ref(src, F, tgt, box)
    for window in ewald.WINDOWS:
        e_mesh = _err(ps.EwaldMeshSum(box, tol, window=window).evaluate(src, F, tgt), ref)
        assert e_mesh <= tol, (f"EwaldMeshSum ({window} window) error {e_mesh:.2e} > tol {tol:g} "
                               "(reference ewald_direct 1e-12)")
    e_dir = _err(ps.DirectSum(_green(box, tol)).evaluate(src, F, tgt), ref)
    assert e_dir <= tol, f"DirectSum error {e_dir:.2e} > tol {tol:g} (reference ewald_direct 1e-12)"


@pytest.mark.parametrize("box,tol", [(CUBE, 1e-3), (CUBE, 1e-6), (PAPER_BOX, 1e-4), (PAPER_BOX, 1e-8)])
@pytest.mark.parametrize("window", ewald.WINDOWS)
def test_window_error_model_bounds_the_window_error(box, tol, window):
    """With the real and wave parts made negligible and the whole tol given to the window, the
    window the error model picks (support, shape, grid) meets tol against ewald_direct(1e-12)."""
    src, F, tgt = _config(box, 150, 100, seed=17)
    ref = _ref(src, F, tgt, box)
    m = ps.EwaldMeshSum(box, tol, parts=(1e-4, 1e-4, 1.0), window=window)
    e = _err(m.evaluate(src, F, tgt), ref)
    assert e <= tol, (f"{window} window, support {m.params.support}, grid {m.params.grid}: error {e:.2e} > "
                      f"tol {tol:g}, model {m.params.err_window:.1e}")


def test_es_transform_against_quadrature():
    """ewald.es_hat(s, beta) = int_{-1}^{1} exp(beta (sqrt(1 - z^2) - 1)) cos(s z) dz to 1e-13 (adaptive
    scipy quad in z = sin t, where the integrand is smooth; in z its sqrt edge limits quad to ~1e-11)."""
    from scipy import integrate

    for beta in (5.0, 16.0, 40.0):
        for s in (0.0, 3.7, 25.0, 90.0):
            exact = 2 * integrate.quad(lambda t: np.exp(beta * (np.cos(t) - 1)) * np.cos(s * np.sin(t)) * np.cos(t),
                                       0, np.pi / 2, epsabs=1e-14, epsrel=1e-13, limit=500)[0]
            got = float(ewald.es_hat(np.array([s]), beta)[0])
            assert abs(got - exact) <= 1e-13, f"es_hat({s}, {beta}) = {got!r}, quad {exact!r}"


@pytest.mark.parametrize("box", [CUBE, PAPER_BOX])
def test_mesh_meets_tol_for_coherent_forces(box):
    """Equal forces on all sources (net force != 0): error <= tol vs ewald_direct(1e-12).

    This exercises the mean correction of the real-space truncation (the k = 0 mode of the
    truncated J^I, coherent when all forces point the same way).
    """
    tol = 1e-5
    src, _, tgt = _config(box, 200, 80, seed=5, spread=False)
    F = np.tile([1.0, 0.3, -0.2], (200, 1))
    ref = _ref(src, F, tgt, box)
    e = _err(ps.EwaldMeshSum(box, tol).evaluate(src, F, tgt), ref)
    assert e <= tol, f"EwaldMeshSum error {e:.2e} > tol {tol:g} for coherent forces (ewald_direct 1e-12)"


# ---------------------------------------------------------------- self pairs
@pytest.mark.parametrize("box,tol", [(CUBE, 1e-4), (PAPER_BOX, 1e-7)])
def test_self_index_against_remainder_limit(box, tol):
    """Targets = sources with self_index: the self pair gives R(0) F (remainder_direct), error <= tol."""
    src, F, _ = _config(box, 120, 0, seed=11)
    si = np.arange(120)
    ref = _ref(src, F, src, box, si)
    for method in (ps.EwaldMeshSum(box, tol), ps.DirectSum(_green(box, tol))):
        e = _err(method.evaluate(src, F, src, si), ref)
        assert e <= tol, f"{type(method).__name__} self-pair error {e:.2e} > tol {tol:g} (ewald_direct + R(0))"


@pytest.mark.parametrize("box", [CUBE, PAPER_BOX])
def test_single_self_pair_is_exact_R0(box):
    """One point alone: u = R(0) F, R(0) = remainder_direct(0) at 1e-13 (mesh: to 1e-12; table: to tol)."""
    x = np.array([[3.3, -7.1, 12.9]])
    F = np.array([[0.4, -1.0, 2.0]])
    R0 = greens.remainder_direct(np.zeros(3), ewald.choose_ewald(box, 1e-13))
    exact = R0 @ F[0]
    for window in ewald.WINDOWS:
        u = ps.EwaldMeshSum(box, 1e-4, window=window).evaluate(x, F, x, np.array([0]))[0]
        assert np.max(np.abs(u - exact)) <= 1e-12 * np.max(np.abs(exact)), \
            f"mesh self response ({window} window) {u} != R(0) F = {exact} (remainder_direct)"
    u = ps.DirectSum(_green(box, 1e-4)).evaluate(x, F, x, np.array([0]))[0]
    assert np.max(np.abs(u - exact)) <= 1e-4 * np.max(np.abs(exact)), \
        f"DirectSum self response {u} != R(0) F = {exact} (remainder_direct)"


def test_coincident_non_self_pair_is_skipped():
    """A source at a target's position, not declared self, contributes nothing (reference drops the pair)."""
    box, tol = CUBE, 1e-5
    src, F, tgt = _config(box, 60, 30, seed=3, spread=False)
    src[7] = tgt[4]                        # coincident, not declared
    ref = _ref(src, F, tgt, box, skip=[(4, 7)])
    for method in (ps.EwaldMeshSum(box, tol), ps.DirectSum(_green(CUBE, 1e-7))):
        e = _err(method.evaluate(src, F, tgt), ref)
        assert e <= tol, f"{type(method).__name__}: coincident pair not skipped, error {e:.2e} (ewald_direct w/o pair)"


def test_self_index_must_be_coincident():
    """self_index naming a source away from the target raises ValueError."""
    src, F, tgt = _config(CUBE, 5, 5, seed=1)
    with pytest.raises(ValueError, match="coincident"):
        ps.EwaldMeshSum(CUBE, 1e-4).evaluate(src, F, tgt, np.arange(5))
    with pytest.raises(ValueError, match="coincident"):
        ps.DirectSum(_green(CUBE, 1e-4)).evaluate(src, F, tgt, np.arange(5))


# ---------------------------------------------------------------- exact properties
def test_lattice_shift_invariance():
    """Moving each point by its own lattice vector changes u only by rounding (J^E is periodic)."""
    box = PAPER_BOX
    L = np.asarray(box)
    rng = np.random.default_rng(8)
    src, F, tgt = _config(box, 300, 200, seed=8, spread=False)
    s2 = src + rng.integers(-3, 4, src.shape) * L
    t2 = tgt + rng.integers(-3, 4, tgt.shape) * L
    for method in (ps.EwaldMeshSum(box, 1e-6), ps.DirectSum(_green(box, 1e-4))):
        u1 = method.evaluate(src, F, tgt)
        u2 = method.evaluate(s2, F, t2)
        d = _err(u2, u1)
        assert d <= 1e-11, f"{type(method).__name__}: lattice shift changed u by {d:.2e} (rounding only expected)"


@pytest.mark.parametrize("box,tol", [((30.0, 10.0, 10.0), 1e-6), (CUBE, 1e-7), (PAPER_BOX, 1e-4)])
def test_real_space_sum_visits_every_pair_within_rc(box, tol):
    """The cell list's real-space sum equals the brute-force sum of J^I over min-image pairs within rc.

    The kernel skips neighbour cells that lie rc or more from the target; a wrong skip drops a
    pair (an O(1) error). (30, 10, 10) has fewer than 3 cells across (one cell visited with
    several shifts). Targets also sit on cell faces. Reference: J^I from ewald._e12, which
    the kernel's table interpolation meets to ~1e-12.
    """
    s = ps.EwaldMeshSum(box, tol)
    L = np.asarray(box)
    src, F, tgt = _config(box, 400, 300, seed=11, spread=False)
    tgt[:60] = np.round(tgt[:60] / s._cl) * s._cl          # on cell faces and edges
    xi, rc = s.params.xi, s.params.rc
    r = tgt[:, None, :] - src[None, :, :]
    r -= L * np.round(r / L)
    d = np.sqrt((r * r).sum(-1))
    e1, e2 = ewald._e12(xi * d)
    near = (d < rc) & (d > 0)
    A = np.where(near, e1 / np.where(near, d, 1.0), 0.0)
    B = np.where(near, e2 / np.where(near, d, 1.0) ** 3, 0.0)
    ref = np.einsum("pm,mi->pi", A, F) + np.einsum("pm,pmi,pmj,mj->pi", B, r, r, F)
    pl = s._plan(src)
    out = np.zeros_like(ref)
    s._real(pl, np.ascontiguousarray(F[pl.order]), sp._wrap(tgt, L), -np.ones(len(tgt), np.int64), out)
    assert np.any(s._nc < 3) or box != (30.0, 10.0, 10.0), s._nc
    e = _err(out, ref)
    assert e <= 1e-9, f"real-space sum differs from brute force by {e:.2e} (nc {s._nc}, rc {rc:.2f})"


def test_linearity_in_forces():
    """u(a F1 + b F2) = a u(F1) + b u(F2) to rounding for both methods."""
    box = CUBE
    src, F1, tgt = _config(box, 200, 150, seed=9)
    F2 = np.random.default_rng(10).normal(size=F1.shape)
    for method in (ps.EwaldMeshSum(box, 1e-6), ps.DirectSum(_green(box, 1e-4))):
        lhs = method.evaluate(src, 2.5 * F1 - 0.7 * F2, tgt)
        rhs = 2.5 * method.evaluate(src, F1, tgt) - 0.7 * method.evaluate(src, F2, tgt)
        d = _err(lhs, rhs)
        assert d <= 1e-12, f"{type(method).__name__}: not linear, relative difference {d:.2e}"


def test_deterministic_bit_identical_and_thread_independent():
    """Two calls give bit-identical u; so do 1 and all numba threads (no order-dependent reductions)."""
    box = PAPER_BOX
    src, F, tgt = _config(box, 2000, 500, seed=12)
    si = np.full(500, -1)
    si[:100] = np.arange(100)
    tgt[:100] = src[:100]
    mesh = ps.EwaldMeshSum(box, 1e-6, n_src_hint=2000, n_tgt_hint=500)
    direct = ps.DirectSum(_green(box, 1e-4))
    threads = numba.get_num_threads()
    for method in (mesh, direct):
        a = method.evaluate(src, F, tgt, si)
        b = method.evaluate(src, F, tgt, si)
        assert np.array_equal(a, b), f"{type(method).__name__}: two calls differ"
        numba.set_num_threads(1)
        workers = sp.FFT_WORKERS
        try:
            for sp.FFT_WORKERS in (1, 3):
                c = method.evaluate(src, F, tgt, si)
                assert np.array_equal(a, c), (f"{type(method).__name__}: result depends on the thread "
                                              f"count (FFT workers {sp.FFT_WORKERS})")
        finally:
            numba.set_num_threads(threads)
            sp.FFT_WORKERS = workers


@pytest.mark.parametrize("shape", [(37, 11, 13), (160, 45, 45)])
def test_fft_bits_do_not_depend_on_workers(shape):
    """The mesh part's 3-component rfftn/irfftn gives the same bits on 1, 2 and 3 threads."""
    import scipy.fft as sfft

    g = np.random.default_rng(5).standard_normal((3,) + shape)
    out = [sfft.irfftn(sfft.rfftn(g, axes=(1, 2, 3), workers=w) * 1.5, s=shape, axes=(1, 2, 3), workers=w)
           for w in (1, 2, 3)]
    assert np.array_equal(out[0], out[1]) and np.array_equal(out[0], out[2])


def test_free_space_direct_sum_matches_stokeslet_sum():
    """DirectSum(FreeSpace) equals sum_m stokeslet(t - s_m) F_m; self pairs add 0 (R = 0 unbounded)."""
    rng = np.random.default_rng(13)
    src = rng.uniform(-10, 10, (80, 3))
    F = rng.normal(size=(80, 3))
    tgt = np.vstack([rng.uniform(-10, 10, (40, 3)), src[:10]])
    si = np.concatenate([np.full(40, -1), np.arange(10)])
    with np.errstate(divide="ignore", invalid="ignore"):
        S = greens.stokeslet(tgt[:, None, :] - src[None, :, :])
    for q in range(10):
        S[40 + q, q] = 0.0
    ref = np.einsum("pmij,mj->pi", S, F)
    u = ps.DirectSum(greens.FreeSpace()).evaluate(src, F, tgt, si)
    assert _err(u, ref) <= 1e-13, f"free-space DirectSum differs from the numpy Stokeslet sum by {_err(u, ref):.2e}"


# ---------------------------------------------------------------- choice, description
def test_make_point_sum_choice_and_describe():
    """Small sizes -> DirectSum, large -> EwaldMeshSum, FreeSpace -> DirectSum; describe() is JSON."""
    g = _green(CUBE, 1e-4)
    small = ps.make_point_sum(g, 1e-4, 50, 50)
    large = ps.make_point_sum(g, 1e-4, 4000, 4000)
    coarse_table = ps.make_point_sum(g, 1e-7, 50, 50)       # table (1e-4) too coarse for 1e-7
    assert isinstance(small, ps.DirectSum), "50 x 50 pairs should use DirectSum (below CROSSOVER_PAIRS)"
    assert isinstance(large, ps.EwaldMeshSum), "4000 x 4000 pairs should use EwaldMeshSum"
    assert isinstance(coarse_table, ps.EwaldMeshSum), "a 1e-4 table cannot serve tol 1e-7"
    assert isinstance(ps.make_point_sum(greens.FreeSpace(), 1e-4, 4000, 4000), ps.DirectSum)
    for m in (small, large):
        d = json.loads(json.dumps(m.describe()))
        assert d["method"] in ("direct", "ewald_mesh")
    d = large.describe()
    assert d["rc"] <= 0.5 * min(CUBE) and d["support"] >= 3 and d["tol"] == 1e-4


# ---------------------------------------------------------------- source cache, prepared sums
def test_source_cache_and_prepare_are_bit_identical():
    """Cache hits, cache misses and prepare/evaluate_prepared give the same bits; in-place edits invalidate."""
    box = PAPER_BOX
    src, F, tgt = _config(box, 1500, 300, seed=21)
    F2 = np.random.default_rng(22).normal(size=F.shape)
    si = np.full(300, -1)
    si[:40] = np.arange(40)
    tgt[:40] = src[:40]
    m = ps.EwaldMeshSum(box, 1e-6, n_src_hint=1500, n_tgt_hint=300)
    fresh = ps.EwaldMeshSum(box, 1e-6, n_src_hint=1500, n_tgt_hint=300)
    ro = src.copy()
    ro.setflags(write=False)
    a = m.evaluate(ro, F, tgt, si)                      # miss
    b = m.evaluate(ro, F2, tgt, si)                     # hit (identity)
    c = m.evaluate(src.copy(), F2, tgt, si)             # hit (equal values)
    assert m.cache_hits == 2, f"expected 2 plan cache hits, got {m.cache_hits}"
    assert np.array_equal(b, fresh.evaluate(src, F2, tgt, si)), "cache hit differs from a fresh object"
    assert np.array_equal(b, c)
    prep = m.prepare(ro, F)
    assert np.array_equal(prep.evaluate(tgt, si), a), "evaluate_prepared differs from evaluate"
    assert np.array_equal(m.evaluate_prepared(prep, tgt[100:]), m.evaluate(ro, F, tgt[100:]))
    # a writable array edited in place must not reuse the stale plan
    w = src.copy()
    m.evaluate(w, F, tgt[100:])
    w[5] += 3.0
    assert np.array_equal(m.evaluate(w, F, tgt[100:]), fresh.evaluate(w, F, tgt[100:]))
    with pytest.raises(ValueError, match="another"):
        fresh.evaluate_prepared(prep, tgt)


def test_prepare_linear_is_prepare_of_the_mapped_forces():
    """prepare_linear(src, W, f) == prepare(src, W @ f) to rounding (self pairs included) for a sparse W
    of three nodes per source (the wall's far rule), both windows; the node map is built once per W
    and source set; its bits do not depend on the thread count; it meets tol against the direct sum."""
    import scipy.sparse as sps

    box = PAPER_BOX
    rng = np.random.default_rng(31)
    nodes = rng.uniform(-0.5, 1.5, (400, 3)) * np.asarray(box)
    tri = np.stack([rng.permutation(400) for _ in range(3)], axis=1)[:300]    # 300 "elements"
    bary = np.array([[2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
    # three sources per element near its first node, W rows interpolating the element's nodes
    src = (nodes[tri[:, 0]][:, None, :] + rng.normal(scale=0.8, size=(300, 3, 3))).reshape(-1, 3)
    rows = np.repeat(np.arange(900), 3)
    cols = np.repeat(tri, 3, axis=0).reshape(-1)
    W = sps.csr_matrix((np.tile(bary, (300, 1)).reshape(-1) * 0.7, (rows, cols)), shape=(900, 400))
    f = rng.normal(size=(400, 3))
    tgt = rng.uniform(-1.0, 2.0, (200, 3)) * np.asarray(box)
    si = np.full(200, -1)
    si[:30] = np.arange(0, 90, 3)
    tgt[:30] = src[si[:30]]
    for window in ("es", "gaussian"):
        m = ps.EwaldMeshSum(box, 1e-4, n_src_hint=900, n_tgt_hint=200, window=window)
        a = m.prepare(src, W @ f).evaluate(tgt, si)
        b = m.prepare_linear(src, W, f).evaluate(tgt, si)
        assert _err(b, a) < 1e-13, f"{window}: prepare_linear differs from prepare by {_err(b, a):.1e}"
        nm = m.node_map(src, W)
        assert m.node_map(src.copy(), W) is nm                  # kept for this W and source set
        assert m.node_map(src, W.copy()) is not nm              # another W: a new map
        threads = numba.get_num_threads()
        try:
            numba.set_num_threads(1)
            c = m.prepare_linear(src, W, f).evaluate(tgt, si)
        finally:
            numba.set_num_threads(threads)
        assert np.array_equal(b, m.prepare_linear(src, W, f).evaluate(tgt, si))
        assert np.array_equal(b, c), f"{window}: the node map's bits depend on the thread count"
    ref = _ref(src, W @ f, tgt[30:], box)
    assert _err(m.prepare_linear(src, W, f).evaluate(tgt[30:]), ref) <= 1e-4
    with pytest.raises(ValueError, match="W"):
        m.prepare_linear(src, W, f[:-1])


def test_fixed_sources_parameters_meet_tol():
    """fixed_sources=True (finer grid, shorter rc, grid capped) still meets tol; prepared == evaluate."""
    box, tol = PAPER_BOX, 1e-5
    src, F, tgt = _config(box, 150, 100, seed=23)
    ref = _ref(src, F, tgt, box)
    m = ps.EwaldMeshSum(box, tol, n_src_hint=30000, n_tgt_hint=1000, fixed_sources=True)
    u = m.prepare(src, F).evaluate(tgt)
    assert np.prod(m.params.grid) <= 2 ** 21
    assert m.params.rc < ps.EwaldMeshSum(box, tol, n_src_hint=30000, n_tgt_hint=1000).params.rc
    assert _err(u, ref) <= tol, f"fixed-sources mesh error {_err(u, ref):.2e} > tol {tol:g}"
    assert np.array_equal(u, m.evaluate(src, F, tgt))


def test_large_given_xi_meets_tol():
    """A given xi far above the cost model's (0.6-0.7 in the paper box at tol 1e-4, the model's
    0.16) keeps the window's error within its share: its width is bounded by the rounding its
    deconvolution amplifies (ewald._window_choice, ewald._es_exponents), for both windows.

    The window's part is measured against the same xi, rc and kc with the window's share cut
    to 1e-4 of tol; the whole sum is held to tol at xi 0.6. (At 0.7 the real and wave parts
    alone reach 1.0 tol, for every support: their a priori shares are optimistic that far
    from the cost model's xi.)"""
    from pbem.bem.spectral import EwaldMeshSum

    box = np.array([175.0, 50.0, 50.0])
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 1, (300, 3)) * box
    F = rng.normal(size=src.shape)
    si = np.arange(len(src))
    ref = EwaldMeshSum(box, 1e-8, n_src_hint=300, n_tgt_hint=300).evaluate(src, F, src, si)
    scale = np.abs(ref).max()
    for window in ewald.WINDOWS:
        for xi in (0.6, 0.7):
            m = EwaldMeshSum(box, 1e-4, xi, n_src_hint=300, n_tgt_hint=300, window=window)
            u = m.evaluate(src, F, src, si)
            fine = EwaldMeshSum(box, 1e-4, xi, n_src_hint=300, n_tgt_hint=300, window=window,
                                parts=(0.2, 0.2, 2e-5), over=m.params.oversampling)
            assert (fine.params.rc, fine.params.kc) == (m.params.rc, m.params.kc)
            e_win = np.abs(u - fine.evaluate(src, F, src, si)).max() / scale
            assert e_win <= 0.2e-4, f"{window} window at xi {xi}: window error {e_win:.2e} > its share 2e-5"
            if xi == 0.6:
                e = np.abs(u - ref).max() / scale
                assert e <= 1e-4, f"{window} window at xi {xi}: error {e:.2e} > tol 1e-4"

"""The blob coupling of cells with the walls (pbem.cells.blobs) against exact properties and the force sheet."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pbem.cells.blobs import BlobCoupling, blob_minus_stokeslet, shell_kernel


def _dirs(n, rng):
    d = rng.standard_normal((n, 3))
    return d / np.linalg.norm(d, axis=1)[:, None]


def test_shell_kernel_is_the_translating_sphere():
    """Continuous at r = eps with the rigid sphere's velocity 4/(3 eps) (F/(6 pi mu eps) in 1/(8 pi mu))."""
    e = _dirs(5, np.random.default_rng(0))
    eps = 1.7
    K_in = shell_kernel(e * (eps * (1 - 1e-12)), eps)
    K_out = shell_kernel(e * (eps * (1 + 1e-12)), eps)
    assert np.allclose(K_in, 4.0 / (3.0 * eps) * np.eye(3)) and np.allclose(K_out, K_in, atol=1e-9)


def test_blob_equals_stokeslet_beyond_two_eps():
    """The blob has zero second moment: its flow is exactly the point Stokeslet from 2 eps on."""
    rng = np.random.default_rng(1)
    eps = 1.3
    for r in (2.0 * eps * (1 + 1e-12), 3.1, 10.0):
        assert not blob_minus_stokeslet(_dirs(4, rng) * r, eps).any()
    # continuous there: just inside 2 eps the difference is at rounding level
    assert np.abs(blob_minus_stokeslet(_dirs(4, rng) * (2.0 * eps * (1 - 1e-12)), eps)).max() < 1e-10
    # and inside it is not (the coupling changes only there)
    assert np.abs(blob_minus_stokeslet(_dirs(4, rng) * 1.9 * eps, eps)).max() > 1e-3


def _pillar_mesh(tmp_path, size=1.0):
    from pbem.bem.solver import build_mesh
    from pbem.scene import parse_scene

    sc = parse_scene({"domain": {"box": [40.0, 40.0, 20.0], "flow": [1.0, 0.0, 0.0]},
                      "mesh": {"size": size},
                      "bodies": [{"kind": "pillar", "name": "p", "section": "square",
                                  "center": [20.0, 20.0], "side": 15.0}]})
    return sc, build_mesh(sc, cache_dir=tmp_path)


def _shell_mean_abs_z(d, rho):
    """Mean of |z| over a sphere of radius rho centred at height d >= 0."""
    return d if d >= rho else (rho * rho + d * d) / (2.0 * rho)


@pytest.mark.parametrize("d", [1.0, 1.8, 3.5])
def test_at_cells_matches_the_force_sheet(tmp_path, d):
    """Uniform traction on a flat face: int (b - G) f dS = -4 pi (<|z|>_blob - d) f tangential, 0 normal.

    The sheet's flow is -(|z|/2) f (mu = 1; 8 pi times that in G's normalisation) plus a
    constant; b - G averages it over the blob minus its centre value, and the blob (reach
    2 eps = 4 < 7.5) stays on the face x = 27.5 of the 15a pillar.
    """
    sc, mesh = _pillar_mesh(tmp_path)
    eps = 2.0
    bc = BlobCoupling(mesh, eps, sc.box)
    tgt = np.array([[27.5 + d, 20.0, 10.0]])
    mean = (4 / 3) * _shell_mean_abs_z(d, eps) - (1 / 3) * _shell_mean_abs_z(d, 2 * eps)
    for f0, want in (([0.0, 1.0, 0.0], -4 * math.pi * (mean - d)), ([0.0, 0.0, 1.0], -4 * math.pi * (mean - d)),
                     ([1.0, 0.0, 0.0], 0.0)):
        f = np.tile(f0, (mesh.n_nodes, 1))
        u = bc.at_cells(tgt, f)[0]
        comp = int(np.argmax(f0))
        assert abs(u[comp] - want) < 2e-3 * max(abs(want), 1.0), (d, f0, u, want)
        assert np.abs(np.delete(u, comp)).max() < 2e-3, (d, f0, u)


def test_at_cells_memo_is_the_blob_at_the_cube_centre(tmp_path):
    """With keys and reuse > 0, at_cells is its value at the centre of each point's cube (to
    rounding); a point that stays in its cube reuses its rows, one that leaves gets new ones."""
    sc, mesh = _pillar_mesh(tmp_path)
    reuse = 0.05
    plain, memo = BlobCoupling(mesh, 2.0, sc.box), BlobCoupling(mesh, 2.0, sc.box, reuse=reuse)
    rng = np.random.default_rng(3)
    x = np.column_stack([27.5 + rng.uniform(0.5, 4.0, 40), rng.uniform(8, 32, 40), rng.uniform(3, 17, 40)])
    f = rng.normal(size=(mesh.n_nodes, 3))
    keys = np.arange(40) * 5 + 2
    centres = (np.floor(x / reuse) + 0.5) * reuse
    ref = plain.at_cells(centres, f)
    scale = np.abs(ref).max()
    assert scale > 0
    assert np.abs(memo.at_cells(x, f, keys) - ref).max() < 1e-12 * scale
    assert memo.memo.built == 40 and memo.memo.reused == 0
    y = centres + 0.4 * reuse * np.sin(np.arange(40))[:, None]  # the same cubes, another traction
    g = rng.normal(size=(mesh.n_nodes, 3))
    assert np.abs(memo.at_cells(y[::-1], g, keys[::-1]) - plain.at_cells(centres[::-1], g)).max() < 1e-12 * scale
    assert memo.memo.built == 40 and memo.memo.reused == 40
    z = x + np.array([3 * reuse, 0.0, 0.0])
    assert np.abs(memo.at_cells(z, f, keys) - plain.at_cells((np.floor(z / reuse) + 0.5) * reuse, f)).max() \
        < 1e-12 * scale
    assert memo.memo.built == 80
    # without keys: the value at the points themselves
    assert np.abs(memo.at_cells(x, f) - plain.at_cells(x, f)).max() == 0.0


def test_at_nodes_touches_only_nodes_within_two_eps(tmp_path):
    """The correction at the nodes is local: nodes 2 eps or more from the cell keep the point Stokeslet."""
    sc, mesh = _pillar_mesh(tmp_path, size=1.5)
    bc = BlobCoupling(mesh, 1.5, sc.box)
    x = np.array([[27.5 + 1.2, 21.0, 9.0]])
    vn = bc.at_nodes(x, np.array([[0.3, -1.0, 0.4]]))
    dist = np.linalg.norm(mesh.nodes - x, axis=1)
    hit = np.flatnonzero(np.abs(vn).sum(axis=1) > 0)
    assert len(hit) > 3 and (dist[hit] < 3.0).all()
    assert not vn[dist >= 3.0].any()

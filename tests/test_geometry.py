"""Exact and convergent properties of the generated wall meshes (pbem.bem.geometry).

References used below:
- Euler characteristic V - E + F: 0 for a torus (a z-periodic tube with merged rims),
  2 for a sphere; a closed 2-manifold has every edge in exactly two triangles.
- An inscribed flat-triangle surface approximates a smooth one with area error O(h^2).
- Divergence theorem: for a closed polyhedron, integral of x . n dS = 3 * volume (div x = 3);
  for the field (x - a)_xy (div = 2) over a z-periodic tube the caps contribute nothing
  (field has no z part), so the tube integral is 2 * section area * Lz.
- Paper (seed paper section 2.4): 1920 triangles per 15 x 15 x 50 pillar.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import meshio
import numpy as np
import pytest

import pbem.bem.geometry as geometry
from pbem.errors import InputError
from pbem.presets import PAPER_MESH_SIZE
from pbem.bem.geometry import (build_mesh, import_mesh, pillar_mesh,
                           sphere_mesh)

BOX = (60.0, 50.0, 20.0)
LZ = BOX[2]


def square(center=(20.0, 25.0), side=8.0, name="sq"):
    return SimpleNamespace(kind="pillar", name=name, section="square", center=center, side=side)


def circle(center=(20.0, 25.0), radius=5.0, name="ci"):
    return SimpleNamespace(kind="pillar", name=name, section="circle", center=center,
                           radius=radius)


def sphere(center=(1.0, -2.0, 3.0), radius=2.0, name="sp"):
    return SimpleNamespace(kind="sphere", name=name, center=center, radius=radius)


def euler(m):
    """Return (V - E + F, counts of triangles per undirected edge)."""
    e = np.sort(m.tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return m.n_nodes - len(counts) + m.n_elements, counts


def order(sizes, errors):
    """Return the least-squares slope of log|error| against log(size)."""
    return np.polyfit(np.log(sizes), np.log(np.abs(errors)), 1)[0]


# --------------------------------------------------------------------------- pillars


@pytest.mark.parametrize("body", [square(), circle()], ids=["square", "circle"])
def test_rims_match_node_for_node(body):
    raw = geometry._pillar_raw(body, BOX, 1.5)
    m = pillar_mesh(body, BOX, 1.5)
    top = raw.partner >= 0
    # Unmerged rims: same count on both rims, and merging removes exactly the top copies.
    assert top.sum() == np.sum(np.abs(raw.points[:, 2]) < 1e-12) > 0
    assert np.allclose(raw.points[top, 2], LZ, atol=1e-12)
    assert m.n_nodes == len(raw.points) - top.sum()
    # No merged node sits on the top rim; every top-rim vertex is its node shifted by Lz.
    assert np.all(m.nodes[:, 2] < LZ - 1e-9)
    lifted = m.verts - m.nodes[m.tris]
    is_top = np.abs(m.verts[..., 2] - LZ) < 1e-12
    assert is_top.any()
    assert np.array_equal(lifted[is_top], np.tile([0.0, 0.0, LZ], (is_top.sum(), 1)))
    assert np.array_equal(lifted[~is_top], np.zeros(((~is_top).sum(), 3)))


@pytest.mark.parametrize("body", [square(), circle()], ids=["square", "circle"])
def test_tube_is_a_torus(body):
    m = pillar_mesh(body, BOX, 1.5)
    chi, counts = euler(m)
    assert chi == 0
    assert np.all(counts == 2)
    assert m.body_closed == [True] and m.body_names == [body.name]
    assert m.n_nodes * 2 == m.n_elements  # V = F/2 on a triangulated torus


def test_square_tube_area_and_divergence_exact():
    side = 8.0
    m = pillar_mesh(square(side=side), BOX, 1.3)
    assert m.areas.sum() == pytest.approx(4 * side * LZ, rel=1e-12)
    # (x - axis)_xy . n integrates to 2 * section area * Lz; positive means outward.
    x = m.centroids - np.array([20.0, 25.0, 0.0])
    x[:, 2] = 0.0
    flux = np.sum(np.einsum("ij,ij->i", x, m.normals) * m.areas)
    assert flux == pytest.approx(2 * side**2 * LZ, rel=1e-12)
    assert np.all(np.einsum("ij,ij->i", x, m.normals) > 0)


def test_circle_tube_area_and_divergence_converge():
    r = 5.0
    sizes = np.array([2.0, 1.0, 0.5])
    area_err, flux_err = [], []
    for h in sizes:
        m = pillar_mesh(circle(radius=r), BOX, h)
        rn = np.hypot(m.nodes[:, 0] - 20.0, m.nodes[:, 1] - 25.0)
        assert np.allclose(rn, r, atol=1e-12)  # nodes on the cylinder
        area_err.append(m.areas.sum() - 2 * math.pi * r * LZ)
        x = m.centroids - np.array([20.0, 25.0, 0.0])
        x[:, 2] = 0.0
        flux_err.append(np.sum(np.einsum("ij,ij->i", x, m.normals) * m.areas)
                        - 2 * math.pi * r**2 * LZ)
    p_area, p_flux = order(sizes, area_err), order(sizes, flux_err)
    print(f"circular tube: area order {p_area:.2f}, flux order {p_flux:.2f}")
    assert p_area > 1.7 and p_flux > 1.7
    assert all(e < 0 for e in area_err)  # inscribed: smaller than the cylinder
    assert abs(flux_err[-1]) / (2 * math.pi * r**2 * LZ) < 0.01


def test_pillar_on_box_face_is_unwrapped():
    # The paper's staggered row has pillars centered on y = 0: they span y in [-7.5, 7.5].
    body = square(center=(52.5, 0.0), side=15.0)
    m = pillar_mesh(body, (175.0, 50.0, 50.0), 2.5)
    assert m.nodes[:, 1].min() == pytest.approx(-7.5)
    assert m.nodes[:, 1].max() == pytest.approx(7.5)
    assert m.areas.sum() == pytest.approx(4 * 15.0 * 50.0, rel=1e-12)
    chi, counts = euler(m)
    assert chi == 0 and np.all(counts == 2)
    out = m.centroids[:, :2] - np.array([52.5, 0.0])
    assert np.all(np.einsum("ij,ij->i", out, m.normals[:, :2]) > 0)


def test_paper_size_triangle_count_and_quality():
    m = pillar_mesh(square(center=(27.5, 12.5), side=15.0), (175.0, 50.0, 50.0),
                    PAPER_MESH_SIZE)
    assert abs(m.n_elements - 1920) <= 0.05 * 1920
    v = m.verts
    e = np.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]], axis=1)
    length = np.linalg.norm(e, axis=2)
    quality = 4 * math.sqrt(3) * m.areas / np.sum(length**2, axis=1)  # 1 = equilateral
    cosines = [-np.einsum("ij,ij->i", e[:, k - 1], e[:, k]) / (length[:, k - 1] * length[:, k])
               for k in range(3)]
    min_angle = np.degrees(np.arccos(np.clip(cosines, -1, 1))).min()
    print(f"paper size {PAPER_MESH_SIZE}: {m.n_elements} triangles, {m.n_nodes} merged nodes, "
          f"min angle {min_angle:.1f} deg, quality min {quality.min():.3f} mean {quality.mean():.3f}")
    assert min_angle > 30.0 and quality.mean() > 0.95


# --------------------------------------------------------------------------- spheres


def test_sphere_topology_and_nodes_on_sphere():
    body = sphere()
    m = sphere_mesh(body, 0.5)
    chi, counts = euler(m)
    assert chi == 2 and np.all(counts == 2)
    d = np.linalg.norm(m.nodes - np.array(body.center), axis=1)
    assert np.allclose(d, body.radius, atol=1e-12)
    assert np.array_equal(m.verts, m.nodes[m.tris])  # no periodic shift on a closed body


def test_sphere_area_and_volume_converge_outward():
    body = sphere()
    r = body.radius
    sizes = np.array([0.8, 0.4, 0.2])
    area_err, vol_err = [], []
    for h in sizes:
        m = sphere_mesh(body, h)
        area_err.append(m.areas.sum() - 4 * math.pi * r**2)
        x = m.centroids - np.array(body.center)  # x . n is constant on a flat triangle
        assert np.all(np.einsum("ij,ij->i", x, m.normals) > 0)
        flux = np.sum(np.einsum("ij,ij->i", m.centroids, m.normals) * m.areas)
        vol_err.append(flux - 3 * (4 / 3) * math.pi * r**3)
    p_area, p_vol = order(sizes, area_err), order(sizes, vol_err)
    print(f"sphere: area order {p_area:.2f}, x.n flux order {p_vol:.2f}")
    assert p_area > 1.7 and p_vol > 1.7
    assert abs(vol_err[-1]) / (4 * math.pi * r**3) < 0.01


# --------------------------------------------------------------------------- imported meshes


def test_import_round_trip_reorients_outward(tmp_path):
    body = sphere()
    m = sphere_mesh(body, 0.6)
    path = tmp_path / "inside_out.vtu"
    meshio.write(path, meshio.Mesh(m.nodes, [("triangle", m.tris[:, ::-1])]))
    got = import_mesh(SimpleNamespace(kind="mesh", name="imp", file=path))
    assert got.body_closed == [True]
    assert got.n_nodes == m.n_nodes and got.n_elements == m.n_elements
    x = got.centroids - np.array(body.center)
    assert np.all(np.einsum("ij,ij->i", x, got.normals) > 0)
    assert got.areas.sum() == pytest.approx(m.areas.sum(), rel=1e-12)


def test_import_welds_stl_style_duplicates_and_fixes_mixed_orientation(tmp_path):
    m = sphere_mesh(sphere(), 0.6)
    tris = m.tris.copy()
    tris[::3] = tris[::3, ::-1]  # inconsistent orientation
    soup = m.nodes[tris].reshape(-1, 3)  # every triangle with its own three points
    path = tmp_path / "soup.vtu"
    meshio.write(path, meshio.Mesh(soup, [("triangle", np.arange(len(soup)).reshape(-1, 3))]))
    got = import_mesh(SimpleNamespace(kind="mesh", name="soup", file=path))
    assert got.body_closed == [True] and got.n_nodes == m.n_nodes
    x = got.centroids - np.array(sphere().center)
    assert np.all(np.einsum("ij,ij->i", x, got.normals) > 0)


def test_import_open_surface_is_not_closed(tmp_path):
    m = sphere_mesh(sphere(center=(0.0, 0.0, 0.0)), 0.6)
    keep = m.centroids[:, 2] > 0
    path = tmp_path / "cap.vtu"
    meshio.write(path, meshio.Mesh(m.nodes, [("triangle", m.tris[keep])]))
    got = import_mesh(SimpleNamespace(kind="mesh", name="cap", file=path))
    assert got.body_closed == [False] and got.n_elements == keep.sum()


def test_import_errors_name_the_key(tmp_path):
    missing = SimpleNamespace(kind="mesh", name="x", file=tmp_path / "nope.stl")
    with pytest.raises(InputError) as err:
        build_mesh([sphere(), missing], BOX, 1.0)
    assert err.value.key == "bodies[1].file"
    lines = tmp_path / "lines.vtu"
    meshio.write(lines, meshio.Mesh(np.eye(3), [("line", np.array([[0, 1], [1, 2]]))]))
    with pytest.raises(InputError, match="no triangles"):
        import_mesh(SimpleNamespace(kind="mesh", name="x", file=lines), key="bodies[0].file")
    junk = tmp_path / "junk.stl"
    junk.write_text("this is not a mesh\n")
    with pytest.raises(InputError) as err:
        import_mesh(SimpleNamespace(kind="mesh", name="x", file=junk), key="bodies[3].file")
    assert err.value.key == "bodies[3].file"


# --------------------------------------------------------------------------- build and cache


def test_build_mesh_cache_hit_is_identical_and_skips_gmsh(tmp_path, monkeypatch):
    bodies = [square(name="a"), circle(center=(45.0, 10.0), name="b"),
              sphere(center=(5.0, 5.0, 5.0), name="c")]
    s1: dict = {}
    first = build_mesh(bodies, BOX, 1.5, cache_dir=tmp_path, stats=s1)
    assert s1["generated"] == 3 and s1["cache_hits"] == 0
    assert len(list(tmp_path.glob("*.vtu"))) == 3

    def no_gmsh(*args, **kwargs):
        raise AssertionError("gmsh called on a cache hit")

    monkeypatch.setattr(geometry.gmsh, "initialize", no_gmsh)
    monkeypatch.setattr(geometry.gmsh.model.mesh, "generate", no_gmsh)
    s2: dict = {}
    second = build_mesh(bodies, BOX, 1.5, cache_dir=tmp_path, stats=s2)
    assert s2["generated"] == 0 and s2["cache_hits"] == 3
    for name in ("nodes", "tris", "verts", "body"):
        assert np.array_equal(getattr(first, name), getattr(second, name)), name
    assert second.body_names == ["a", "b", "c"] and second.body_closed == [True] * 3
    assert list(np.unique(second.body)) == [0, 1, 2]


def test_cache_key_changes_with_what_determines_the_mesh():
    base = geometry.cache_key(square(), BOX, 1.5)
    assert geometry.cache_key(square(name="other"), BOX, 1.5) == base  # name is irrelevant
    assert geometry.cache_key(square(side=9.0), BOX, 1.5) != base
    assert geometry.cache_key(square(center=(20.0, 26.0)), BOX, 1.5) != base
    assert geometry.cache_key(square(), (60.0, 50.0, 21.0), 1.5) != base
    assert geometry.cache_key(square(), BOX, 1.4) != base


def test_gmsh_is_silent_and_finalized(capfd):
    pillar_mesh(square(), BOX, 3.0)
    sphere_mesh(sphere(), 1.0)
    out, _ = capfd.readouterr()
    assert out == ""
    assert not geometry.gmsh.isInitialized()
    with pytest.raises(ValueError):
        pillar_mesh(SimpleNamespace(kind="pillar", name="bad", section="hexagon",
                                    center=(0.0, 0.0)), BOX, 1.0)
    assert not geometry.gmsh.isInitialized()  # finalized on the error path too


# --------------------------------------------------------------------------- corner grading


def edge_distance(points, center=(20.0, 25.0), side=8.0):
    """Return the xy distance (P,) of points on a square tube to its nearest vertical edge."""
    dx = np.abs(points[:, 0] - center[0]) - side / 2
    dy = np.abs(points[:, 1] - center[1]) - side / 2
    return np.hypot(dx, dy)  # one of dx, dy is 0 on the tube's faces


def edge_lengths(m):
    """Return the mean edge length (E,) of every triangle."""
    v = m.verts
    return np.linalg.norm(v[:, [1, 2, 0]] - v, axis=2).mean(axis=1)


def test_graded_square_keeps_rims_topology_and_exact_area():
    side = 8.0
    body = square(side=side)
    raw = geometry._pillar_raw(body, BOX, 2.0, 0.4, 3.0)  # checks the rims itself, too
    top = raw.partner >= 0
    bottom = np.abs(raw.points[:, 2]) < 1e-12
    assert top.sum() == bottom.sum() > 4 * side / 2.0  # rims graded: more than uniform
    assert np.array_equal(np.sort(raw.partner[top]), np.flatnonzero(bottom))
    m = pillar_mesh(body, BOX, 2.0, corner_size=0.4, corner_distance=3.0)
    chi, counts = euler(m)
    assert chi == 0 and np.all(counts == 2)
    assert m.n_nodes * 2 == m.n_elements
    assert m.areas.sum() == pytest.approx(4 * side * LZ, rel=1e-12)
    x = m.centroids - np.array([20.0, 25.0, 0.0])
    x[:, 2] = 0.0
    assert np.all(np.einsum("ij,ij->i", x, m.normals) > 0)  # still outward
    assert np.sum(np.einsum("ij,ij->i", x, m.normals) * m.areas) == pytest.approx(
        2 * side**2 * LZ, rel=1e-12)


def test_graded_sizes_follow_the_linear_ramp():
    size, corner, dist = 2.0, 0.4, 3.0
    side = 16.0  # faces wide enough for an ungraded middle (d up to 8)
    m = pillar_mesh(square(side=side), BOX, size, corner_size=corner, corner_distance=dist)
    d = edge_distance(m.centroids, side=side)
    h = edge_lengths(m)
    near, far = h[d < 0.5 * corner], h[d > dist + size]
    print(f"graded: {m.n_nodes} nodes, edge length {near.mean():.3f} at the edges, "
          f"{far.mean():.3f} beyond corner_distance")
    assert near.mean() == pytest.approx(corner, rel=0.25)
    assert far.mean() == pytest.approx(size, rel=0.15)
    # Everywhere the size tracks the ramp min(size, corner + (size - corner) d / dist), taken
    # at each triangle's vertex nearest to an edge (a triangle reaches down to it); binned
    # means over d stay within 20% of it.
    dv = edge_distance(m.verts.reshape(-1, 3), side=side).reshape(-1, 3).min(axis=1)
    ratio = h / np.minimum(size, corner + (size - corner) * dv / dist)
    for lo in np.arange(0.0, side / 2, 0.5):
        sel = (d > lo) & (d < lo + 0.5)
        assert 0.8 < ratio[sel].mean() < 1.2, lo
    # The vertical edges themselves are split into ~Lz / corner_size segments.
    on_edge = np.sum(edge_distance(m.nodes, side=side) < 1e-9)
    assert on_edge == pytest.approx(4 * LZ / corner, rel=0.1)


def test_grading_default_distance_and_what_ignores_it():
    body = square()
    a = pillar_mesh(body, BOX, 2.0, corner_size=0.5)
    b = pillar_mesh(body, BOX, 2.0, corner_size=0.5,
                    corner_distance=geometry.CORNER_DISTANCE_FACTOR * 2.0)
    assert np.array_equal(a.nodes, b.nodes) and np.array_equal(a.tris, b.tris)
    # Circular pillars and spheres ignore the keys (same mesh, same cache key).
    c0 = pillar_mesh(circle(), BOX, 1.5)
    c1 = pillar_mesh(circle(), BOX, 1.5, corner_size=0.3, corner_distance=2.0)
    assert np.array_equal(c0.nodes, c1.nodes) and np.array_equal(c0.tris, c1.tris)
    s0 = build_mesh([sphere()], BOX, 1.0)
    s1 = build_mesh([sphere()], BOX, 1.0, corner_size=0.3)
    assert np.array_equal(s0.nodes, s1.nodes)
    for other in (circle(), sphere()):
        assert geometry.cache_key(other, BOX, 1.5, 0.3, 2.0) == geometry.cache_key(other, BOX, 1.5)


def test_cache_key_of_graded_square():
    base = geometry.cache_key(square(), BOX, 1.5)
    graded = geometry.cache_key(square(), BOX, 1.5, 0.5)
    assert graded != base
    assert geometry.cache_key(square(), BOX, 1.5, 0.4) != graded
    assert geometry.cache_key(square(), BOX, 1.5, 0.5, 3.0) != graded
    # The default distance is resolved before hashing: spelling it out hits the same file.
    assert geometry.cache_key(square(), BOX, 1.5, 0.5,
                              geometry.CORNER_DISTANCE_FACTOR * 1.5) == graded


def test_scene_corner_keys_reach_the_mesh(tmp_path):
    from pbem.bem.solver import build_mesh as scene_mesh
    from pbem.scene import parse_scene

    raw = {"domain": {"box": list(BOX)}, "mesh": {"size": 2.0},
           "bodies": [{"kind": "pillar", "section": "square", "center": [20.0, 25.0],
                       "side": 8.0}]}
    uniform = parse_scene(raw)
    assert uniform.mesh_corner_size is None and uniform.mesh_corner_distance is None
    raw["mesh"].update(corner_size=0.5, corner_distance=3.0)
    graded = parse_scene(raw)
    assert (graded.mesh_corner_size, graded.mesh_corner_distance) == (0.5, 3.0)
    mu = scene_mesh(uniform, cache_dir=tmp_path)
    mg = scene_mesh(graded, cache_dir=tmp_path)
    assert mg.n_nodes > 2 * mu.n_nodes
    assert len(list(tmp_path.glob("*.vtu"))) == 2  # two cache entries, one per setting
    ref = pillar_mesh(square(side=8.0), BOX, 2.0, corner_size=0.5, corner_distance=3.0)
    assert np.array_equal(mg.nodes, ref.nodes)


@pytest.mark.parametrize("mesh, key", [
    ({"size": 2.0, "corner_size": 0.0}, "mesh.corner_size"),
    ({"size": 2.0, "corner_size": -1.0}, "mesh.corner_size"),
    ({"size": 2.0, "corner_size": "fine"}, "mesh.corner_size"),
    ({"size": 2.0, "corner_size": 2.5}, "mesh.corner_size"),       # larger than mesh.size
    ({"size": 2.0, "corner_size": 0.5, "corner_distance": 0}, "mesh.corner_distance"),
    ({"size": 2.0, "corner_size": 0.5, "corner_distance": True}, "mesh.corner_distance"),
    ({"size": 2.0, "corner_distance": 3.0}, "mesh.corner_distance"),  # without corner_size
])
def test_scene_corner_keys_validated(mesh, key):
    from pbem.scene import parse_scene

    raw = {"domain": {"box": list(BOX)}, "mesh": mesh, "bodies": []}
    with pytest.raises(InputError) as err:
        parse_scene(raw)
    assert err.value.key == key

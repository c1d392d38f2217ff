"""Distances to closed imported meshes against the analytic sphere, and cells kept off them.

Reference: a gmsh sphere of radius R written to a file and imported as kind = "mesh". Its
vertices lie on the sphere, so the polyhedron is inside it, and a flat triangle misses the
sphere by at most R - sqrt(R^2 - rho^2), rho <= h / sqrt(3) its circumradius (h its longest
edge): for any point, exact <= mesh distance <= exact + that sagitta.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import meshio
import numpy as np
import pytest

from pbem.cells import model as C
from pbem.errors import InputError
from pbem.bem.geometry import import_mesh, sphere_mesh
from pbem.cells.walls import MeshBodies, mesh_bodies, mesh_distance, push_out_mesh

R, CENTRE = 2.0, np.array([1.0, -2.0, 3.0])


def sphere_file(path, size=0.4, flip=True):
    """Write a gmsh sphere (R, CENTRE) to path, inside out when flip (import reorients it)."""
    m = sphere_mesh(SimpleNamespace(kind="sphere", name="s", center=tuple(CENTRE), radius=R), size)
    tris = m.tris[:, ::-1] if flip else m.tris
    meshio.write(path, meshio.Mesh(m.nodes, [("triangle", tris)]))
    return path, float(m.diameters.max())


def sagitta(h):
    return R - math.sqrt(R * R - h * h / 3.0)


def imported(path) -> MeshBodies:
    body = SimpleNamespace(kind="mesh", name="ball", file=path)
    return mesh_bodies([body], import_mesh(body))


@pytest.mark.parametrize("flip", [False, True])
def test_distance_and_sign_match_the_sphere(tmp_path, flip):
    path, h = sphere_file(tmp_path / "ball.vtu", flip=flip)
    mb = imported(path)
    sag = sagitta(h)
    rng = np.random.default_rng(1)
    p = CENTRE + rng.uniform(-2 * R, 2 * R, (3000, 3))
    exact = np.linalg.norm(p - CENTRE, axis=1) - R
    d, n, body = mesh_distance(mb, p, None)
    assert (body == 0).all()
    assert (d >= exact - 1e-12).all() and (d <= exact + sag + 1e-12).all(), sag
    clear = np.abs(exact) > sag
    assert np.array_equal(d[clear] < 0, exact[clear] < 0) and (exact < -sag).sum() > 100
    radial = (p - CENTRE) / np.linalg.norm(p - CENTRE, axis=1)[:, None]
    far = np.abs(exact) > 0.5
    assert np.einsum("ij,ij->i", n[far], radial[far]).min() > 0.98  # outward, both sides


def test_periodic_images_and_cutoff(tmp_path):
    path, h = sphere_file(tmp_path / "ball.vtu")
    mb = imported(path)
    box = (8.0, 8.0, 8.0)
    q = CENTRE + np.array([[0.0, 0.0, R + 0.5], [0.0, 0.0, 0.0]])
    d0, _, _ = mesh_distance(mb, q, box)
    d1, _, _ = mesh_distance(mb, q + np.array([8.0, -16.0, 24.0]), box)
    assert np.allclose(d0, d1, atol=1e-12) and -R <= d0[1] <= -R + sagitta(h) + 1e-12
    far = CENTRE + np.array([[0.0, 0.0, R + 3.0]])
    d, _, body = mesh_distance(mb, far, None, cutoff=1.0)
    assert d[0] == np.inf and body[0] == -1
    assert mesh_distance(mb, far, None)[0][0] >= 3.0 - 1e-12


def test_push_out_keeps_cells_off_and_leaves_the_others(tmp_path):
    path, h = sphere_file(tmp_path / "ball.vtu")
    mb = imported(path)
    rng = np.random.default_rng(2)
    p = CENTRE + rng.uniform(-R - 2, R + 2, (2000, 3))
    q, k = push_out_mesh(mb, p, None, 1.0)
    d0 = mesh_distance(mb, p, None)[0]
    d1 = mesh_distance(mb, q, None)[0]
    near = d0 < 1.0
    assert k == near.sum() and k > 300  # the 3a ball is 0.22 of the 8a cube
    assert d1.min() >= 1.0 - 1e-9
    assert np.array_equal(q[~near], p[~near])
    # a pushed point is 1a off the polyhedron, so 1a less at most the sagitta off the sphere
    r = np.linalg.norm(q[near] - CENTRE, axis=1)
    assert r.min() >= R + 1.0 - sagitta(h) - 1e-9 and r.max() <= R + 1.0 + 1e-9


def mesh_scene(path, place):
    from pbem.scene import parse_scene

    return parse_scene({
        "domain": {"flow": [1.0, 0.0, 0.0]},
        "mesh": {"size": 1.0},
        "bodies": [{"kind": "mesh", "name": "ball", "file": str(path)}],
        "cells": {"radius": 1.0, "place": place},
        "adhesion": {"k": 10.0, "c": 50.0, "r_ad": 3.0, "r_det": 6.0},
        "time": {"t_end": 0.5, "dt": 0.05},
        "output": {"every": 0.5, "checkpoint_every": 0.5}})


def test_run_keeps_cells_off_an_imported_body(tmp_path, mesh_dir):
    """A cell put inside the body is moved out by the step's events; a placed one is refused."""
    from pbem.cells.dynamics import Dynamics
    from pbem.cells.state import initial_state
    from pbem.cells.flow import build_flow

    path, _ = sphere_file(tmp_path / "ball.vtu", size=0.8)
    outside = [{"position": [float(CENTRE[0]) - R - 2.0, float(CENTRE[1]), float(CENTRE[2])],
                "state": "free"}]
    inside = [*outside, {"position": [float(v) for v in CENTRE + 0.5], "state": "free"}]
    sc = mesh_scene(path, outside)
    solver, flow = build_flow(sc, progress=lambda m: None)
    try:
        dyn = Dynamics(sc, flow)
        assert dyn.bodies.meshed is not None and dyn.bodies.meshed.names == ["ball"]
        st = initial_state(sc, None, dyn)
        st.cells.pos[0] = CENTRE + np.array([0.3, 0.2, -0.1])  # as if a step had put it there
        ev = dyn.events(st)
        assert ev["pushed"] == 1 and st.n_pushed == 1
        assert mesh_distance(dyn.bodies.meshed, st.cells.pos, None)[0][0] >= 1.0 - 1e-9
        assert st.cells.state[0] == C.FREE
        with pytest.raises(InputError) as e:
            initial_state(mesh_scene(path, inside), None, Dynamics(mesh_scene(path, inside), flow))
        assert e.value.key == "cells.place[1].position" and "inside body 'ball'" in str(e.value)
    finally:
        if solver is not None:
            solver.destroy()


def test_open_surfaces_have_no_inside(tmp_path):
    """An open imported surface (a cap) is left out: cells are not kept off it."""
    m = sphere_mesh(SimpleNamespace(kind="sphere", name="s", center=tuple(CENTRE), radius=R), 0.6)
    keep = m.centroids[:, 2] > CENTRE[2]
    path = tmp_path / "cap.vtu"
    meshio.write(path, meshio.Mesh(m.nodes, [("triangle", m.tris[keep])]))
    body = SimpleNamespace(kind="mesh", name="cap", file=path)
    assert mesh_bodies([body], import_mesh(body)) is None

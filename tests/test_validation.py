"""Validation of the whole solver (scene -> Gmsh -> Ewald -> PETSc) against physics references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pbem.bem.solver import solve_scene
from pbem.sim.converge import hasimoto_K, observed_order
from pbem.scene import parse_scene

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("mesh_dir")]


def sphere_scene(size, box=None, tol=None, xi=None, radius=1.0, flow=(1.0, 0.0, 0.0)):
    raw = {"domain": {"flow": list(flow)}, "mesh": {"size": size},
           "bodies": [{"kind": "sphere", "center": [0.0, 0.0, 0.0], "radius": radius}]}
    if box is not None:
        raw["domain"]["box"] = [box] * 3
        raw["ewald"] = {"tol": tol or 1e-6}
        if xi is not None:
            raw["ewald"]["xi"] = xi
    return parse_scene(raw)


class ConvergenceCase:
    """Three refinements, polyfit of log error on log h; fails when the rate drops."""

    expected_rate: float
    tolerance: float
    sizes: tuple[float, ...]

    def error(self, size: float) -> float:
        raise NotImplementedError

    def test_rate(self):
        errs = np.array([self.error(h) for h in self.sizes])
        rate = observed_order(np.array(self.sizes), errs)
        print(f"{type(self).__name__}: sizes {self.sizes} errors {errs} observed rate {rate:.2f}")
        assert rate > self.expected_rate - self.tolerance, (
            f"observed convergence rate {rate:.2f} < expected {self.expected_rate} - "
            f"{self.tolerance} (errors {errs})")


class TestFreeSpaceSphereDrag(ConvergenceCase):
    """Drag of a fixed unit sphere in uniform flow: 6 pi mu a U (Stokes)."""

    expected_rate = 2.0
    tolerance = 0.3
    sizes = (0.6, 0.42, 0.3)

    def error(self, size):
        sol = solve_scene(sphere_scene(size))
        return abs(sol.forces[0, 0] / (6 * math.pi) - 1.0)


def test_free_space_sphere_drag_and_uniform_traction():
    sol = solve_scene(sphere_scene(0.15))
    F = sol.forces[0]
    assert abs(F[0] / (6 * math.pi) - 1) < 5e-3, F
    assert abs(F[1]) < 1e-3 and abs(F[2]) < 1e-3
    # traction of the fluid on a fixed sphere in uniform flow: uniform 3 mu U / (2a) e_x
    # plus the gauge pressure (zero mean normal traction here, so it is exactly 3/2 e_x)
    t = sol.traction
    dev = np.linalg.norm(t - [1.5, 0.0, 0.0], axis=1)
    # O(h^2) from flat triangles; largest at the few irregular nodes of the octant patches
    # (measured: rms 0.093 at h = 0.4, 0.020 at h = 0.2)
    assert np.sqrt(np.mean(dev ** 2)) < 0.015 * 1.5 and dev.max() < 0.04 * 1.5, (dev.max(), dev.mean())
    assert sol.info["operator"]["condition_estimate"] > 1


def test_flow_field_of_fixed_sphere():
    """Velocity from eq. 2.1 matches the analytic Stokes flow past a fixed sphere."""
    sol = solve_scene(sphere_scene(0.25))
    rng = np.random.default_rng(3)
    d = rng.normal(size=(40, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    r = rng.uniform(1.2, 4.0, size=40)
    x = d * r[:, None]
    U = np.array([1.0, 0.0, 0.0])
    # u = U - (3/4)(I/r + xx/r^3)U - (1/4)(I/r^3 - 3 xx/r^5)U  (a = 1)
    xu = x @ U
    exact = (U - 0.75 * (U / r[:, None] + x * (xu / r ** 3)[:, None])
             - 0.25 * (U / r[:, None] ** 3 - 3 * x * (xu / r ** 5)[:, None]))
    v = sol.velocity(x)
    assert np.max(np.linalg.norm(v - exact, axis=1)) < 1e-2


@pytest.mark.parametrize("phi", [0.001, 0.008])
def test_hasimoto_dilute_cubic_array(phi):
    """Drag in a simple cubic array vs Hasimoto's series 1/K = 1 - 1.7601 phi^1/3 + phi - 1.5593 phi^2."""
    L = (4 * math.pi / (3 * phi)) ** (1 / 3)
    sol = solve_scene(sphere_scene(0.25, box=L, tol=1e-7))
    K = sol.forces[0, 0] / (6 * math.pi)
    assert abs(K / hasimoto_K(phi) - 1) < 5e-3, (K, hasimoto_K(phi))


def test_independent_of_xi():
    """The periodic solution does not depend on the Ewald splitting parameter."""
    L = 10.0
    f = [solve_scene(sphere_scene(0.5, box=L, tol=1e-8, xi=xi)).forces[0, 0]
         for xi in (0.15, 0.45)]
    assert abs(f[0] / f[1] - 1) < 1e-6, f


def test_pillar_traction_is_z_invariant():
    """A circular pillar spanning z in cross flow: the traction does not depend on z."""
    raw = {"domain": {"box": [30.0, 30.0, 12.0]}, "mesh": {"size": 1.0}, "ewald": {"tol": 1e-6},
           "bodies": [{"kind": "pillar", "section": "circle", "center": [15.0, 15.0],
                       "radius": 4.0}]}
    sol = solve_scene(parse_scene(raw))
    x = sol.mesh.nodes
    t = sol.traction
    th = np.arctan2(x[:, 1] - 15.0, x[:, 0] - 15.0)
    # least-squares fit of each component in angle only (8 Fourier modes): what remains is
    # z dependence plus discretisation noise
    A = np.column_stack([np.ones_like(th)] + [f(k * th) for k in range(1, 9)
                                               for f in (np.cos, np.sin)])
    scale = np.max(np.abs(t))
    for c in range(2):
        coef, *_ = np.linalg.lstsq(A, t[:, c], rcond=None)
        res = np.abs(A @ coef - t[:, c])
        assert res.max() < 0.03 * scale, res.max() / scale
        # the rims are where a wrong periodic seam would show
        rim = np.isclose(x[:, 2], 0.0)
        assert rim.sum() > 10 and res[rim].max() < 0.03 * scale
    assert np.max(np.abs(t[:, 2])) < 0.03 * scale
    # the mean traction (per unit area) on the top half equals that on the bottom half
    fe = t[sol.mesh.tris].mean(axis=1) * sol.mesh.areas[:, None]
    top = sol.mesh.centroids[:, 2] > 6.0
    mt = fe[top].sum(0) / sol.mesh.areas[top].sum()
    mb = fe[~top].sum(0) / sol.mesh.areas[~top].sum()
    assert abs(mt[0] / mb[0] - 1) < 0.01, (mt, mb)


def _plane_flux_error(size, remainder):
    """Return |mean u_x - U| over a y-z plane between the images of a z-spanning pillar."""
    from pbem.parameters import QuadratureParams

    Ly = Lz = 12.0
    raw = {"domain": {"box": [20.0, Ly, Lz]}, "mesh": {"size": size}, "ewald": {"tol": 1e-7},
           "bodies": [{"kind": "pillar", "section": "circle", "center": [10.0, 6.0],
                       "radius": 3.0}]}
    sol = solve_scene(parse_scene(raw), quad=QuadratureParams(remainder=remainder))
    n = 24  # periodic trapezoid rule in y and z: spectrally accurate for the smooth integrand
    y, z = np.meshgrid((np.arange(n) + 0.5) * Ly / n, (np.arange(n) + 0.5) * Lz / n)
    pts = np.column_stack([np.full(y.size, 3.0), y.ravel(), z.ravel()])
    u = sol.velocity(pts)
    # (the plane averages of u_y, u_z are not fixed: the x-modes keep those components)
    return abs(u[:, 0].mean() - 1.0)


@pytest.mark.parametrize("size", [0.8, 0.55])
def test_flux_through_any_plane_is_the_mean_flow(size):
    """k = 0 omitted: the plane average of u_x is U for ANY wall traction (continuity).

    Only the wave vectors along x survive a y-z plane average, and their Stokeslet
    projector (I - k k / k^2) removes the x component; what is left is the Ewald error.
    """
    assert _plane_flux_error(size, "quadrature") < 1e-6


class TestNodePairRemainderFluxError(ConvergenceCase):
    """remainder = "nodes" breaks that exact property by its O(h^2) interpolation error."""

    expected_rate = 2.0
    tolerance = 0.3
    sizes = (0.8, 0.55, 0.4)

    def error(self, size):
        return _plane_flux_error(size, "nodes")


def test_velocity_on_the_wall_is_no_slip():
    """Points exactly on a square pillar's faces and edges (some on mesh edges): u ~ 0."""
    raw = {"domain": {"box": [30.0, 30.0, 10.0]}, "mesh": {"size": 1.0}, "ewald": {"tol": 1e-6},
           "bodies": [{"kind": "pillar", "section": "square", "center": [15.0, 15.0], "side": 10.0}]}
    sol = solve_scene(parse_scene(raw))
    s = np.arange(10.0, 20.01, 0.5)
    z = np.arange(0.0, 10.0, 0.5)
    pts = []
    for zz in z:
        for t in s:
            pts += [[t, 10.0, zz], [t, 20.0, zz], [10.0, t, zz], [20.0, t, zz]]
    u = np.linalg.norm(sol.velocity(np.array(pts)), axis=1)
    assert np.all(np.isfinite(u))
    # no slip holds to the discretisation error between nodes (measured: median 1.7e-4, max
    # 0.067 half a cell from a corner, where the traction is singular) and to the quadrature
    # error at the collocation nodes (measured 3.4e-6)
    assert np.median(u) < 2e-3 and u.max() < 0.1, (np.median(u), u.max())
    assert np.abs(sol.velocity(sol.mesh.nodes[::7])).max() < 1e-4

"""Single-layer operator and velocity kernels against exact Stokes solutions and brute force."""

import numpy as np
import pytest

from pbem.bem import kernels
from pbem.bem import quadrature as qd
from pbem.bem.greens import FreeSpace, make_green
from pbem.bem.mesh import SurfaceMesh
from pbem.parameters import QuadratureParams

EX = np.array([1.0, 0.0, 0.0])
# quadrature far beyond the defaults: the 'converged' reference of the quadrature itself
OVERKILL = QuadratureParams(singular_order=14, near_ratio=3.0, near_levels=3, near_degree=8,
                            mid_ratio=8.0, mid_degree=10, far_degree=8)


# ----------------------------------------------------------------------------- meshes
def geodesic_sphere(freq: int, radius: float = 1.0, center=(0.0, 0.0, 0.0)) -> SurfaceMesh:
    """Return a sphere mesh: icosahedron faces split into freq^2 triangles, nodes projected (10 freq^2 + 2 nodes)."""
    t = (1 + 5 ** 0.5) / 2
    ico = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                    [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    faces = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
             [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
             [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    ico /= np.linalg.norm(ico, axis=1)[:, None]
    index, pts, tris = {}, [], []

    def node(p):
        p = p / np.linalg.norm(p)
        key = tuple(np.round(p, 9))
        if key not in index:
            index[key] = len(pts)
            pts.append(p)
        return index[key]

    for a, b, c in faces:
        A, B, C = ico[a], ico[b], ico[c]
        ids = {(i, j): node(A + (B - A) * i / freq + (C - A) * j / freq)
               for i in range(freq + 1) for j in range(freq + 1 - i)}
        for i in range(freq):
            for j in range(freq - i):
                tris.append([ids[i, j], ids[i + 1, j], ids[i, j + 1]])
                if i + j < freq - 1:
                    tris.append([ids[i + 1, j], ids[i + 1, j + 1], ids[i, j + 1]])
    nodes = np.array(pts) * radius + np.asarray(center, float)
    tris = np.array(tris, dtype=np.int64)
    v = nodes[tris]
    outward = np.einsum("ij,ij->i", np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), v.mean(1) - center) > 0
    tris[~outward] = tris[~outward][:, [0, 2, 1]]  # normals point into the fluid (outwards)
    return SurfaceMesh(nodes, tris, nodes[tris], np.zeros(len(tris), np.int64), ["sphere"], [True])


def periodic_sphere(freq, box, center, radius):
    """Return a sphere mesh in a periodic box: nodes wrapped into [0, L), verts left unwrapped."""
    m = geodesic_sphere(freq, radius, center)
    return SurfaceMesh(np.mod(m.nodes, box), m.tris, m.verts, m.body, m.body_names, m.body_closed)


def stokes_fixed_sphere(x, a=1.0):
    """Return the exact velocity (P, 3) of uniform flow e_x past a fixed sphere of radius a at the origin."""
    r = np.linalg.norm(x, axis=1)[:, None]
    xx = x[:, :1]
    return EX - 0.75 * a * (EX / r + x * xx / r ** 3) - 0.25 * a ** 3 * (EX / r ** 3 - 3 * x * xx / r ** 5)


def brute_rows(mesh, J, rows, box=None):
    """Return (1/8pi) int J(x_i - y) phi_j dS for the given rows with J evaluated at every quadrature point.

    Duffy (14x14) on the elements touching x_i, a 400-point rule when the element's nearest
    image is within 2 diameters, a degree-10 rule otherwise. J (..., 3) -> (..., 3, 3).
    """
    db, dw = qd.duffy_rule(14)
    nb, nw = qd.subdivided_rule(8, 2)
    fb, fw = qd.triangle_rule(10)
    n = mesh.n_nodes
    out = np.zeros((len(rows), 3, n, 3))
    for a, i in enumerate(rows):
        x = mesh.nodes[i]
        d = x - mesh.centroids
        if box is not None:
            d -= box * np.round(d / box)
        near = np.linalg.norm(d, axis=1) < 2 * mesh.diameters
        touch = (mesh.tris == i).any(axis=1)
        groups = [(near & ~touch, nb, nw, None), (~near & ~touch, fb, fw, None)]
        for e in np.flatnonzero(touch):
            k = int(np.flatnonzero(mesh.tris[e] == i)[0])
            groups.append((np.arange(mesh.n_elements) == e, qd.rotate_rule(db, k), dw, k))
        for sel, b, w, k in groups:
            v = mesh.verts[sel]  # (e, 3, 3)
            if k is not None:
                v = v + (x - v[:, k])[:, None, :]  # the lattice image whose vertex is exactly x
            y = np.einsum("qk,ekd->eqd", b, v)
            Jv = J(x - y)  # (e, q, 3, 3)
            c = mesh.areas[sel][:, None] * w[None, :] / (8 * np.pi)
            blk = np.einsum("eq,qm,eqab->emab", c, b, Jv)
            for m in range(3):
                np.add.at(out[a], (slice(None), mesh.tris[sel, m]), blk[:, m].transpose(1, 0, 2))
    return out.reshape(3 * len(rows), 3 * n)


def mean_h(mesh):
    return float(mesh.diameters.mean())


# ----------------------------------------------------------------------------- convergence pattern
class ConvergenceCase:
    """Three refinements, observed order from np.polyfit on log(error) vs log(h)."""

    expected_rate = 2.0
    min_rate = 1.7
    freqs = (4, 8, 16)

    def error(self, freq) -> tuple[float, float]:
        """Return (h, error) at one refinement."""
        raise NotImplementedError

    def test_rate(self):
        h, err = np.array([self.error(n) for n in self.freqs]).T
        rate = np.polyfit(np.log(h), np.log(err), 1)[0]
        print(f"{type(self).__name__}: h={h}, err={err}, observed rate {rate:.2f} "
              f"(expected {self.expected_rate})")
        assert rate > self.min_rate, f"observed rate {rate:.2f} < {self.min_rate} (errors {err})"


@pytest.mark.slow
class TestSphereRowSums(ConvergenceCase):
    """Free space: (1/8pi) int G f dS = e_x on a sphere for f = (3/2) e_x (Stokes drag 6 pi a U)."""

    def error(self, freq):
        m = geodesic_sphere(freq)
        n = m.n_nodes
        f = np.tile(1.5 * EX, n)
        u = np.empty((n, 3))
        step = 400  # assemble in row blocks, as a distributed matrix would be filled
        for i0 in range(0, n, step):
            i1 = min(n, i0 + step)
            u[i0:i1] = (kernels.assemble_rows(m, FreeSpace(), QuadratureParams(), i0, i1) @ f).reshape(-1, 3)
        return mean_h(m), np.abs(u - EX).max()


def test_sphere_solve_drag_and_uniform_traction():
    m = geodesic_sphere(10)  # 1002 nodes, 3006 unknowns
    A = kernels.assemble(m, FreeSpace(), QuadratureParams())
    f = np.linalg.solve(A, np.tile(EX, m.n_nodes)).reshape(-1, 3)
    drag = m.integrate(f)[0]
    print("drag / 6pi =", drag / (6 * np.pi), "traction range", f[:, 0].min(), f[:, 0].max())
    assert abs(drag[0] / (6 * np.pi) - 1) < 5e-3
    assert np.abs(drag[1:]).max() < 1e-3 * drag[0]
    # exact traction (3/2) e_x is uniform: 1% pointwise on 1002 nodes
    assert np.abs(f - 1.5 * EX).max() < 0.015 * 1.5


def test_block_rows_and_layouts_agree():
    m = geodesic_sphere(3)
    full = kernels.assemble(m, FreeSpace(), QuadratureParams())
    n = m.n_nodes
    fortran = np.asfortranarray(np.full((3 * (n - 10), 3 * n), np.nan))
    kernels.assemble_rows(m, FreeSpace(), QuadratureParams(), 10, n, fortran)
    assert np.array_equal(fortran, full[30:])
    transposed = np.zeros((3 * n, 3 * 7)).T  # an F-ordered view of a C array, e.g. rows of A^T
    kernels.assemble_rows(m, FreeSpace(), QuadratureParams(), 3, 10, transposed)
    assert np.array_equal(transposed, full[9:30])


# ----------------------------------------------------------------------------- velocity
def test_velocity_exterior_stokes_flow_near_and_far():
    m = geodesic_sphere(16)
    f = np.tile(1.5 * EX, (m.n_nodes, 1))
    rng = np.random.default_rng(1)
    d = rng.normal(size=(30, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    errs = []
    for R in (1.05, 1.2, 2.0, 5.0):
        x = R * d
        u = EX + kernels.velocity(x, m, f, FreeSpace(), QuadratureParams())
        errs.append(np.abs(u - stokes_fixed_sphere(x)).max())
    print("velocity errors at 1.05, 1.2, 2, 5 a:", errs)
    # flat-triangle geometry error, O(h^2) ~ 1e-3 at 2562 nodes (largest next to the wall);
    # the quadrature part of the error is tested separately against OVERKILL below
    assert max(errs) < 2e-3


@pytest.mark.parametrize("radius", [1.0, 1.001, 1.05, 1.5])
def test_velocity_near_singular_quadrature(radius):
    # same mesh and f, default vs overkill quadrature: isolates the near-singular quadrature error
    m = geodesic_sphere(6)
    f = np.column_stack([1.5 + 0 * m.nodes[:, 0], np.sin(3 * m.nodes[:, 2]), m.nodes[:, 0] ** 2])
    rng = np.random.default_rng(2)
    d = rng.normal(size=(25, 3))
    x = radius * d / np.linalg.norm(d, axis=1)[:, None]
    u = kernels.velocity(x, m, f, FreeSpace(), QuadratureParams())
    ref = kernels.velocity(x, m, f, FreeSpace(), OVERKILL)
    assert np.abs(u - ref).max() < 2e-6 * np.abs(ref).max()


def test_velocity_on_wall_matches_operator_rows():
    # at the nodes, velocity() (Duffy split around the projected point) must reproduce -A f
    m = geodesic_sphere(5)
    f = np.column_stack([np.cos(m.nodes[:, 1]), m.nodes[:, 2], 0.5 + 0 * m.nodes[:, 0]])
    A = kernels.assemble(m, FreeSpace(), QuadratureParams())
    u = kernels.velocity(m.nodes, m, f, FreeSpace(), QuadratureParams())
    assert np.abs(u + (A @ f.ravel()).reshape(-1, 3)).max() < 1e-5 * np.abs(u).max()


# ----------------------------------------------------------------------------- periodic
BOX = np.array([4.0, 4.0, 4.0])
CENTER = (3.7, 3.8, 2.0)  # the sphere crosses the x and y faces of the box


@pytest.fixture(scope="module")
def periodic_green():
    return make_green(BOX, tol=1e-6)


@pytest.fixture(scope="module")
def periodic_brute(periodic_green):
    """Return (mesh, rows, reference rows) with J^E by the direct Ewald sum at every quadrature point."""
    m = periodic_sphere(5, BOX, CENTER, 1.3)  # 252 nodes; extent 2.6 > L/2
    rows = list(range(0, m.n_nodes, 31))
    return m, rows, brute_rows(m, periodic_green.direct, rows, BOX)


# measured (tol 1e-6), quadrature / edges: entries 2.2e-8 / 8.6e-6, A f 3.9e-7 / 1.1e-6
@pytest.mark.parametrize("mode, entry_tol", [("quadrature", 1e-7), ("edges", 2e-5)])
def test_periodic_quadrature_modes_equal_brute_force(periodic_green, periodic_brute, mode, entry_tol):
    # R at the quadrature points: the S + R split with per-element images must reproduce J^E
    # evaluated by the direct Ewald sum at every quadrature point, to the table tolerance.
    # "edges" integrates R on far elements by the degree-2 edge-midpoint rule whatever the far
    # degree: single entries carry that rule's error, but applied to a smooth traction (what
    # the solution sees) it is at the Ewald tolerance like "quadrature"
    m, rows, ref = periodic_brute
    A = kernels.assemble(m, periodic_green, OVERKILL, remainder=mode)
    A = A.reshape(m.n_nodes, 3, -1)[rows].reshape(ref.shape)
    err = np.abs(A - ref).max() / np.abs(ref).max()
    f = np.column_stack([1.5 + np.sin(m.verts[:, :, 1].mean() + m.nodes[:, 1]), m.nodes[:, 2] - 2,
                         np.cos(m.nodes[:, 0])]).ravel()
    ferr = np.sqrt(np.mean(((A - ref) @ f) ** 2) / np.mean((ref @ f) ** 2))
    print(f"periodic {mode}-mode vs brute force: max rel entry error {err:.2e}, rms A f {ferr:.2e}")
    assert err < entry_tol
    assert ferr < 2e-6


@pytest.mark.parametrize("order", [6, 8, 0])
def test_periodic_rows_with_high_order_or_direct_remainder_equal_brute_force(periodic_brute, order):
    """The compiled assembly reads 6-, 8-point tables and the direct sum (order 0) like the tricubic: brute force to 1e-7."""
    from pbem.bem.ewald import choose_ewald
    from pbem.bem.greens import Periodic, RemainderTable

    m, rows, ref = periodic_brute
    p = choose_ewald(BOX, 1e-6)
    green = Periodic(p, RemainderTable(p, 1e-6, order=order))
    assert green.describe()["table"]["order"] == order
    A = np.vstack([kernels.assemble_rows(m, green, OVERKILL, i, i + 1, remainder="quadrature")
                   for i in rows])
    err = np.abs(A - ref).max() / np.abs(ref).max()
    print(f"order {order}, quadrature rows vs brute force: max rel entry error {err:.2e}")
    assert err < 1e-7


def test_periodic_edges_mode_is_lattice_invariant(periodic_green):
    # elements moved by random lattice vectors: edges are shared across seams (nonzero midpoint
    # offsets) and the midpoint images differ from the elements'; J^E is periodic, so the
    # operator must not change
    m = periodic_sphere(5, BOX, CENTER, 1.3)
    sh = np.random.default_rng(3).integers(-1, 2, size=(m.n_elements, 3)) * BOX
    ms = SurfaceMesh(m.nodes, m.tris, m.verts + sh[:, None, :], m.body, m.body_names, m.body_closed)
    mids, eids, moff = kernels._edge_arrays(ms, BOX, kernels._mesh_arrays(ms, BOX)[6], True)
    assert len(mids) == 3 * m.n_elements // 2 and np.abs(moff).max() > 0
    assert np.bincount(eids.ravel()).min() == 2  # a closed surface: every edge has two owners
    A0 = kernels.assemble(m, periodic_green, QuadratureParams(), remainder="edges")
    A1 = kernels.assemble(ms, periodic_green, QuadratureParams(), remainder="edges")
    assert np.abs(A1 - A0).max() < 1e-12 * np.abs(A0).max()


@pytest.mark.slow
def test_periodic_nodes_mode_converges_to_brute_force(periodic_green):
    # node-pair R (P1 interpolated, with image-shift corrections): O(h^2) off the exact operator
    errs, hs, ncorr = [], [], []
    for freq in (4, 8):
        m = periodic_sphere(freq, BOX, CENTER, 1.3)
        rows = list(range(0, m.n_nodes, 41))
        ref = brute_rows(m, periodic_green.direct, rows, BOX)
        A, nc = kernels.assemble_rows(m, periodic_green, QuadratureParams(), 0, m.n_nodes,
                                      remainder="nodes", return_corrections=True)
        A = A.reshape(m.n_nodes, 3, -1)[rows].reshape(ref.shape)
        f = np.tile(1.5 * EX, m.n_nodes)
        errs.append(np.sqrt(np.mean(((A - ref) @ f) ** 2) / np.mean((ref @ f) ** 2)))  # rms
        hs.append(mean_h(m))
        ncorr.append(nc)
    rate = np.log(errs[0] / errs[1]) / np.log(hs[0] / hs[1])
    print(f"periodic nodes-mode rel row-sum errors {errs}, corrected pairs {ncorr}, rate {rate:.2f}")
    assert min(ncorr) > 0  # the geometry does exercise the straddling-image correction
    # measured ~0.7 (h/L)^2: the P1 interpolation error of R, same order as the discretisation
    assert errs[1] < 0.75 * (hs[1] / BOX.min()) ** 2 * 4
    assert rate > 1.7


def test_periodic_shift_correction_is_needed_and_exact(periodic_green):
    # a body wider than L/2: without the correction, entries are off by O(h^2 / L^2 * ...)
    m = periodic_sphere(8, BOX, CENTER, 1.6)
    q = QuadratureParams()
    A_q = kernels.assemble(m, periodic_green, q, remainder="quadrature")
    A_n = kernels.assemble(m, periodic_green, q, remainder="nodes")
    # node pairs without correction, from the cores
    periodic, box, vals, h = kernels._green_arrays(periodic_green)
    arr = kernels._mesh_arrays(m, box)
    A_0 = np.zeros_like(A_n)
    kernels._single_layer_rows(*arr, True, 0, box, vals, h, *kernels._edge_arrays(m, box, arr[6], False),
                               *kernels.operator_rules(q),
                               q.near_ratio ** 2, q.mid_ratio ** 2, 0, m.n_nodes, A_0,
                               np.zeros(m.n_nodes, np.int64))
    M = m.mass_matrix().tocsr()
    M.sort_indices()
    kernels._remainder_rows(arr[0], box, vals, h, M.indptr.astype(np.int64),
                            M.indices.astype(np.int64), M.data, 0, m.n_nodes, A_0)
    with_c, without_c = np.abs(A_n - A_q).max(), np.abs(A_0 - A_q).max()
    print(f"max entry error vs quadrature mode: with correction {with_c:.2e}, without {without_c:.2e}")
    assert with_c < without_c / 20


def test_periodic_velocity_matches_operator_rows(periodic_green):
    m = periodic_sphere(5, BOX, CENTER, 1.3)
    f = np.column_stack([1.5 + np.sin(m.verts[:, 0].mean() + 0 * m.nodes[:, 0]), m.nodes[:, 2] - 2, 0 * m.nodes[:, 0]])
    for mode in ("nodes", "quadrature", "edges"):
        A = kernels.assemble(m, periodic_green, QuadratureParams(), remainder=mode)
        u = kernels.velocity(m.nodes, m, f, periodic_green, QuadratureParams(), remainder=mode)
        assert np.abs(u + (A @ f.ravel()).reshape(-1, 3)).max() < 1e-5 * np.abs(u).max(), mode
    # lattice periodicity of the velocity: shifting the evaluation point by a lattice vector
    x = np.array([[0.5, 1.0, 1.5], [2.0, 0.2, 3.9]])
    u0 = kernels.velocity(x, m, f, periodic_green, QuadratureParams())
    u1 = kernels.velocity(x + BOX * [1, -2, 1], m, f, periodic_green, QuadratureParams())
    assert np.abs(u0 - u1).max() < 1e-12 * np.abs(u0).max()

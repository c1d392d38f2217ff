"""Micro-macro (Appendix A.2): bond strain, cube stress, the line fit, and E and mu_s of a lattice."""

import math

import numpy as np
import pytest

from pbem.cells import model as C
from pbem.output.rheology import (CUBE, bond_strain, cell_strain, fit_line, rheology,
                                  state_stress_strain, streamer_cubes)


def test_bond_strain_of_a_known_stretch():
    """r0 = 2.5 stretched to 3: eps = 0.2 along x, 0.2 cos(theta) at an angle, either orientation."""
    th = np.radians(30.0)
    d = np.array([[3.0, 0, 0], [-3.0, 0, 0], [3 * math.cos(th), 3 * math.sin(th), 0], [0, 3.0, 0]])
    e = bond_strain(d, np.full(4, 3.0), np.full(4, 2.5))
    assert np.allclose(e, [0.2, 0.2, 0.2 * math.cos(th), 0.0], rtol=0, atol=1e-15)
    # a cell's strain is the mean over its bonds; a cell without bonds has none
    assert np.allclose(cell_strain(3, np.array([[0, 1], [0, 2]]), np.array([0.2, 0.1])),
                       [0.15, 0.2, 0.1])
    assert np.isnan(cell_strain(4, np.array([[0, 1]]), np.array([0.2]))[3])


def test_cube_stress_of_known_forces():
    """sigma = -sum F_x / A per cube (A = 2.5^2), internal pairs cancel; eps the mean over its cells."""
    pos = np.array([[10.2, 0.3, 0.3], [11.9, 2.0, 1.0], [13.0, 0.3, 0.3], [9.0, 0.3, 0.3]])
    fx = np.array([-3.0, -1.0, -2.5, -100.0])  # the last is upstream of x0 = 10: not counted
    eps = np.array([0.1, 0.3, 0.05, 9.0])
    s, e, n = streamer_cubes(pos, fx, eps, np.ones(4, bool), 10.0, (50.0, 10.0, 10.0))
    order = np.argsort(s)
    assert np.allclose(s[order], [2.5 / CUBE**2, 4.0 / CUBE**2])
    assert np.allclose(e[order], [0.05, 0.2]) and list(n[order]) == [1, 2]
    # y and z wrap into the box: a cell at y = -0.5 is in the last cube row
    s2, _, _ = streamer_cubes(np.array([[10.2, -0.5, 0.3], [10.2, 9.5, 0.3]]), np.array([-1.0, -1.0]),
                              np.zeros(2), np.ones(2, bool), 10.0, (50.0, 10.0, 10.0))
    assert len(s2) == 1 and s2[0] == pytest.approx(2.0 / CUBE**2)


def test_fit_line_recovers_a_known_slope():
    rng = np.random.default_rng(3)
    x = np.linspace(0, 1, 40)
    y = 54.0 * x + 0.7 + rng.normal(0, 0.5, 40)
    f = fit_line(x, y)
    assert abs(f["slope"] - 54.0) < 3 * f["slope_se"] and 0 < f["slope_se"] < 2.0
    assert f["n"] == 40 and 0.99 < f["r2"] < 1.0
    g = fit_line(x, 54.0 * x + 0.7)
    assert g["slope"] == pytest.approx(54.0, rel=1e-12) and g["r2"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least 3"):
        fit_line([0.0, 1.0], [0.0, 1.0])


class Lattice:
    """A simple cubic lattice of spacing s = CUBE: a wall layer at x0 - s/2 and N layers of 3 x 3
    cells (periodic in y and z, box 3s), each cell at a cube's centre, bonded to its 6 neighbours.
    Each cell carries a load f along x; in balance the x bond into layer l (l = 1..N from the
    wall) carries the load of its chain downstream, T_l = f (N - l + 1); the transverse bonds none."""

    s, N, n = CUBE, 4, 3
    x0 = 20.0

    def __init__(self):
        s, n, N = self.s, self.n, self.N
        self.box = (200.0, n * s, n * s)
        ids = {}
        pos, states = [], []
        for l in range(N + 1):  # l = 0: the wall layer
            for j in range(n):
                for m in range(n):
                    ids[l, j, m] = len(pos)
                    pos.append([self.x0 + (l - 0.5) * s, (j + 0.5) * s, (m + 0.5) * s])
                    states.append(C.WALL if l == 0 else C.BONDED)
        self.base, self.states = np.array(pos), np.array(states)
        rows, kind = [], []  # kind: the layer l of an x bond into layer l, 0 for transverse
        for (l, j, m), i in ids.items():
            if l < N:
                rows.append((i, ids[l + 1, j, m]))
                kind.append(l + 1)
            if l > 0:
                rows.append((i, ids[l, (j + 1) % n, m]))
                kind.append(0)
                rows.append((i, ids[l, j, (m + 1) % n]))
                kind.append(0)
        self.rows, self.kind = np.array(rows), np.array(kind)

    def tensions(self, f):
        return np.where(self.kind > 0, f * (self.N - self.kind + 1), 0.0)

    def state(self, ext):
        """Positions with the x bond into layer l longer than s by ext[l-1] (the layers shift)."""
        p = self.base.copy()
        layer = np.rint((p[:, 0] - self.x0) / self.s + 0.5).astype(int)
        shift = np.concatenate([[0.0], np.cumsum(ext)])
        p[:, 0] += shift[layer]
        return p

    def measure(self, k, f, damper, ext_rate=None):
        """(mean sigma, mean eps) with the bond forces from the library's bond law; with the x bonds'
        extension rates ext_rate (N,) also the mean strain rate from the layers' velocities."""
        T = self.tensions(f)
        ext = np.array([f * (self.N - l + 1) / k for l in range(1, self.N + 1)])
        ext += np.array([damper[self.kind == l][0] for l in range(1, self.N + 1)])
        pos = self.state(ext)
        vel = None
        if ext_rate is not None:  # layer l moves at the sum of the rates of the x bonds below it
            layer = np.rint((self.base[:, 0] - self.x0) / self.s + 0.5).astype(int)
            vel = np.zeros_like(pos)
            vel[:, 0] = np.concatenate([[0.0], np.cumsum(ext_rate)])[layer]
        rest = np.full(len(self.rows), self.s)
        F, tens, _ = C.bond_forces(pos, self.rows, rest, damper, k, self.box)
        assert np.allclose(tens, T, atol=1e-9)
        assert np.allclose(F[self.states != C.WALL, 0], -f, atol=1e-9)  # in balance with the load
        got = state_stress_strain(pos, self.states, np.ones(len(pos), bool), self.rows, rest,
                                  F[:, 0], self.x0, self.box, velocity=vel)
        assert got[2] == self.N * self.n * self.n  # one cell per cube
        return got[:2] if vel is None else (got[0], got[1], got[3])

    def constant(self):
        """C with mean eps = C T_unit / (k s): interior cells average 2 x bonds over 6, the last layer 1 over 5."""
        N = self.N
        inner = sum(((N - l + 1) + (N - l)) / 6.0 for l in range(1, N))
        return (inner + 1.0 / 5.0) / N


@pytest.mark.parametrize("k", [10.0, 100.0, 1000.0])
def test_lattice_young_modulus(k):
    """Elastic limit (no dashpot extension): sigma = f/A, eps = C f/(k s), so E = k s / (A C), prop. to k."""
    lat = Lattice()
    loads = np.array([0.5, 1.0, 1.5, 2.0, 3.0])
    sig, eps = np.array([lat.measure(k, f, np.zeros(len(lat.rows))) for f in loads]).T
    assert np.allclose(sig, loads / CUBE**2)
    out = rheology(np.arange(len(loads), dtype=float), sig, eps, np.ones(len(loads)))
    want = k * lat.s / (CUBE**2 * lat.constant())
    assert out["E"] == pytest.approx(want, rel=1e-9)
    assert out["fit_strain"]["r2"] == pytest.approx(1.0)


@pytest.mark.parametrize("c", [100.0, 1000.0, 1e4])
def test_lattice_elongational_viscosity(c):
    """Viscous limit: a load ramping in time, f = f0 (1 + t), the dashpots creep at T/c, so the
    strain rate is C f/(c s) plus a constant (the elastic part's rate), and mu_s = c s / (A C)."""
    lat, k, f0 = Lattice(), 1e6, 1.0
    t = np.linspace(0.0, 4.0, 9)
    sig, eps = [], []
    unit = np.where(lat.kind > 0, lat.N - lat.kind + 1, 0.0)  # T / f per bond
    for tt in t:
        f = f0 * (1.0 + tt)
        damper = unit * f0 * (tt + 0.5 * tt * tt) / c  # int_0^t T/c dt
        s_, e_ = lat.measure(k, f, damper)
        sig.append(s_)
        eps.append(e_)
    out = rheology(t, np.array(sig), np.array(eps), np.ones(len(t)))
    want = c * lat.s / (CUBE**2 * lat.constant())
    assert out["mu_s"] == pytest.approx(want, rel=1e-6)
    assert out["relaxation_time"] == pytest.approx(out["mu_s"] / out["E"])


@pytest.mark.parametrize("c", [100.0, 1000.0, 1e4])
def test_lattice_elongational_viscosity_from_velocities(c):
    """The same load ramp with the strain rate from the cells' velocities (bond_strain_rate, as
    the series' strain_rate): the layers move at the summed extension rates of the x bonds
    below them, f (N - l + 1) (1/c) plus the elastic f0 (N - l + 1) / k; mu_s = c s / (A C)."""
    lat, k, f0 = Lattice(), 1e6, 1.0
    t = np.linspace(0.0, 4.0, 9)
    unit = np.where(lat.kind > 0, lat.N - lat.kind + 1, 0.0)
    u_l = np.array([lat.N - l + 1 for l in range(1, lat.N + 1)], float)
    rows = []
    for tt in t:
        f = f0 * (1.0 + tt)
        damper = unit * f0 * (tt + 0.5 * tt * tt) / c
        rows.append(lat.measure(k, f, damper, ext_rate=u_l * (f / c + f0 / k)))
    sig, eps, rate = np.array(rows).T
    # each x bond's rate is its extension rate over r0 = s; transverse bonds have none
    cells_rate = [(u_l[l - 1] * (f0 * (1 + t[-1]) / c + f0 / k)) / lat.s for l in range(1, lat.N + 1)]
    assert rate[-1] > 0 and rate[-1] < max(cells_rate)
    out = rheology(t, sig, eps, np.ones(len(t)), rate=rate)
    want = c * lat.s / (CUBE**2 * lat.constant())
    assert out["mu_s"] == pytest.approx(want, rel=1e-6)
    assert "velocities" in out["readings"]["strain_rate"]


def test_bond_strain_rate_is_the_derivative_of_bond_strain():
    """d eps^j/dt of random bonds (any orientation, stretched or compressed) against a central
    difference of bond_strain along the relative velocity (error O(h^2) ~ 1e-10)."""
    from pbem.output.rheology import bond_strain_rate

    rng = np.random.default_rng(3)
    d = rng.normal(size=(50, 3)) * 3.0
    dv = rng.normal(size=(50, 3))
    rest = rng.uniform(2.0, 4.0, 50)

    def eps(x):
        return bond_strain(x, np.linalg.norm(x, axis=1), rest)

    h = 1e-5
    fd = (eps(d + h * dv) - eps(d - h * dv)) / (2 * h)
    got = bond_strain_rate(d, np.linalg.norm(d, axis=1), rest, dv)
    assert np.allclose(got, fd, rtol=1e-7, atol=1e-9)


def test_rheology_needs_three_rows():
    with pytest.raises(ValueError, match="2 output row"):  # a row without streamer cubes
        rheology([0.0, 1.0, 2.0], [1.0, 0.0, 2.0], [0.1, 0.0, 0.3], [2, 0, 1])
    with pytest.raises(ValueError, match="in the window"):
        rheology([0.0, 1.0, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0], [0.1, 0.2, 0.3, 0.4], [1, 1, 1, 1],
                 window=(2.5, 9.0))


def test_run_records_stress_and_strain(tmp_path):
    """A cell run's /series holds the mean stress and strain of its streamer cubes, equal to the
    snapshot's (cells and bonds with their rest lengths), and summary.json its E* and mu_s*:
    one cell held by a bond to a wall cell in uniform flow, its cube's sigma = -F_x / A."""
    import json
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_dynamics import bond_scene

    from pbem.output.rheology import snapshot_stress_strain
    from pbem.output.runfile import read_series, read_snapshot, snapshot_times
    from pbem.sim.run import run_dynamic

    sc = bond_scene(k=10.0, c=20.0, r0=2.5, dt=0.05, t_end=3.0, every=0.25)
    run_dynamic(sc, tmp_path, progress=lambda m: None)
    ser = read_series(tmp_path / "run.h5")
    ks, ts = snapshot_times(tmp_path / "run.h5")
    assert np.allclose(ser["t"], ts) and (ser["streamer_cubes"] == 1).all()
    for k, s_, e_ in zip(ks, ser["stress"], ser["strain"]):
        snap = read_snapshot(tmp_path / "run.h5", int(k))
        assert "rest" in snap.extra_bonds and "dashpot" in snap.extra_bonds
        fx = snap.extra_cells["force"][snap.states != C.WALL, 0]
        assert s_ == pytest.approx(-fx[0] / CUBE**2, rel=1e-12)
        s2, e2, n2, stored = snapshot_stress_strain(snap, sc.adhesion.k, 0.0, sc.box)
        assert stored and n2 == 1 and s2 == pytest.approx(s_) and e2 == pytest.approx(e_)
        L, r = snap.extra_bonds["rest"][0], snap.extra_bonds["length"][0]
        assert e_ == pytest.approx((r - L) / L, rel=1e-9)  # along x: the whole stretch
    rh = json.loads((tmp_path / "summary.json").read_text())["rheology"]
    # over output.average_from to t_end, as the streamer's means
    assert rh["points"] == int((ts >= sc.output.average_from - 1e-9).sum()) and rh["points"] >= 3
    # the bond loads while the cell slows down: sigma rises with eps (E > 0) while the strain
    # rate falls (mu_s < 0 over this transient: not the viscous limit, see the lattice tests)
    assert rh["E"] > 0 and math.isfinite(rh["mu_s"]) and "readings" in rh and "data" not in rh
    # the strain rate: the cell's mean velocity over the step before the row, over r0 (the bond
    # lies along x and the wall cell is fixed), as the snapshot's velocity field has it
    for k, rate in zip(ks, ser["strain_rate"]):
        snap = read_snapshot(tmp_path / "run.h5", int(k))
        v = snap.extra_cells["velocity"][snap.states != C.WALL, 0][0]
        assert rate == pytest.approx(v / snap.extra_bonds["rest"][0], rel=1e-9, abs=1e-15)


"""Micro-macro (Appendix A.2): bond and spring strains, dashpot rates, cube stress, the line fit,
and E and mu_s of a lattice and of a run."""

import math

import numpy as np
import pytest

from pbem.cells import model as C
from pbem.output.rheology import (CUBE, bond_strain, cell_strain, dashpot_strain_rate, fit_line,
                                  fit_origin, serial_factor,
                                  rheology, snapshot_rheology, spring_strain, state_rheology,
                                  streamer_cubes)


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
    s, e, n = streamer_cubes(pos, fx, {"strain": eps}, np.ones(4, bool), 10.0, (50.0, 10.0, 10.0))
    order = np.argsort(s)
    assert np.allclose(s[order], [2.5 / CUBE**2, 4.0 / CUBE**2])
    assert np.allclose(e["strain"][order], [0.05, 0.2]) and list(n[order]) == [1, 2]
    # y and z wrap into the box: a cell at y = -0.5 is in the last cube row
    s2, _, _ = streamer_cubes(np.array([[10.2, -0.5, 0.3], [10.2, 9.5, 0.3]]), np.array([-1.0, -1.0]),
                              {"strain": np.zeros(2)}, np.ones(2, bool), 10.0, (50.0, 10.0, 10.0))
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


def test_fit_origin_recovers_a_known_slope():
    """sigma = E eps through the origin on a narrow strain range: the origin fit finds E within its
    standard error where a line with an intercept, free to tilt, is far off (docs/rheology.md)."""
    rng = np.random.default_rng(5)
    x = rng.uniform(0.40, 0.48, 200)          # a window's mean spring strains: 8 % wide
    y = 54.0 * x * (1 + rng.normal(0, 0.05, 200))
    f = fit_origin(x, y)
    assert abs(f["slope"] - 54.0) < 3 * f["slope_se"] and f["slope_se"] < 0.5
    assert f["intercept"] == 0.0 and f["n"] == 200
    line = fit_line(x, y)
    assert line["slope_se"] > 10 * f["slope_se"]  # the intercept's freedom costs the slope
    g = fit_origin(x, 54.0 * x)
    assert g["slope"] == pytest.approx(54.0, rel=1e-12) and g["r2"] == pytest.approx(1.0)
    # by hand: slope = sum xy / sum xx
    assert fit_origin([1.0, 2.0, 3.0], [1.0, 2.0, 4.0])["slope"] == pytest.approx(17.0 / 14.0)
    with pytest.raises(ValueError, match="at least 3"):
        fit_origin([1.0, 2.0], [1.0, 2.0])
    r = rheology(np.arange(5.0), 54.0 * x[:5], x[:5], np.ones(5), rate=x[:5] / 10, fit="line")
    assert r["fit"] == "line" and r["other_fit"]["fit"] == "origin"
    assert r["other_fit"]["E"] == pytest.approx(54.0, rel=1e-12)


def test_serial_factor_of_correlated_rows():
    """AR(1) residuals e_i = rho e_(i-1) + w_i: the lag-1 estimate recovers rho and the slope's
    standard error grows by sqrt((1 + rho)/(1 - rho)); over 400 replicas the slopes' own s.d.
    matches the corrected se (within 15 %), where the independent rows' se is 3x too small."""
    rng = np.random.default_rng(11)
    n, rho = 600, 0.8
    x = rng.uniform(0.40, 0.48, n)
    slopes, se, se_iid, lag = [], [], [], []
    for _ in range(400):
        w = rng.normal(0, 1.0, n)
        e = np.empty(n)
        e[0] = w[0] / np.sqrt(1 - rho**2)
        for i in range(1, n):
            e[i] = rho * e[i - 1] + w[i]
        f = fit_origin(x, 54.0 * x + e)
        slopes.append(f["slope"]), se.append(f["slope_se"]), se_iid.append(f["slope_se_iid"])
        lag.append(f["lag1"])
    assert np.mean(lag) == pytest.approx(rho, abs=0.03)
    sd = np.std(slopes, ddof=1)
    assert np.mean(se) == pytest.approx(sd, rel=0.15)
    assert np.mean(se_iid) < sd / 2.5
    r, g = serial_factor(rng.normal(0, 1, 5000))  # white noise: no correction
    assert r < 0.05 and g < 1.06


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

    def measure(self, k, f, damper, ext_rate=None, c=1.0):
        """The state's rheology columns (state_rheology) with the bond forces from the library's bond
        law; with the x bonds' extension rates ext_rate (N,) also the velocity strain rate."""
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
        got = state_rheology(pos, self.states, np.ones(len(pos), bool), self.rows, rest, tens,
                             F[:, 0], k, c, self.x0, self.box, velocity=vel)
        assert got["streamer_cubes"] == self.N * self.n * self.n  # one cell per cube
        return got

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
    got = [lat.measure(k, f, np.zeros(len(lat.rows))) for f in loads]
    sig, eps = np.array([(g["stress"], g["strain"]) for g in got]).T
    assert np.allclose(sig, loads / CUBE**2)
    # without dashpot extension the bond's strain is the spring's
    assert np.allclose([g["strain_spring"] for g in got], eps, rtol=1e-12, atol=0)
    out = rheology(np.arange(len(loads), dtype=float), sig, eps, np.ones(len(loads)),
                   strain_reading="bond")
    want = k * lat.s / (CUBE**2 * lat.constant())
    assert out["E"] == pytest.approx(want, rel=1e-9)
    assert out["fit_strain"]["r2"] == pytest.approx(1.0)


@pytest.mark.parametrize("c", [100.0, 1000.0, 1e4])
def test_lattice_elongational_viscosity(c):
    """The bond reading's viscous limit: a load ramping in time, f = f0 (1 + t), the dashpots creep
    at T/c, so the whole bond's strain rate between rows is C f/(c s) plus a constant (the elastic
    part's rate), and mu_s = c s / (A C) when k is large."""
    lat, k, f0 = Lattice(), 1e6, 1.0
    t = np.linspace(0.0, 4.0, 9)
    sig, eps = [], []
    unit = np.where(lat.kind > 0, lat.N - lat.kind + 1, 0.0)  # T / f per bond
    for tt in t:
        f = f0 * (1.0 + tt)
        damper = unit * f0 * (tt + 0.5 * tt * tt) / c  # int_0^t T/c dt
        g = lat.measure(k, f, damper)
        sig.append(g["stress"])
        eps.append(g["strain"])
    # the elastic part's constant rate is an offset: the line with an intercept is exact here
    out = rheology(t, np.array(sig), np.array(eps), np.ones(len(t)), strain_reading="bond",
                   rate_reading="velocity", fit="line")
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
        g = lat.measure(k, f, damper, ext_rate=u_l * (f / c + f0 / k))
        rows.append((g["stress"], g["strain"], g["strain_rate"]))
    sig, eps, rate = np.array(rows).T
    # each x bond's rate is its extension rate over r0 = s; transverse bonds have none
    cells_rate = [(u_l[l - 1] * (f0 * (1 + t[-1]) / c + f0 / k)) / lat.s for l in range(1, lat.N + 1)]
    assert rate[-1] > 0 and rate[-1] < max(cells_rate)
    out = rheology(t, sig, eps, np.ones(len(t)), rate=rate, strain_reading="bond",
                   rate_reading="velocity", fit="line")  # the elastic rate's offset, as above
    want = c * lat.s / (CUBE**2 * lat.constant())
    assert out["mu_s"] == pytest.approx(want, rel=1e-6)
    assert out["readings"]["strain_rate"].startswith("velocity: ")
    assert "velocities" in out["readings"]["strain_rate"]


@pytest.mark.parametrize("c", [10.0, 1000.0])
@pytest.mark.parametrize("k", [10.0, 100.0, 1000.0])
def test_lattice_maxwell_readings(k, c):
    """A finite spring and a finite dashpot at once: the load f = f0 (1 + t + t^2/4) with each
    x bond's dashpot extended by its history, int_0^t T/c. The spring's extension is T/k whatever
    the dashpot did, so the spring reading's mean strain is C f/(k s) at every row and
    E = k s/(A C) at any c; the dashpot's rate is T/c, so mu_s = c s/(A C) at any k."""
    lat, f0 = Lattice(), 1.0
    t = np.linspace(0.0, 4.0, 9)
    unit = np.where(lat.kind > 0, lat.N - lat.kind + 1, 0.0)  # T / f per bond
    got = []
    for tt in t:
        f = f0 * (1.0 + tt + 0.25 * tt * tt)
        damper = unit * f0 * (tt + 0.5 * tt * tt + tt**3 / 12.0) / c  # int_0^t T/c dt
        got.append(lat.measure(k, f, damper, c=c))
    col = {n: np.array([g[n] for g in got]) for n in got[0]}
    f = f0 * (1.0 + t + 0.25 * t * t)
    C_ = lat.constant()
    assert np.allclose(col["stress"], f / CUBE**2, rtol=1e-12, atol=0)
    assert np.allclose(col["strain_spring"], C_ * f / (k * lat.s), rtol=1e-9, atol=0)
    assert np.allclose(col["strain_rate_dashpot"], C_ * f / (c * lat.s), rtol=1e-9, atol=0)
    out = rheology(t, col["stress"], col["strain_spring"], col["streamer_cubes"],
                   rate=col["strain_rate_dashpot"])  # the defaults: spring, dashpot
    assert out["strain_reading"] == "spring" and out["rate_reading"] == "dashpot"
    assert out["E"] == pytest.approx(k * lat.s / (CUBE**2 * C_), rel=1e-6)
    assert out["mu_s"] == pytest.approx(c * lat.s / (CUBE**2 * C_), rel=1e-6)
    assert out["fit_strain"]["r2"] == pytest.approx(1.0)
    assert out["fit_strain_rate"]["r2"] == pytest.approx(1.0)
    assert out["readings"]["strain"].startswith("spring: ") and "spring elements" in out["readings"]["strain"]
    assert out["readings"]["strain_rate"].startswith("dashpot: ")
    # per bond the dashpot's rate is k/c times the spring's strain: mu_s / E = c / k identically
    assert out["relaxation_time"] == pytest.approx(c / k, rel=1e-12)
    # the whole bond's strain carries the dashpots' creep, which grows with the load: a smaller slope
    bond = rheology(t, col["stress"], col["strain"], col["streamer_cubes"],
                    rate=col["strain_rate_dashpot"], strain_reading="bond")
    assert bond["E"] < out["E"] and bond["readings"]["strain"].startswith("bond: ")


def one_bond(theta=np.radians(30.0)):
    """r0 = 2.5, dashpot extension 0.3, length 3.2 at theta to x (both orientations), k = 50:
    the spring's extension is 3.2 - 2.5 - 0.3 = 0.4, T = 20."""
    d = 3.2 * np.array([[math.cos(theta), math.sin(theta), 0.0], [-math.cos(theta), -math.sin(theta), 0.0]])
    return d, np.full(2, 3.2), np.full(2, 2.5), np.full(2, 0.3), 50.0


def test_spring_strain_and_dashpot_rate_of_one_bond():
    """By hand: eps_s = 0.4/2.5 cos(30) = 0.16 cos(30); at c = 200 the dashpot's rate is
    T/c/r0 cos(30) = 0.1/2.5 cos(30) = 0.04 cos(30); the whole bond's strain 0.7/2.5 cos(30)."""
    d, r, rest, damper, k = one_bond()
    cs = math.cos(math.radians(30.0))
    f = C.tension(r, rest, damper, k)  # the library's bond law
    assert np.allclose(f, 20.0, rtol=1e-14)
    assert np.allclose(spring_strain(d, r, rest, f, k), 0.16 * cs, rtol=1e-14, atol=0)
    assert np.allclose(dashpot_strain_rate(d, r, rest, f, 200.0), 0.04 * cs, rtol=1e-14, atol=0)
    assert np.allclose(bond_strain(d, r, rest), 0.28 * cs, rtol=1e-14, atol=0)
    # the spring's strain is (|r| - dashpot - r0)/r0 |r_hat . e_x|
    assert np.allclose(spring_strain(d, r, rest, f, k), (r - damper - rest) / rest * cs, rtol=1e-14)


def test_snapshot_of_one_bond_and_the_older_files():
    """A wall cell and a cell on that bond (along x, theta = 0) in a Snapshot: sigma = -F_x/A = T/A,
    eps_s = 0.16, the dashpot's rate 0.04 at c = 200. A snapshot without rest and dashpot (older
    files) has only r0 + dX2 = length - T/k = 2.8: eps_s = 0.4/2.8, and says so."""
    from pbem.output.runfile import Snapshot

    d, r, rest, damper, k = one_bond(0.0)
    pos = np.array([[0.0, 1.0, 1.0], [3.2, 1.0, 1.0]])
    rows = np.array([[0, 1]])
    F, f, _ = C.bond_forces(pos, rows, rest[:1], damper[:1], k, (50.0, 10.0, 10.0))
    cells = {"force": F, "connected": np.array([1, 1], np.int8)}
    bonds = {"tension": f, "length": r[:1], "rest": rest[:1], "dashpot": damper[:1]}

    def snap(eb):
        return Snapshot(k=0, t=1.0, ids=np.array([0, 1]), positions=pos,
                        states=np.array([C.WALL, C.BONDED]), bonds=rows, bond_index=rows,
                        extra_cells=cells, extra_bonds=eb)

    got, stored = snapshot_rheology(snap(bonds), k, 200.0, 0.0, (50.0, 10.0, 10.0))
    assert stored and got["streamer_cubes"] == 1 and "strain_rate" not in got  # no velocities
    assert got["stress"] == pytest.approx(20.0 / CUBE**2, rel=1e-13)
    assert got["strain_spring"] == pytest.approx(0.16, rel=1e-13)
    assert got["strain_rate_dashpot"] == pytest.approx(0.04, rel=1e-13)
    assert got["strain"] == pytest.approx(0.28, rel=1e-13)
    old, stored = snapshot_rheology(snap({"tension": f, "length": r[:1]}), k, 200.0, 0.0,
                                    (50.0, 10.0, 10.0))
    assert not stored and old["strain_spring"] == pytest.approx(0.4 / 2.8, rel=1e-13)
    assert old["strain"] == pytest.approx(old["strain_spring"], rel=1e-13)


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
    """A cell run's /series holds the streamer cubes' mean stress, both strains and both rates,
    equal to the snapshot's (cells and bonds with their rest lengths and dashpots), and
    summary.json its E* and mu_s*: one cell held by a bond to a wall cell in uniform flow, its
    cube's sigma = -F_x / A = T / A. With the default readings the Maxwell element gives them
    exactly, through the whole transient: eps_s = T/(k r0) and the dashpot's rate T/(c r0), so
    E = k r0 / A and mu_s = c r0 / A."""
    import json
    import shutil
    import sys
    from pathlib import Path

    import h5py

    sys.path.insert(0, str(Path(__file__).parent))
    from test_dynamics import bond_scene

    from pbem.commands import rheology_of
    from pbem.errors import InputError
    from pbem.output.runfile import read_series, read_snapshot, snapshot_times
    from pbem.sim.run import run_dynamic

    k_, c_ = 10.0, 20.0
    sc = bond_scene(k=k_, c=c_, r0=2.5, dt=0.05, t_end=3.0, every=0.25)
    run_dynamic(sc, tmp_path, progress=lambda m: None)
    h5 = tmp_path / "run.h5"
    ser = read_series(h5)
    ks, ts = snapshot_times(h5)
    assert np.allclose(ser["t"], ts) and (ser["streamer_cubes"] == 1).all()
    for i, k in enumerate(ks):
        snap = read_snapshot(h5, int(k))
        assert "rest" in snap.extra_bonds and "dashpot" in snap.extra_bonds
        fx = snap.extra_cells["force"][snap.states != C.WALL, 0]
        assert ser["stress"][i] == pytest.approx(-fx[0] / CUBE**2, rel=1e-12)
        got, stored = snapshot_rheology(snap, k_, c_, 0.0, sc.box)
        assert stored and got["streamer_cubes"] == 1
        for col in ("stress", "strain", "strain_spring", "strain_rate", "strain_rate_dashpot"):
            assert got[col] == pytest.approx(ser[col][i], rel=1e-9, abs=1e-15), col
        eb = snap.extra_bonds
        L, r, x2, T = eb["rest"][0], eb["length"][0], eb["dashpot"][0], eb["tension"][0]
        assert ser["strain"][i] == pytest.approx((r - L) / L, rel=1e-9)  # along x: the whole stretch
        assert ser["strain_spring"][i] == pytest.approx((r - x2 - L) / L, rel=1e-9)
        assert ser["strain_rate_dashpot"][i] == pytest.approx(T / c_ / L, rel=1e-9)
        # the velocity rate: the cell's mean velocity over the step before the row, over r0 (the
        # bond lies along x and the wall cell is fixed), as the snapshot's velocity field has it
        v = snap.extra_cells["velocity"][snap.states != C.WALL, 0][0]
        assert ser["strain_rate"][i] == pytest.approx(v / L, rel=1e-9, abs=1e-15)
    L = float(read_snapshot(h5, int(ks[-1])).extra_bonds["rest"][0])
    rh = json.loads((tmp_path / "summary.json").read_text())["rheology"]
    # over output.average_from to t_end, as the streamer's means
    assert rh["points"] == int((ts >= sc.output.average_from - 1e-9).sum()) and rh["points"] >= 3
    assert rh["strain_reading"] == "spring" and rh["rate_reading"] == "dashpot"
    assert rh["E"] == pytest.approx(k_ * L / CUBE**2, rel=1e-9)
    assert rh["mu_s"] == pytest.approx(c_ * L / CUBE**2, rel=1e-9)
    assert rh["relaxation_time"] == pytest.approx(c_ / k_, rel=1e-9)
    assert "readings" in rh and "data" not in rh
    # the whole bond's reading: sigma rises with eps (E > 0) while the velocity rate falls
    # (mu_s < 0 over this transient: not the viscous limit, see the lattice tests)
    bond = rheology(ser["t"], ser["stress"], ser["strain"], ser["streamer_cubes"],
                    (sc.output.average_from, sc.time.t_end), ser["strain_rate"], "bond", "velocity")
    assert bond["E"] > 0 and math.isfinite(bond["mu_s"])

    # pbem rheology: the series' columns, and the same from the snapshots of a file without them
    d2 = tmp_path / "old"
    d2.mkdir()
    shutil.copy(h5, d2 / "run.h5")
    with h5py.File(d2 / "run.h5", "a") as f:
        for col in ("strain_spring", "strain_rate_dashpot"):
            del f["series"][col]
    for strain, rate in (("spring", "dashpot"), ("bond", "velocity"), ("spring", "velocity"),
                         ("bond", "dashpot")):
        a = rheology_of(h5, None, strain, rate)
        b = rheology_of(d2 / "run.h5", None, strain, rate)
        assert a["source"].startswith("the series' columns")
        assert b["source"].startswith(f"{len(ks)} snapshots") == ((strain, rate) != ("bond", "velocity"))
        assert (a["strain_reading"], a["rate_reading"]) == (strain, rate) and not a["rate_from_rows"]
        for key in ("E", "mu_s"):
            assert b[key] == pytest.approx(a[key], rel=1e-9), (strain, rate, key)
    with pytest.raises(InputError) as e:
        rheology_of(h5, None, min_cubes=9)
    assert e.value.key == "--min-cubes" and "at least 9 streamer cubes" in e.value.message

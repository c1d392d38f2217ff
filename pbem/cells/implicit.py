"""A linearly implicit time step of the cells: ROS2, stiff bonds implicit, the flow explicit.

time.scheme = "ros2". The right-hand side is the whole of eqs 2.8-2.12, y = (X, x2):

    dX/dt = u(X) + F/(6 pi a),   dx2/dt = f/c,

with u the flow of the walls and the other cells (cells.flow.CoupledFlow and the RPY pair
correction; explicit, two evaluations per step as in Heun). ROS2 (Verwer, Spee, Blom and
Hundsdorfer 1999, gamma = 1 + 1/sqrt 2) with W = I - gamma h J:

    W k1 = h f(y0),   W k2 = h f(y0 + k1) - 2 k1,   y1 = y0 + (3 k1 + k2) / 2.

It is second order for any W, and J here is the local part only: the bond springs and
dashpots with the cell's mobility g/(6 pi a) (g: the cluster gain, Integrator.cluster_gain).
In the stiff limit a mode with mobility M is damped when M < 4 gamma g/(6 pi a) = 6.8 g/(6 pi a)
(with g = 1: any cluster whose collective mobility is under 6.8 times a cell's own), and with
J exact (M = g/(6 pi a)) it is L-stable: bonds of any stiffness relax within one step instead of
setting its size. The dashpots are eliminated exactly from the linear system (a bond's axial
stiffness k becomes k/(1 + gamma h k/c)), so W's solve is over the mobile bonded cells alone:
(G^-1 + gamma h K) kx = G^-1 r, K the bond network's stiffness (3x3 blocks: k_eff e e^T along
the bond, max(f, 0)/r across it; symmetric positive semi-definite), solved matrix-free by
block-Jacobi conjugate gradients (cg_solve; ~40 iterations on the run of record's t* = 1600
state, where a sparse LU's factor alone cost 6 times the two solves in a one-off check).
The error indicator is |y1 - (y0 + k1)| (ROS2 against its linearly implicit Euler stage,
O(h^2)), in a as for rk2, and drives the same sub-steps (Integrator.advance, time.tol).

With the same W: time.scheme = "imex2" (ARS(2,2,2), Imex2Integrator) and "rosw3" (ROS34PW2,
third order, Rosw3Integrator); docs/dynamics.md says which to use where.
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager

import numba
import numpy as np
from numba import njit, prange

from pbem.cells import model as C
from pbem.cells.periodic import separation_yz
from pbem.cells.state import RunState
from pbem.cells.step import Integrator, _difference

from pbem.numba_cache import drop_stale  # noqa: E402

drop_stale(__file__, "periodic.py")  # bond_blocks compiles periodic.separation_yz

GAMMA = 1.0 + 1.0 / math.sqrt(2.0)  # ROS2's gamma: L-stable with the exact Jacobian
# ROS2 with W's mobility g/(6 pi a) damps modes of mobility below 4 gamma g/(6 pi a) in the
# stiff limit; the gain g (Integrator.cluster_gain) is taken at this fraction of the Gershgorin
# bound, a factor ~2 inside that limit.
ROS2_MARGIN = 2.0 / (4.0 * GAMMA)
# [cells] contact: the pairs within contact_distance + this (times a) at a step's start are
# the step's contact pairs, so a pair that closes faster than this per step is missed for it
CONTACT_MARGIN = 0.5
# W's solve runs its compiled loops on one thread below this many links (bonds + contacts):
# each CG iteration is five parallel regions, and on a loaded 2-core machine a region's
# threads wait for each other (a one-off check, not kept: the single bond at 4.2 ms per step
# on one thread, 379 ms on two while other runs shared the cores, 2026-12-18)
PARALLEL_MIN_LINKS = 4096
CG_RTOL = 1e-8  # W's solve: relative residual (1e-8 of a step's move: far below its error)
CG_MAXIT = 2000


@njit(cache=True, parallel=True)
def bond_blocks(x, s, rows, rest, k, keff, Ly, Lz, B):
    """Fill B (m, 3, 3) with each bond's stiffness block k_eff e e^T + max(f, 0)/r (I - e e^T)."""
    for b in prange(rows.shape[0]):
        dx, dy, dz = separation_yz(x, rows[b, 0], rows[b, 1], Ly, Lz)
        r = math.sqrt(dx * dx + dy * dy + dz * dz)
        r = max(r, 1e-300)
        e0, e1, e2 = dx / r, dy / r, dz / r
        ft = max(C.tension(r, rest[b], s[b], k), 0.0) / r
        e = (e0, e1, e2)
        for p in range(3):
            for q in range(3):
                B[b, p, q] = (keff - ft) * e[p] * e[q] + (ft if p == q else 0.0)


@njit(cache=True, parallel=True)
def _apply(v, d, ptr, ends, rows, B, carry, gh, out):
    """Set out (n, 3) to W' v: d_i v_i + gh sum over i's bonds of B_b (v_i - v_other) (carry rows)."""
    for i in prange(v.shape[0]):
        o0, o1, o2 = d[i] * v[i, 0], d[i] * v[i, 1], d[i] * v[i, 2]
        if carry[i]:
            for e in ends[ptr[i]:ptr[i + 1]]:
                b = e >> 1
                j = rows[b, 1] if (e & 1) == 0 else rows[b, 0]
                w0, w1, w2 = v[i, 0], v[i, 1], v[i, 2]
                if carry[j]:
                    w0 -= v[j, 0]
                    w1 -= v[j, 1]
                    w2 -= v[j, 2]
                o0 += gh * (B[b, 0, 0] * w0 + B[b, 0, 1] * w1 + B[b, 0, 2] * w2)
                o1 += gh * (B[b, 1, 0] * w0 + B[b, 1, 1] * w1 + B[b, 1, 2] * w2)
                o2 += gh * (B[b, 2, 0] * w0 + B[b, 2, 1] * w1 + B[b, 2, 2] * w2)
        out[i, 0], out[i, 1], out[i, 2] = o0, o1, o2


@njit(cache=True, parallel=True)
def _block_jacobi(d, ptr, ends, B, carry, gh, P):
    """Fill P (n, 3, 3) with the inverses of W's diagonal blocks d_i I + gh sum_b B_b."""
    for i in prange(d.shape[0]):
        a = np.zeros((3, 3))
        for p in range(3):
            a[p, p] = d[i]
        if carry[i]:
            for e in ends[ptr[i]:ptr[i + 1]]:
                a += gh * B[e >> 1]
        P[i] = np.linalg.inv(a)


@njit(cache=True, parallel=True)
def _dot(a, b):
    """Return sum(a * b) over (n, 3) arrays."""
    s = 0.0
    for i in prange(a.shape[0]):
        s += a[i, 0] * b[i, 0] + a[i, 1] * b[i, 1] + a[i, 2] * b[i, 2]
    return s


@njit(cache=True, parallel=True)
def _precondition(P, r, z):
    """Set z (n, 3) to the block-diagonal P (n, 3, 3) times r."""
    for i in prange(r.shape[0]):
        for p in range(3):
            z[i, p] = P[i, p, 0] * r[i, 0] + P[i, p, 1] * r[i, 1] + P[i, p, 2] * r[i, 2]


@njit(cache=True)
def cg_solve(rhs, d, ptr, ends, rows, B, carry, gh, P, rtol, maxit):
    """Return (x (n, 3), iterations) solving W' x = rhs by block-Jacobi CG to |r| <= rtol |rhs|.

    W' = diag(d) + gh K (K the bond network's stiffness, blocks B (m, 3, 3) between carry
    cells) is symmetric positive definite: d > 0 and every B_b positive semi-definite.
    """
    n = rhs.shape[0]
    x = np.zeros((n, 3))
    r = rhs.copy()
    z = np.empty((n, 3))
    q = np.empty((n, 3))
    _precondition(P, r, z)
    p = z.copy()
    rz = _dot(r, z)
    stop = (rtol * rtol) * _dot(rhs, rhs)
    it = 0
    while it < maxit and _dot(r, r) > stop:
        _apply(p, d, ptr, ends, rows, B, carry, gh, q)
        alpha = rz / _dot(p, q)
        x += alpha * p
        r -= alpha * q
        _precondition(P, r, z)
        rz_new = _dot(r, z)
        p = z + (rz_new / rz) * p
        rz = rz_new
        it += 1
    return x, it


@contextmanager
def _threads_for(n_links: int):
    """Run the enclosed compiled loops on one thread when there are few links (PARALLEL_MIN_LINKS)."""
    nt = numba.get_num_threads()
    if n_links < PARALLEL_MIN_LINKS and nt > 1:
        numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(nt)


class Ros2Integrator(Integrator):
    """One time step dt of the cells by ROS2 (module docstring); sub-steps by time.tol as rk2."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        ce = self.scene.cells
        self.k_c, self.d_c = float(ce.contact), float(ce.contact_distance)
        self.contact = np.zeros((0, 2), np.int64)  # this step's contact pairs, rows (p, 2)

    def forces(self, cells, bonds, pos, damper, rows):
        """Return (net force F (n, 3): bonds and contacts, bond tension f (m,)) at a stage."""
        F, f = super().forces(cells, bonds, pos, damper, rows)
        if len(self.contact):
            t0 = time.perf_counter()
            F += C.contact_forces(pos, self.contact, self.d_c, self.k_c, self.box)
            self.timers["contact_s"] += time.perf_counter() - t0
        return F, f

    def carriers(self, cells) -> np.ndarray:
        """Return the rows whose force enters the flow: bonded cells, and free cells in contact."""
        car = cells.state == C.BONDED
        if len(self.contact):
            c = np.zeros(cells.n, bool)
            c[self.contact.reshape(-1)] = True
            car |= c & (cells.state == C.FREE)
        return np.flatnonzero(car)

    def contact_pairs(self, st: RunState) -> np.ndarray:
        """Return the step's contact pairs: rows (p, 2) within d_c + CONTACT_MARGIN a, not both wall cells."""
        if self.k_c <= 0.0:
            return np.zeros((0, 2), np.int64)
        t0 = time.perf_counter()
        p = C.candidate_pairs(st.cells.pos, self.d_c + CONTACT_MARGIN * self.radius, self.box)
        s = st.cells.state
        p = p[~((s[p[:, 0]] == C.WALL) & (s[p[:, 1]] == C.WALL))]
        self.timers["contact_s"] += time.perf_counter() - t0
        return p

    def substeps(self, st: RunState, h: float | None = None, gain=None) -> int:
        """Return 1: no bond sub-steps, the bonds are implicit."""
        return 1

    def check_stiffness(self, st: RunState) -> None:
        """Do nothing: ROS2 is stable for bonds of any stiffness."""

    def _gain(self, st: RunState) -> np.ndarray:
        """Return the cells' mobility gain g (n,) in W (cluster_gain at ROS2_MARGIN)."""
        return self.cluster_gain(st, ROS2_MARGIN)

    def _solver(self, st: RunState, rows, mob, h: float, gain: np.ndarray, ahead: np.ndarray,
                gamma: float = GAMMA):
        """Return solve(rx (n, 3), rs (m,)) -> (kx (n, 3), ks (m,)) of W k = r, W = I - gamma h J, at the step's start.

        ahead (n, 3): the positions after an explicit Euler step; a contact is in W when it
        pushes at the start or there (one that only starts within the step, explicit, would
        kick the pair apart by h k_c (d_c - r)/(6 pi a) at the second stage).
        """
        t0 = time.perf_counter()
        cells, bonds, ad = st.cells, st.bonds, self.ad
        n, m = cells.n, bonds.m
        gh = gamma * h
        a = gh * ad.k / ad.c  # the dashpot's implicit factor
        keff = ad.k / (1.0 + a)
        g = np.zeros(n)
        g[mob] = self.mobility * gain[mob]
        Ly, Lz = (float(self.box[1]), float(self.box[2])) if self.box is not None else (0.0, 0.0)
        x0 = np.ascontiguousarray(cells.pos)
        rows = np.ascontiguousarray(rows, np.int64).reshape(-1, 2)
        B = np.empty((m, 3, 3))
        if m:
            bond_blocks(x0, np.ascontiguousarray(bonds.damper), rows,
                        np.ascontiguousarray(bonds.rest), float(ad.k), float(keff), Ly, Lz, B)
            d_, r_ = C.bond_geometry(x0, rows, self.box)
            e = d_ / np.maximum(r_, 1e-300)[:, None]
        links = rows
        if len(self.contact):  # the contacts pushing at the start: k_c e e^T
            cr = np.ascontiguousarray(self.contact, np.int64)
            Bc = np.empty((len(cr), 3, 3))
            bond_blocks(x0, np.zeros(len(cr)), cr, np.full(len(cr), self.d_c), self.k_c,
                        self.k_c, Ly, Lz, Bc)
            on = ((C.bond_geometry(x0, cr, self.box)[1] < self.d_c)
                  | (C.bond_geometry(ahead, cr, self.box)[1] < self.d_c))
            links, B = np.concatenate([rows, cr[on]]), np.concatenate([B, Bc[on]])
        carry = np.zeros(n, np.bool_)  # the unknowns of W's solve: mobile cells with a link
        carry[links.reshape(-1)] = True
        carry &= g > 0
        if len(links):
            ptr, ends = C.incidence(links, n)
            d = np.where(carry, 1.0 / np.where(g > 0, g, 1.0), 1.0)
            P = np.empty((n, 3, 3))
            with _threads_for(len(links)):
                _block_jacobi(d, ptr, ends, B, carry, gh, P)
        self.timers["implicit_s"] += time.perf_counter() - t0

        def solve(rx, rs):
            if not len(links):
                return rx.copy(), rs.copy()
            t1 = time.perf_counter()
            rhs = rx * d[:, None]
            if m:
                t = ((gh * keff) * rs)[:, None] * e  # the dashpots' residual, into the positions
                for c in range(3):
                    rhs[:, c] += (np.bincount(rows[:, 1], weights=t[:, c], minlength=n)
                                  - np.bincount(rows[:, 0], weights=t[:, c], minlength=n))
            rhs = np.where(carry[:, None], rhs, 0.0)
            with _threads_for(len(links)):
                y, it = cg_solve(rhs, d, ptr, ends, links, B, carry, gh, P, CG_RTOL, CG_MAXIT)
            kx = np.where(carry[:, None], y, rx)
            ks = rs.copy()
            if m:
                delta = np.einsum("ij,ij->i", e, kx[rows[:, 1]] - kx[rows[:, 0]])
                ks = (rs + (a * delta)) / (1.0 + a)
            self.counts["cg_iterations"] += it
            self.timers["implicit_s"] += time.perf_counter() - t1
            return kx, ks

        return solve

    def _begin(self, st: RunState):
        """Return (cells, bonds, mobile rows, bond rows (m, 2), x0, dashpots s0, gain (n,)); set the step's contacts."""
        cells, bonds = st.cells, st.bonds
        mob = np.flatnonzero(cells.state != C.WALL)
        rows = cells.rows(bonds.pairs)
        gain = self._gain(st) if bonds.m else np.ones(cells.n)
        self.contact = self.contact_pairs(st)
        return cells, bonds, mob, rows, cells.pos, bonds.damper, gain

    def _try(self, st: RunState, h: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Return (positions (n, 3), dashpots (m,), error indicator, a) after a ROS2 step h; st unchanged."""
        cells, bonds, mob, rows, x0, s0, gain = self._begin(st)
        rx, rs = self._rhs(cells, bonds, x0, s0, rows, mob, h)
        solve = self._solver(st, rows, mob, h, gain, x0 + rx)
        k1x, k1s = solve(rx, rs)
        xp, sp_ = x0 + k1x, s0 + k1s  # linearly implicit Euler: the first-order stage
        self._push(xp, mob)
        rx, rs = self._rhs(cells, bonds, xp, sp_, rows, mob, h)
        k2x, k2s = solve(rx - 2.0 * k1x, rs - 2.0 * k1s)
        x1 = x0 + 1.5 * k1x + 0.5 * k2x
        s1 = s0 + 1.5 * k1s + 0.5 * k2s
        self._push(x1, mob)
        return x1, s1, self._tried(st, h, x1, xp, _difference(x1[mob], xp[mob], s1, sp_))

    def _rhs(self, cells, bonds, x, s, rows, mob, h: float):
        """Return (h dX/dt (n, 3), zero on wall cells; h dx2/dt (m,)) at a stage."""
        v, gs = self.rates(cells, bonds, x, s, rows, mob)
        rx = np.zeros_like(x)
        rx[mob] = h * v
        return rx, h * gs

    def _push(self, x: np.ndarray, mob: np.ndarray) -> None:
        """Move the mobile cells of x (in place) out of the analytic bodies (walls.push_out_rows)."""
        if not self.bodies.analytic or not len(mob):
            return
        from pbem.cells.walls import push_out_rows
        kinds, par, box = self.bodies.table[:3]
        self.counts["pushed"] += push_out_rows(x, mob.astype(np.int64), kinds, par, box,
                                               float(self.radius))


ARS_GAMMA = 1.0 - 1.0 / math.sqrt(2.0)  # ARS(2,2,2): L-stable, stiffly accurate
ARS_DELTA = 1.0 - 1.0 / (2.0 * ARS_GAMMA)


class Imex2Integrator(Ros2Integrator):
    """One time step dt by the IMEX scheme ARS(2,2,2), linearly implicit; sub-steps by time.tol as rk2.

    time.scheme = "imex2". The right-hand side f = f_I + f_E: f_I the local part that W holds
    (the bond and contact forces at the mobility g/(6 pi a), the dashpots), f_E the rest (the
    flow of the walls and the other cells, less (g - 1)/(6 pi a) F). Ascher, Ruuth and Spiteri
    (1997), gamma = 1 - 1/sqrt 2, delta = 1 - 1/(2 gamma), each implicit stage linearised once
    (W = I - gamma h J, one solve, the same W for both):

        W (Y1 - y0) = gamma h f(y0)
        W (Y2 - Y1) = y0 - Y1 + h f_I(Y1) + h (delta f_E(y0) + (1 - delta) f_E(Y1)),   y1 = Y2.

    Two flow evaluations per step as ros2. Stiffly accurate (the result is the last stage),
    but its explicit part enters at mid-step, so a stiff mode tracking a moving balance lags
    it as under ROS2 (docs/dynamics.md). Error indicator: |Y2 - (y0 + (Y1 - y0)/gamma)| (the
    first stage, linearly implicit Euler, carried to the step's end), a.
    """

    def _gain(self, st: RunState) -> np.ndarray:
        """Return the cells' mobility gain g (n,) in W: cluster_gain at the whole Gershgorin bound.

        In the stiff limit ARS(2,2,2) with W's mobility g/(6 pi a) damps a mode of mobility M
        for M/(g/(6 pi a)) in [0, 1.17] only (|R| = |(1 - r)(1 - r (1 - delta)/gamma)|, r that
        ratio), where ROS2 allows up to 6.8: g must bound the collective mobility from above.
        """
        return self.cluster_gain(st, 1.0)

    def _local_rate(self, cells, bonds, x, s, rows, mob, gain, h):
        """Return (h f_I: positions (n, 3), dashpots (m,)) at a stage."""
        F, f = self.forces(cells, bonds, x, s, rows)
        ix = np.zeros_like(x)
        ix[mob] = (h * self.mobility) * gain[mob, None] * F[mob]
        return ix, h * C.dashpot_rate(f, self.ad.c)

    def _try(self, st: RunState, h: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Return (positions (n, 3), dashpots (m,), error indicator, a) after an ARS(2,2,2) step h; st unchanged."""
        cells, bonds, mob, rows, x0, s0, gain = self._begin(st)
        g = ARS_GAMMA
        rx0, rs0 = self._rhs(cells, bonds, x0, s0, rows, mob, h)
        ix0, _ = self._local_rate(cells, bonds, x0, s0, rows, mob, gain, h)
        solve = self._solver(st, rows, mob, h, gain, x0 + rx0, gamma=g)
        k1x, k1s = solve(g * rx0, g * rs0)
        x1, s1 = x0 + k1x, s0 + k1s
        self._push(x1, mob)
        rx1, rs1 = self._rhs(cells, bonds, x1, s1, rows, mob, h)
        ix1, is1 = self._local_rate(cells, bonds, x1, s1, rows, mob, gain, h)
        d = ARS_DELTA
        bx = (x0 - x1) + ix1 + d * (rx0 - ix0) + (1.0 - d) * (rx1 - ix1)
        bs = (s0 - s1) + is1  # the dashpots are all local: f_E has none
        dx, ds = solve(bx, bs)
        x2, s2 = x1 + dx, s1 + ds
        self._push(x2, mob)
        xe, se = x0 + (x1 - x0) / g, s0 + (s1 - s0) / g
        return x2, s2, self._tried(st, h, x2, xe, _difference(x2[mob], xe[mob], s2, se))


# ROS34PW2 (Rang and Angermann 2005, BIT 45): a Rosenbrock-W method, 4 stages, order 3 with
# an embedded order 2, L-stable and stiffly accurate; the tableau (A, Gamma, b, b_embedded)
# as published, transformed below to the stage form of Hairer and Wanner (IV.7)
_RA_G = 4.3586652150845900e-01
_RA_A = np.array([[0.0, 0.0, 0.0, 0.0],
                  [8.7173304301691801e-01, 0.0, 0.0, 0.0],
                  [8.4457060015369423e-01, -1.1299064236484185e-01, 0.0, 0.0],
                  [0.0, 0.0, 1.0, 0.0]])
_RA_GAMMA = np.array([[_RA_G, 0.0, 0.0, 0.0],
                      [-8.7173304301691801e-01, _RA_G, 0.0, 0.0],
                      [-9.0338057013044082e-01, 5.4180672388095326e-02, _RA_G, 0.0],
                      [2.4212380706095346e-01, -1.2232505839045147e+00, 5.4526025533510214e-01, _RA_G]])
_RA_B = np.array([2.4212380706095346e-01, -1.2232505839045147e+00, 1.5452602553351020e+00, _RA_G])
_RA_BHAT = np.array([3.7810903145819369e-01, -9.6042292212423178e-02, 0.5, 2.1793326075422950e-01])


def _transformed(A, Gam, b, bhat):
    """Return (a (s, s), c (s, s), m (s,), m_hat (s,)): the tableau in the stage variables u_i.

    W u_i = gamma h f(y0 + sum_j a_ij u_j) + gamma sum_j c_ij u_j, y1 = y0 + sum m_i u_i,
    W = I - gamma h J (Hairer and Wanner IV.7.3 multiplied by gamma h).
    """
    Gi = np.linalg.inv(Gam)
    a = np.tril(A @ Gi, -1)
    c = np.tril(np.diag(1.0 / np.diag(Gam)) - Gi, -1)
    return a, c, b @ Gi, bhat @ Gi


class Rosw3Integrator(Ros2Integrator):
    """One time step dt by the Rosenbrock-W method ROS34PW2; sub-steps by time.tol as rk2.

    time.scheme = "rosw3". The same W as ros2 (gamma = 0.436) and four flow evaluations per
    step. Stiffly accurate: in the stiff limit of the bond modes the result is in balance
    with the flow of its last stage, where ROS2's keeps the balance of the step's start
    (docs/accuracy.md). Order 3 with W = J, and with it L-stable; with W's mobility g/(6 pi a)
    under a mode's M the stiff limit is stable only while M < ~1.5 g/(6 pi a)
    (test_rosw3_stiff_limit_stability_bound), so the cluster gain is taken at the whole
    Gershgorin bound, as imex2's. Error indicator: |y1 - y1_hat|, the embedded order-2
    result, a.
    """

    TABLEAU = _transformed(_RA_A, _RA_GAMMA, _RA_B, _RA_BHAT)
    GAMMA = _RA_G

    def _gain(self, st: RunState) -> np.ndarray:
        """Return the cells' mobility gain g (n,) in W: cluster_gain at the whole Gershgorin bound."""
        return self.cluster_gain(st, 1.0)

    def _try(self, st: RunState, h: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Return (positions (n, 3), dashpots (m,), error indicator, a) after a ROS34PW2 step h; st unchanged."""
        cells, bonds, mob, rows, x0, s0, gain = self._begin(st)
        a, c, m, mh = self.TABLEAU
        g = self.GAMMA
        ux, us = [], []
        solve = None
        for i in range(len(m)):
            if i == 0:
                xi, si = x0, s0
            else:
                xi = x0 + sum(a[i, j] * ux[j] for j in range(i))
                si = s0 + sum(a[i, j] * us[j] for j in range(i))
                self._push(xi, mob)
            rx, rs = self._rhs(cells, bonds, xi, si, rows, mob, h)
            if solve is None:
                solve = self._solver(st, rows, mob, h, gain, x0 + rx, gamma=g)
            bx, bs = g * rx, g * rs
            for j in range(i):
                bx = bx + (g * c[i, j]) * ux[j]
                bs = bs + (g * c[i, j]) * us[j]
            kx, ks = solve(bx, bs)
            ux.append(kx)
            us.append(ks)
        x1 = x0 + sum(mi * u for mi, u in zip(m, ux))
        s1 = s0 + sum(mi * u for mi, u in zip(m, us))
        xe = x0 + sum(mi * u for mi, u in zip(mh, ux))
        se = s0 + sum(mi * u for mi, u in zip(mh, us))
        self._push(x1, mob)
        return x1, s1, self._tried(st, h, x1, xe, _difference(x1[mob], xe[mob], s1, se))

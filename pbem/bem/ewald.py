"""Every Ewald parameter choice: the wall operator's sum (Beenakker) and the cells' point sums.

choose_ewald / paper_ewald give the splitting parameter xi and the cut-offs (rc, kc) of the
direct Ewald sum behind the wall operator and the remainder table (greens); mesh_params
gives those of the spectral Ewald point sums (spectral.EwaldMeshSum): xi, grid, window
support and shape, from their error model and a cost model. Accuracy is an absolute error
in G in units of g_scale(box) = 2/min(L).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft
from scipy import integrate, optimize, special

from pbem.parameters import EWALD_WINDOW, EWALD_WINDOWS

_TWO_OVER_SQRTPI = 2.0 / math.sqrt(math.pi)


def g_scale(box) -> float:
    """Return the error unit 2/min(L) (1/length): the norm of G at distance min(L)."""
    return 2.0 / float(np.min(np.asarray(box, dtype=float)))


# --------------------------------------------------------------------------------------
# Ewald parameters
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EwaldParams:
    """Splitting parameter and truncation of the Ewald sum for a rectangular box (lengths in a).

    mode 'tol':   real-space images with |r - b| < rc, wave vectors with 0 < |k| < kc,
                  chosen so the truncation error is below tol * g_scale(box).
    mode 'paper': the seed paper's fixed truncation: images b = (i Lx, j Ly, k Lz) and wave
                  vectors k = 2 pi (i/Lx, j/Ly, k/Lz) with i, j, k in [-images, images], k != 0.
    """

    box: tuple[float, float, float]
    xi: float                      # splitting parameter (1/length)
    mode: str = "tol"              # 'tol' | 'paper'
    tol: float | None = None       # target error in units of g_scale(box) ('tol' mode)
    rc: float | None = None        # real-space cut-off radius (length), 'tol' mode
    kc: float | None = None        # wave-number cut-off (1/length), 'tol' mode
    images: int | None = None      # lattice half-range, 'paper' mode

    def __post_init__(self):
        if self.mode not in ("tol", "paper"):
            raise ValueError(f"EwaldParams.mode must be 'tol' or 'paper', got {self.mode!r}")
        if len(self.box) != 3 or min(self.box) <= 0:
            raise ValueError(f"EwaldParams.box must be 3 positive lengths, got {self.box!r}")
        if self.mode == "tol" and (self.rc is None or self.kc is None):
            raise ValueError("EwaldParams in 'tol' mode needs rc and kc")
        if self.mode == "paper" and (self.images is None or self.images < 0):
            raise ValueError("EwaldParams in 'paper' mode needs images >= 0")

    @property
    def volume(self) -> float:
        """Return the cell volume (length^3)."""
        return float(np.prod(self.box))

    def to_dict(self) -> dict:
        """Return a JSON-ready description for summary.json."""
        return {"mode": self.mode, "box": [float(v) for v in self.box], "xi": float(self.xi),
                "tol": self.tol, "rc": self.rc, "kc": self.kc, "images": self.images}


def default_xi(box) -> float:
    """Return Beenakker's splitting parameter sqrt(pi)/V^(1/3) (1/length)."""
    return math.sqrt(math.pi) / float(np.prod(np.asarray(box, dtype=float))) ** (1.0 / 3.0)


def _e12(x):
    """Return (E1, E2) of eqs 2.5-2.6 at x = xi*r (numpy, any shape)."""
    e = _TWO_OVER_SQRTPI * x * np.exp(-x * x)
    ec = special.erfc(x)
    return ec + e * (2 * x * x - 3), ec + e * (1 - 2 * x * x)


def _real_err_density(x):
    """Return the norm of r*J^I(r) at x = xi*r: max(|E1|, |E1 + E2|) (eigenvalues perp./parallel)."""
    e1, e2 = _e12(x)
    return np.maximum(np.abs(e1), np.abs(e1 + e2))


def _real_error(alpha: float, xi: float, volume: float) -> float:
    """Return the summed norm of the real-space terms beyond rc = alpha/xi (1/length).

    Lattice points beyond rc are replaced by their mean density 1/V (continuum estimate):
    sum |J^I| ~ (4 pi / V) int_rc^inf r^2 |J^I(r)| dr = (4 pi / (V xi^2)) int_alpha^inf x m(x) dx.
    """
    val, _ = integrate.quad(lambda x: x * _real_err_density(x), alpha, alpha + 12.0, limit=200)
    return 4.0 * math.pi / (volume * xi * xi) * val


def _recip_error(beta: float, xi: float) -> float:
    """Return the summed norm of the wave-space terms beyond kc = 2 xi beta (1/length).

    Continuum estimate: (V/(2 pi)^3) int 4 pi k^2 (8 pi/V) g(k)/k^2 dk with
    g = (1 + u^2 + 2 u^4) exp(-u^2), u = k/(2 xi), i.e. (8 xi / pi) int_beta^inf g du.
    """
    b2 = beta * beta
    tail = sum(c * special.gamma(n + 0.5) * special.gammaincc(n + 0.5, b2) / 2.0
               for n, c in ((0, 1.0), (1, 1.0), (2, 2.0)))
    return 8.0 * xi / math.pi * tail


def _solve_decay(fun, target: float) -> float:
    """Return the smallest argument a in [0.1, 15] with fun(a) <= target (fun decreasing)."""
    if fun(0.1) <= target:
        return 0.1
    return optimize.brentq(lambda a: math.log(max(fun(a), 1e-300)) - math.log(target), 0.1, 15.0,
                           xtol=1e-6)


def _cutoffs(box, tol: float, xi: float) -> tuple[float, float]:
    """Return (rc, kc) putting half of tol * g_scale into each of the two truncation errors."""
    target = 0.5 * tol * g_scale(box)
    V = float(np.prod(box))
    alpha = _solve_decay(lambda a: _real_error(a, xi, V), target)
    beta = _solve_decay(lambda b: _recip_error(b, xi), target)
    return alpha / xi, 2.0 * xi * beta


def choose_ewald(box, tol: float, xi: float | None = None) -> EwaldParams:
    """Return 'tol'-mode parameters whose truncation error is below tol * g_scale(box).

    Without xi, xi balances the number of real-space terms (4 pi/3) rc^3 / V against the
    number of wave vectors (4 pi/3) kc^3 V / (2 pi)^3; with rc = alpha/xi, kc = 2 beta xi this
    gives xi = sqrt(pi)/V^(1/3) * sqrt(alpha/beta), i.e. ~ Beenakker's value for any box shape.
    """
    box = tuple(float(v) for v in box)
    if not (0 < tol < 1):
        raise ValueError(f"Ewald tolerance must be in (0, 1), got {tol!r}")
    if xi is None:
        x = default_xi(box)
        for _ in range(4):        # alpha, beta depend only logarithmically on xi
            rc, kc = _cutoffs(box, tol, x)
            alpha, beta = rc * x, kc / (2 * x)
            x = default_xi(box) * math.sqrt(alpha / beta)
        xi = x
    rc, kc = _cutoffs(box, tol, float(xi))
    return EwaldParams(box=box, xi=float(xi), mode="tol", tol=float(tol), rc=float(rc), kc=float(kc))


def paper_ewald(box, xi: float | None = None, images: int = 3) -> EwaldParams:
    """Return the seed paper's fixed truncation (lattice half-range `images`), xi default sqrt(pi)/V^(1/3)."""
    box = tuple(float(v) for v in box)
    xi = default_xi(box) if xi is None else float(xi)
    return EwaldParams(box=box, xi=xi, mode="paper", images=int(images))


# --------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------
# spectral Ewald: error model and parameter choice
# --------------------------------------------------------------------------------------
_TAILS: dict = {}


def _tail_integrals():
    """Return (x, log I_R(x), log I_K(x)): the tail integrals of the real / wave truncation errors.

    I_R(alpha) = int_alpha^inf (3 E1^2 + 2 E1 E2 + E2^2) dx   (|x J^I|_F^2 at x = xi r)
    I_K(beta)  = int_beta^inf (1 + t^2 + 2 t^4)^2 exp(-2 t^2) / t^2 dt
    """
    if not _TAILS:
        x = np.linspace(0.05, 16.0, 32001)
        e1, e2 = _e12(x)
        fr = 3 * e1 * e1 + 2 * e1 * e2 + e2 * e2
        fk = (1 + x * x + 2 * x ** 4) ** 2 * np.exp(-2 * x * x) / (x * x)
        out = []
        for f in (fr, fk):
            seg = 0.5 * (f[1:] + f[:-1]) * np.diff(x)
            tail = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])
            tail[-1] = tail[-2] * 1e-3      # beyond the range: negligible, keep log finite
            out.append(np.log(np.maximum(tail, 1e-300)))
        _TAILS["v"] = (x, out[0], out[1])
    return _TAILS["v"]


def _solve_tail(log_i: np.ndarray, x: np.ndarray, target: float) -> float:
    """Return the x where the decreasing tail integral exp(log_i) falls to target."""
    lt = math.log(max(target, 1e-300))
    if lt >= log_i[0]:
        return float(x[0])
    return float(np.interp(lt, log_i[::-1], x[::-1]))


def periodic_rms2(box) -> float:
    """Return sigma^2 = (1/V) int_cell |J^E|_F^2 dV (1/length^2), by Parseval: (128 pi^2/V^2) sum_k 1/k^4."""
    L = np.asarray(box, dtype=float)
    V = float(np.prod(L))
    K = 2 * math.pi * 24 / float(L.min())
    n = np.floor(K * L / (2 * math.pi)).astype(int)
    ax = [2 * math.pi * np.arange(-n[d], n[d] + 1) / L[d] for d in range(3)]
    k2 = ax[0][:, None, None] ** 2 + ax[1][None, :, None] ** 2 + ax[2][None, None, :] ** 2
    k2 = k2[(k2 > 0) & (k2 < K * K)]
    return 128 * math.pi ** 2 / V ** 2 * (float(np.sum(1.0 / k2 ** 2)) + V / (2 * math.pi ** 2 * K))


def _real_tail_mean(alpha: float, xi: float) -> float:
    """Return tau = (1/3) tr int_{r > rc} J^I dV (length^2): the mean the truncated real sum misses."""
    def f(x):
        e = _TWO_OVER_SQRTPI * x * math.exp(-x * x)
        return x * ((4.0 / 3.0) * math.erfc(x) + e * (4.0 * x * x / 3.0 - 8.0 / 3.0))
    val, _ = integrate.quad(f, alpha, alpha + 12.0, limit=200)
    return 4 * math.pi / xi ** 2 * val


# Error model of the Gaussian window exp(-a |x|^2) on P nodes per axis (grid spacing h_d, mode
# cut-off kc, the two windows together supply exp(-k^2/(2a)) of the Ewald factor exp(-k^2/(4 xi^2))):
#   truncation at |x_d| = P h_d / 2:  error ~ exp(-a (P h_min / 2)^2)
#   aliasing of mode k by k - 2 pi/h_d: relative exp(-(pi/h_d)(pi/h_d - k)/a) times the mode's own
#   weight exp(-k^2/(4 xi^2)), worst over 0 <= k < kc (the two couple when the grid barely
#   resolves kc, which is why a modest oversampling of the grid lowers P).
# The window error is estimated as (P + 2) exp(-E), E the smaller exponent, relative to sigma:
# the prefactor bounds the measured ratio (max-norm error / max |u|) / exp(-E) = 1.4 .. 14 over
# P = 4..16, oversampling 1..2, tol 1e-3..1e-9, boxes 20^3 and 175x50x50 (benchmarks/cell_sums.py
# --calibrate, real and wave truncations made negligible); it grows ~ P without oversampling.
# Share of tol given to each of the three (independent) error terms. The RMS estimates are
# within a factor ~2 of the measured max-norm ratio max|u - u_ref| / max|u_ref| for random
# configurations (max err / RMS err and max|u| / RMS|u| are both ~3; benchmarks/cell_sums.py).
_PART = 0.2
# grid oversampling factors tried by the cost model (grid Nyquist / kc)
_OVERSAMPLING = (1.0, 1.25, 1.5, 2.0)
_MAX_SUPPORT = 24
# the mesh part's window (pbem.parameters: the choices and the default)
WINDOWS = EWALD_WINDOWS
WINDOW = EWALD_WINDOW
# Cost model (seconds, 2-core VM): real space per target / visited candidate pair / accepted
# pair, window (spread + gather) per point, component and node (+ a per-point overhead counted
# in nodes), FFT per node per log2(nodes) per transform (6 transforms). Fitted to component
# timings (175x50x50 and 20^3, N = 2000 / 8000, tol 1e-4 / 1e-7, xi x 1, 1.6, 2.5) on a loaded
# machine, then scaled by 0.3 to quiet-machine timings. benchmarks/results/cell_sums.txt
# (calibration 2): measured / model 0.7-1.6 per component; the chosen xi is the fastest of
# xi x (0.7, 1, 1.6) or within 5% of it. Only the ratios matter for the choice of xi.
_C_TGT = 6e-7
_C_CAND = 1.5e-9
_C_PAIR = 1.8e-8
_C_WIN = 4.2e-10
_WIN_OVERHEAD = 600
_C_FFT = 6.6e-10


# Spacing of the E1, E2 table of the real-space kernel: 4-point Lagrange at dx = 1/1024 is
# accurate to 2.5e-12 absolute (E1, E2 <= 1), ~1e-13 of max |u| in the tests: far below any tol
# this module is meant for (>= 1e-10).
_JTAB_INV_DX = 1024.0
_A_GRID = np.geomspace(1e-3, 1e3, 1401)     # candidate a h_min^2 (log step 1%)


def _alias_exponent(a: np.ndarray, h: np.ndarray, xi: float, kc: float) -> np.ndarray:
    """Return the worst aliasing exponent min_d min_{0<=k<kc} k^2/(4 xi^2) + kn_d (kn_d - k)/a, kn_d = pi/h_d."""
    out = np.full(a.shape, np.inf)
    for hd in h:
        kn = math.pi / float(hd)
        k = np.minimum(2 * xi * xi * kn / a, kc)      # the minimiser over k
        out = np.minimum(out, k * k / (4 * xi * xi) + kn * (kn - k) / a)
    return out


def _rounding_exponent(a: np.ndarray, xi: float, kc: float) -> np.ndarray:
    """Return -ln of the rounding error after deconvolution: the k-space weight holds
    exp(k^2/(2a) - k^2/(4 xi^2)) at |k| <= kc, which amplifies the grid's rounding (~1e-16)."""
    return -math.log(1e-16) - kc * kc * np.maximum(0.0, 0.5 / a - 0.25 / (xi * xi))


def _window_choice(h: np.ndarray, xi: float, kc: float, eps: float,
                   support: int | None = None) -> tuple[int, float, float]:
    """Return (P, a, E): the smallest support P (or the given one) with (P + 2) exp(-E) <= eps.

    E(P, a) = min(a (P h_min/2)^2, aliasing exponent(a), rounding exponent(a)) is the window
    error exponent (see the model above); a is the maximiser of E for that P on a 1% grid.
    The rounding term matters only for a large given xi: a wide window (small a) with
    a < 2 xi^2 turns the grid's rounding into an error of exp(kc^2 (1/2a - 1/4xi^2)) 1e-16
    (xi = 0.7 at tol 1e-4 in the paper box gave 1e3 of max|u| without it).
    """
    hmin = float(h.min())
    a = _A_GRID / hmin ** 2
    alias = np.minimum(_alias_exponent(a, h, xi, kc), _rounding_exponent(a, xi, kc))
    Ps = np.arange(3, _MAX_SUPPORT + 1) if support is None else np.array([int(support)])
    E = np.minimum(a[None, :] * (Ps[:, None] * hmin / 2) ** 2, alias[None, :])
    j = np.argmax(E, axis=1)
    Eb = E[np.arange(len(Ps)), j]
    ok = np.nonzero((Ps + 2) * np.exp(-Eb) <= eps)[0]
    i = int(ok[0]) if len(ok) else len(Ps) - 1
    return int(Ps[i]), float(a[j[i]]), float(Eb[i])


# The exponential-of-semicircle ("ES") window of Barnett, Magland & af Klinteberg (SIAM J. Sci.
# Comput. 41 (2019) C479) on P nodes per axis: phi_d(x) = psi(2 x / (P h_d)) with
# psi(z) = exp(beta (sqrt(1 - z^2) - 1)) on |z| < 1, zero beyond. Compact, so nothing is
# truncated; its error is the aliasing of mode k by its images k - 2 pi/h_d, 2 pi/h_d + k and
# 4 pi/h_d - k after the deconvolution by phi_hat(k)^2, weighted by the mode's own
# exp(-k^2/(4 xi^2)) as for the Gaussian. psi_hat oscillates beyond its main lobe, so the images
# are bounded by its decreasing envelope. At the same grid it needs ~2/3 of the Gaussian's P
# (P^3 ~ 1/4: tools/window_probe). The error is estimated as _ES_PREFACTOR (P + 2) exp(-E); the
# prefactor bounds the measured ratio (benchmarks/cell_sums.py --calibrate-window es).
_ES_BETAS = (1.8, 2.0, 2.2, 2.4, 2.6, 2.8)   # beta / P tried
_ES_PREFACTOR = 2.0
_ES_MAX_SUPPORT = 16   # the calibrated P <= 14 and a margin: tol 1e-10 takes P 14-15 in the test boxes
_ES_ENV: dict = {}


def _es_quadrature(smax: float, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """Return Gauss-Legendre nodes sin(t) and weights for psi_hat up to |s| <= smax (see es_hat)."""
    # z = sin(t): the integrand exp(beta (cos t - 1)) cos(s sin t) cos t is analytic on [0, pi/2]
    t, wt = np.polynomial.legendre.leggauss(48 + int(smax) + int(beta))
    t = 0.25 * math.pi * (t + 1.0)
    return np.sin(t), wt * 0.5 * math.pi * np.cos(t)


def es_hat(s, beta: float) -> np.ndarray:
    """Return psi_hat(s) = int_{-1}^{1} exp(beta (sqrt(1 - z^2) - 1)) cos(s z) dz at s (any shape, dimensionless)."""
    s = np.asarray(s, dtype=float)
    flat = s.reshape(-1)
    z, wt = _es_quadrature(float(np.max(np.abs(flat), initial=0.0)), beta)
    wt = wt * np.exp(beta * (np.sqrt(1.0 - z * z) - 1.0))
    out = np.empty(flat.shape)
    for i in range(0, len(flat), 4096):        # bounded memory for long wave-number axes
        out[i:i + 4096] = np.cos(np.outer(flat[i:i + 4096], z)) @ wt
    return out.reshape(s.shape)


_ES_DS = 1.0 / 16        # step of the psi_hat tables in s


def _es_tables(P: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (psi_hat, env) (len(_ES_BETAS), n) on s = 0, _ES_DS, .. 2 pi P + 1 for beta = c P: env the decreasing envelope of |psi_hat| beyond s."""
    if P not in _ES_ENV:
        s = np.arange(0.0, 2 * math.pi * P + 1.0, _ES_DS)
        z, wt = _es_quadrature(float(s[-1]), max(_ES_BETAS) * P)
        W = np.stack([wt * np.exp(c * P * (np.sqrt(1.0 - z * z) - 1.0)) for c in _ES_BETAS], axis=1)
        v = np.ascontiguousarray((np.cos(np.outer(s, z)) @ W).T)     # one cosine table for every beta
        env = np.maximum.accumulate(np.abs(v)[:, ::-1], axis=1)[:, ::-1]
        _ES_ENV[P] = (v, env)
    return _ES_ENV[P]


def _es_exponents(P: int, h: np.ndarray, xi: float, kc: float) -> np.ndarray:
    """Return the ES window's error exponents E (len(_ES_BETAS),) (aliasing and rounding, worst axis) per beta = c P."""
    v, env = _es_tables(P)
    n = v.shape[1]

    def at(tab, x):              # linear interpolation on the uniform s grid, x (3, K)
        q = np.clip(x / _ES_DS, 0.0, n - 1.000001)
        i = q.astype(np.int64)
        f = q - i
        return tab[:, i] * (1 - f) + tab[:, i + 1] * f          # (C, 3, K)

    R = 0.5 * P * np.asarray(h, dtype=float)[:, None]           # (3, 1)
    sn = 0.5 * math.pi * P                                      # the Nyquist in s on every axis
    k = np.linspace(0.0, kc, 65)[None, :]
    sk = k * R
    main = at(v, sk)
    ok = np.all(main > 0, axis=(1, 2))     # else kc lies beyond the main lobe: no deconvolution
    main = np.maximum(main, 1e-300)
    img = at(env, 2 * sn - sk) + at(env, 2 * sn + sk) + at(env, 4 * sn - sk)
    decay = k * k / (4 * xi * xi)
    alias = np.min(decay - np.log(np.maximum(img, 1e-300) / main), axis=(1, 2))
    amp = np.max(2 * np.log(v[:, :1] / main[:, :, -1]), axis=1) - kc * kc / (4 * xi * xi)
    E = np.minimum(alias, -math.log(1e-16) - np.maximum(0.0, amp))
    return np.where(ok, E, 0.0)


def _es_window_choice(h: np.ndarray, xi: float, kc: float, eps: float,
                      support: int | None = None) -> tuple[int, float, float]:
    """Return (P, beta, E): the smallest ES support P <= _ES_MAX_SUPPORT (or the given one) with
    _ES_PREFACTOR (P + 2) exp(-E) <= eps, beta the best of _ES_BETAS P.

    The aliasing falls with P and the deconvolution's rounding grows with it, so the P that
    meet eps form one range: the search walks down from P = 6 when 6 meets eps, else up;
    when none from 6 up does (a given xi far too large), the P of the smallest estimate. A pure
    function of its arguments (memoised): the choice never depends on earlier calls.
    """
    key = (tuple(float(v) for v in h), float(xi), float(kc), float(eps), support)
    if key in _ES_CHOICE:
        return _ES_CHOICE[key]

    def at(P):
        E = _es_exponents(P, h, xi, kc)
        j = int(np.argmax(E))
        return P, _ES_BETAS[j] * P, float(E[j])

    def ok(c):
        return _window_estimate("es", c[0], c[2]) <= eps

    if support is not None:
        best = at(int(support))
    else:
        P = 6
        best = at(P)
        if ok(best):
            while P > 3:
                c = at(P - 1)
                if not ok(c):
                    break
                P, best = P - 1, c
        else:
            top = best
            while P < _ES_MAX_SUPPORT and not ok(best):
                P += 1
                best = at(P)
                top = best if best[2] > top[2] else top
            if not ok(best):       # none meets eps (a given xi too large): the smallest error
                best = top
    if len(_ES_CHOICE) > 4096:
        _ES_CHOICE.clear()
    _ES_CHOICE[key] = best
    return best


_ES_CHOICE: dict = {}


def _window_estimate(window: str, P: int, E: float) -> float:
    """Return the window's error estimate / sigma for support P and error exponent E: (P + 2) exp(-E), times _ES_PREFACTOR for the ES."""
    return (_ES_PREFACTOR if window == "es" else 1.0) * (P + 2) * math.exp(-E)


def periodic_rms2_cached(box) -> float:
    """Return periodic_rms2(box), memoised per box."""
    key = tuple(float(v) for v in box)
    if key not in _SIGMA2:
        _SIGMA2[key] = periodic_rms2(key)
    return _SIGMA2[key]


_SIGMA2: dict = {}


@dataclass(frozen=True)
class _MeshParams:
    """Parameters of the spectral Ewald sum (lengths in a)."""

    box: tuple
    tol: float
    xi: float            # Ewald splitting parameter (1/length)
    rc: float            # real-space cut-off (length)
    kc: float            # wave-number cut-off (1/length); modes with |k| >= kc are dropped
    grid: tuple          # FFT grid (nx, ny, nz)
    oversampling: float  # requested grid Nyquist / kc
    support: int         # window: P nodes per axis
    a: float             # Gaussian window exp(-a |x|^2) (1/length^2); 0 for the ES window
    m: float             # Gaussian truncation point in standard deviations: sqrt(2 a) P h_min / 2 (0 for ES)
    eta: float           # 2 xi^2 / a (Lindbo-Tornberg's shape parameter; 0 for ES)
    sigma: float         # RMS of J^E over the cell (1/length), the error unit
    err_real: float      # a priori RMS error estimates / sigma
    err_wave: float
    err_window: float
    cost_model_s: float  # predicted time for the hinted sizes
    n_src_hint: int
    n_tgt_hint: int
    window: str = "gaussian"   # "gaussian" or "es" (exponential of semicircle)
    beta: float = 0.0          # ES shape exp(beta (sqrt(1 - z^2) - 1)), z = 2 x / (P h_d); 0 for the Gaussian


def cost_parts(box, rc: float, grid, P: int, n_src: int, n_tgt: int, counts=None,
               fixed_sources: bool = False) -> tuple[float, float, float]:
    """Return the cost model's (real space, window, FFT) times (s) (see the constants).

    counts: None for uniform points, else (candidates, pairs) per target measured for this rc
    (scaled to n_src sources). fixed_sources: the sources' spreading and the FFTs are paid once
    (EwaldMeshSum.prepare), so only the targets' real space and gather count.
    """
    L = np.asarray(box, dtype=float)
    V = float(np.prod(L))
    nc = np.maximum(np.floor(L / rc), 1)
    if counts is None:
        cand = n_src / V * float(np.prod(3 * L / nc))      # the 27 cells (the kernel skips those beyond rc)
        pairs = n_src / V * 4 * math.pi / 3 * rc ** 3
    else:
        cand, pairs = counts
    real = n_tgt * (_C_TGT + _C_CAND * cand + _C_PAIR * pairs)
    if fixed_sources:
        return real, _C_WIN * 3 * n_tgt * (P ** 3 + _WIN_OVERHEAD), 0.0
    window = _C_WIN * 3 * (n_src + n_tgt) * (P ** 3 + _WIN_OVERHEAD)
    ntot = float(np.prod(np.asarray(grid, dtype=float)))
    return real, window, _C_FFT * 6 * ntot * math.log2(ntot)


def _grid_size(kc: float, L: float, P: int, over: float = 1.0) -> int:
    """Return the FFT size for one axis: Nyquist >= over * kc and above every mode |k| < kc, >= P + 2."""
    nmax = math.floor(kc * L / (2 * math.pi))
    return int(sfft.next_fast_len(max(2 * nmax + 2, math.ceil(over * kc * L / math.pi), P + 2), real=True))


def mesh_params(box, tol: float, xi: float | None, n_src: int, n_tgt: int,
                 support: int | None = None, over: float | None = None,
                 parts: tuple | None = None, counts=None, fixed_sources: bool = False,
                 max_grid: float = 2 ** 27, window: str = WINDOW) -> _MeshParams:
    """Return the mesh parameters meeting tol: xi and oversampling by the cost model unless given.

    counts: None, or a callable rc -> (candidates, pairs) per target measured on representative
    points (cost_parts); fixed_sources: cost of prepared sums (see cost_parts); max_grid: node cap;
    window: "es" or "gaussian" (WINDOW).
    """
    if window not in WINDOWS:
        raise ValueError(f"window must be one of {WINDOWS}, got {window!r}")
    choose = _es_window_choice if window == "es" else _window_choice
    counter = counts
    L = np.asarray(box, dtype=float)
    V = float(np.prod(L))
    sigma2 = periodic_rms2_cached(L)
    x, lir, lik = _tail_integrals()
    pr, pk, pw = (_PART, _PART, _PART) if parts is None else parts

    def setup(xi_, ov):
        # eps_R^2 = 4 pi I_R(alpha) / (xi V sigma^2), eps_K^2 = 32 I_K(beta) / (xi V sigma^2)
        alpha = _solve_tail(lir, x, (pr * tol) ** 2 * xi_ * V * sigma2 / (4 * math.pi))
        beta = _solve_tail(lik, x, (pk * tol) ** 2 * xi_ * V * sigma2 / 32.0)
        rc = alpha / xi_
        kc = 2 * xi_ * beta
        n = np.array([_grid_size(kc, float(Lk), 0, ov) for Lk in L])
        P, a, E = choose(L / n, xi_, kc, pw * tol, support)
        if np.any(n < P + 2):
            n = np.array([_grid_size(kc, float(Lk), P, ov) for Lk in L])
            P, a, E = choose(L / n, xi_, kc, pw * tol, P)
        return alpha, beta, rc, kc, tuple(int(v) for v in n), P, a, E

    memo: dict = {}

    def cost(rc, n, P):
        if counter is not None and rc not in memo:
            memo[rc] = counter(rc)
        return sum(cost_parts(L, rc, n, P, n_src, n_tgt, memo.get(rc), fixed_sources))

    overs = _OVERSAMPLING if over is None else (float(over),)
    if xi is None:
        a0 = _solve_tail(lir, x, (pr * tol) ** 2 * V * sigma2 / (4 * math.pi))  # alpha at xi = 1
        lo = 2.0 * a0 / float(L.min()) * 0.7
        xis = lo * np.geomspace(1.0, 40.0, 49)
    else:
        xis = [float(xi)]
    best = short = None    # the cheapest meeting the window's share, and the cheapest of all
    for ov in overs:
        for xi_ in xis:
            s = setup(float(xi_), ov)
            rc, n, P = s[2], s[4], s[5]
            if rc > 0.5 * float(L.min()) or np.prod(np.asarray(n, float)) > max_grid:
                continue
            c = cost(rc, n, P)
            if short is None or c < short[0]:
                short = (c, float(xi_), ov, s)
            # a grid on which no support meets the window's share is taken only if every grid is
            if _window_estimate(window, P, s[7]) <= pw * tol and (best is None or c < best[0]):
                best = (c, float(xi_), ov, s)
    best = best or short
    if best is None:
        raise ValueError(f"EwaldMeshSum: no feasible parameters for box {tuple(L)}, tol {tol}, xi {xi} "
                         f"(rc must be <= min(L)/2 and the grid below {max_grid:g} nodes)")
    c, xi, ov, (alpha, beta, rc, kc, n, P, a, E) = best
    hmin = float(np.min(L / np.asarray(n)))
    er = math.sqrt(4 * math.pi * math.exp(_interp(lir, x, alpha)) / (xi * V * sigma2))
    ek = math.sqrt(32 * math.exp(_interp(lik, x, beta)) / (xi * V * sigma2))
    if window == "es":     # choose's second value is the ES shape beta, not a Gaussian width
        shape = dict(a=0.0, m=0.0, eta=0.0, beta=float(a))
    else:
        shape = dict(a=float(a), m=float(math.sqrt(2 * a) * P * hmin / 2), eta=float(2 * xi * xi / a),
                     beta=0.0)
    return _MeshParams(box=tuple(float(v) for v in L), tol=float(tol), xi=xi, rc=float(rc),
                       kc=float(kc), grid=n, oversampling=float(ov), support=int(P),
                       sigma=math.sqrt(sigma2), err_real=er, err_wave=ek, cost_model_s=float(c),
                       n_src_hint=int(n_src), n_tgt_hint=int(n_tgt), window=window,
                       err_window=float(_window_estimate(window, P, E)), **shape)


def _interp(log_i, x, v):
    """Return log I at v by linear interpolation of the tail table."""
    return float(np.interp(v, x, log_i))

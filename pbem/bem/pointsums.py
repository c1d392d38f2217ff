"""Periodic Stokeslet sums over point forces: direct (tabulated J^E) and spectral Ewald (FFT mesh).

Both classes evaluate, for sources s (M,3) with forces F (M,3) and targets t (P,3) (lengths in a),

    u_p = sum_m G(t_p - s_m) . F_m                                         (1/length * force)

with G the Stokeslet WITHOUT the 1/(8 pi) prefactor: Beenakker's periodic J^E with the k = 0
term omitted (the function greens.ewald_direct / greens.Periodic.evaluate compute), or the
free-space Stokeslet for greens.FreeSpace (DirectSum only).

Pairs at zero distance:
  * self_index[p] = m declares that target p IS source m. That pair's singular nearest-image
    Stokeslet is dropped and the periodic images' part R(0) = lim_{r->0} (J^E(r) - S(r)) . F_m
    is kept (zero in free space).
  * any other pair whose minimum-image separation is exactly zero contributes nothing at all
    (neither S nor R): such a sum is singular and no single finite value is right. EwaldMeshSum
    removes the pair's mesh part as well (to the mesh's accuracy), so both classes agree.

EwaldMeshSum is the spectral Ewald method of Lindbo & Tornberg (J. Comput. Phys. 229 (2010)
8994) applied to Beenakker's (Hasimoto's) split J^E = J^I + J^II: J^I (erfc-screened, real
space) is summed over pairs closer than rc with a cell list; J^II (smooth, wave space) by
spreading the forces to a uniform grid with a window of P nodes per axis, one real FFT per
force component, a multiplication by the wave-space tensor divided by the window's transform
squared, and the adjoint (gather) step. The window is the exponential of semicircle (ES) of
Barnett et al. (2019) by default, or Lindbo & Tornberg's truncated Gaussian
(quadrature.ewald_window; the ES needs ~2/3 of the Gaussian's P at the same tolerance).

Accuracy (the contract of both classes' tol): for random configurations,
max_p |u_p - u_ref_p| <= tol * max_p |u_ref_p|, u_ref from greens.ewald_direct with tight
parameters. DirectSum meets it through the accuracy of the Green object's remainder table.
EwaldMeshSum chooses its parameters a priori from (box, tol), giving each of three independent
error terms the share _PART = 0.2 of tol, in units of sigma = RMS of J^E over the cell
((1/V) int |J^E|_F^2 = (128 pi^2/V^2) sum_k 1/k^4, Parseval), which is the RMS of u per unit
RMS force for random positions:
  * real space, cut at rc = alpha/xi:  eps_R^2 = 4 pi I_R(alpha) / (xi V sigma^2),
  * wave space, modes |k| < kc = 2 xi beta:  eps_K^2 = 32 I_K(beta) / (xi V sigma^2)
    (continuum tail integrals of |J^I|_F^2 and |Jhat^II|_F^2; the measured RMS errors of each
    term alone were 1.1-2.6x these in development runs, tol 1e-3..1e-9, both test boxes),
  * window (aliasing, and the Gaussian's truncation), see ewald._es_window_choice and
    ewald._window_choice.
The RMS estimates translate to the max-norm ratio because max err / RMS err and max|u| / RMS|u|
are both ~3 for random configurations; measured ratios err/(tol max|u|) are 0.1-0.65 over tol
1e-3..1e-9 (benchmarks/results/cell_sums.txt, part iv). Errors that are coherent at r = 0 and
so escape RMS estimates are removed exactly: the self pair's mesh response is replaced by R(0)
(_self_kernel), and the k = 0 mode the truncated real sum adds (coherent when the net force is
not zero) is subtracted (tau). xi and the grid oversampling are then chosen by a cost model for
the hinted numbers of sources and targets.

Repeated sums over fixed sources (the wall's far-rule points in the time loop): evaluate()
keeps, for the two most recent source sets, everything that depends on the points alone (the
wrapped points, the cell list, the window weights and the spreading order), recognised by
equal values (or the identical read-only array); prepare(src, F) also fixes the forces and
keeps the transformed velocity grid, so evaluate_prepared(prep, tgt) costs only the real-space
sum and the gather. EwaldMeshSum(..., fixed_sources=True) tunes xi for that use (spreading and
FFTs are not counted: smaller rc, finer grid, capped at 2^21 nodes). Both give the same bits
as a plain evaluate() with the same parameters.

Determinism: every kernel writes each output element from one thread, in a summation order
fixed by the inputs (targets in prange, sources in input / cell-sorted order; the spreading
loop is parallel over grid planes, each plane summing its points in bucket order), and the
FFTs transform each grid line alone on whichever thread, so results are bit-identical from
call to call and independent of the number of threads.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numba import njit, prange

from pbem.bem import greens
from pbem.bem.greens import remainder_eval, stokeslet_eval
from pbem.parameters import EWALD_TOL
from pbem.bem.spectral import EwaldMeshSum, _inputs


from pbem.numba_cache import drop_stale  # noqa: E402

drop_stale(__file__, "greens.py")

# --------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------
@njit(parallel=True, cache=True, error_model="numpy")
def _direct_kernel(tgt, src, F, self_index, box, periodic, vals, h, r0, out):
    """Fill out (P,3) with sum_m G(t_p - s_m) F_m: S of the nearest image (+ table R if periodic).

    self pairs (self_index[p] = m) add r0 (packed 6) . F_m; other zero-distance pairs are skipped.
    """
    lx, ly, lz = box[0], box[1], box[2]
    for p in prange(tgt.shape[0]):
        g = np.empty(6)
        rr = np.empty(6)
        tx = tgt[p, 0]
        ty = tgt[p, 1]
        tz = tgt[p, 2]
        sp = self_index[p]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for m in range(src.shape[0]):
            f0 = F[m, 0]
            f1 = F[m, 1]
            f2 = F[m, 2]
            if m == sp:
                a0 += r0[0] * f0 + r0[3] * f1 + r0[4] * f2
                a1 += r0[3] * f0 + r0[1] * f1 + r0[5] * f2
                a2 += r0[4] * f0 + r0[5] * f1 + r0[2] * f2
                continue
            rx = tx - src[m, 0]
            ry = ty - src[m, 1]
            rz = tz - src[m, 2]
            if periodic:
                rx -= lx * math.floor(rx / lx + 0.5)
                ry -= ly * math.floor(ry / ly + 0.5)
                rz -= lz * math.floor(rz / lz + 0.5)
            if rx * rx + ry * ry + rz * rz == 0.0:
                continue
            stokeslet_eval(rx, ry, rz, g)
            if periodic:
                remainder_eval(vals, h, rx, ry, rz, rr)
                for c in range(6):
                    g[c] += rr[c]
            a0 += g[0] * f0 + g[3] * f1 + g[4] * f2
            a1 += g[3] * f0 + g[1] * f1 + g[5] * f2
            a2 += g[4] * f0 + g[5] * f1 + g[2] * f2
        out[p, 0] = a0
        out[p, 1] = a1
        out[p, 2] = a2


# --------------------------------------------------------------------------------------
# direct sum
# --------------------------------------------------------------------------------------
class DirectSum:
    """O(M P) sum with the Green object's own G: nearest-image S plus tabulated R (Periodic), or S (FreeSpace)."""

    def __init__(self, green: greens.Green):
        """Wrap a greens.Periodic (table R) or greens.FreeSpace object."""
        self.green = green
        self.periodic = bool(green.periodic)
        if self.periodic:
            self.box = np.asarray(green.box, dtype=np.float64).copy()
            vals, h = green.table.kernel_arrays()
            self._vals = vals
            self._h = np.ascontiguousarray(h, dtype=np.float64)
            r0 = np.empty(6)
            remainder_eval(self._vals, self._h, 0.0, 0.0, 0.0, r0)
            self.r0 = r0                      # packed R(0) (1/length)
        else:
            self.box = None
            self._vals = np.zeros((4, 4, 4, 6))
            self._h = np.ones(3)
            self.r0 = np.zeros(6)
        self.last_timings: dict = {}

    def evaluate(self, src, F, tgt, self_index=None) -> np.ndarray:
        """Return u (P,3) = sum_m G(t_p - s_m) F_m for sources src (M,3), forces F (M,3), targets tgt (P,3)."""
        t0 = time.perf_counter()
        src, F, tgt, s = _inputs(src, F, tgt, self_index, self.box)
        out = np.empty((len(tgt), 3))
        box = self.box if self.periodic else np.ones(3)
        _direct_kernel(tgt, src, F, s, box, self.periodic, self._vals, self._h, self.r0, out)
        self.last_timings = {"total_s": time.perf_counter() - t0}
        return out

    def describe(self) -> dict:
        """Return a JSON-ready description (method, Green, table) for summary.json."""
        d = {"method": "direct", "periodic": self.periodic}
        if self.periodic:
            d["box"] = self.box.tolist()
            d["ewald"] = self.green.params.to_dict()
            d["table"] = self.green.table.summary()
        return d


# --------------------------------------------------------------------------------------
# choice
# --------------------------------------------------------------------------------------
# Below this many (source, target) pairs DirectSum is faster than EwaldMeshSum: measured by
# benchmarks/cell_sums.py part (ii) (paper box, targets = sources, both in the same run): the
# time curves cross at N ~ 175 (3.1e4 pairs) for tol 1e-4 and N ~ 179 (3.2e4 pairs) for tol
# 1e-6 (benchmarks/results/cell_sums.txt; an earlier run gave 194 / 183). Below N ~ 500 the
# mesh costs a fixed ~5 ms; DirectSum costs ~0.2 us per pair and more with tables beyond cache.
CROSSOVER_PAIRS = 3.2e4


def point_sum_tol(scene) -> float:
    """Return the tolerance of the cells' point sums: quadrature.cell_sum_tol, else ewald.tol, or EWALD_TOL in paper mode."""
    q = getattr(scene, "quad", None)
    if q is not None and q.cell_sum_tol is not None:
        return float(q.cell_sum_tol)
    e = scene.ewald
    return e.tol if (e and e.tol) else EWALD_TOL


class PointSums:
    """The one choice of a point sum, DirectSum or EwaldMeshSum, by problem size; kept for reuse.

    FreeSpace always gets DirectSum. For Periodic, DirectSum is used below CROSSOVER_PAIRS
    pairs only if the Green's remainder table is at least as accurate as tol. The Ewald-mesh
    objects (whose grid depends on the sizes) are kept per power-of-two size class so set-up
    is paid once per class.
    """

    def __init__(self, green, tol: float, window: str | None = None):
        self.green, self.tol, self.window = green, tol, window
        self._cache: dict[Any, Any] = {}

    def __call__(self, n_src: int, n_tgt: int):
        """Return the point-sum object to use for n_src sources and n_tgt targets."""
        g = self.green
        direct = (not g.periodic) or (float(n_src) * n_tgt < CROSSOVER_PAIRS
                                      and g.table.tol <= self.tol)
        if direct:
            key = "direct"
            if key not in self._cache:
                self._cache[key] = DirectSum(g)
            return self._cache[key]
        key = ("mesh", int(round(math.log2(max(n_src, 1)))), int(round(math.log2(max(n_tgt, 1)))))
        if key not in self._cache:
            self._cache[key] = EwaldMeshSum(g.box, self.tol, n_src_hint=n_src, n_tgt_hint=n_tgt,
                                            window=self.window)
        return self._cache[key]

    def describe(self) -> dict:
        return {str(k): v.describe() for k, v in self._cache.items()}



class FrozenDirect:
    """DirectSum.evaluate with its sources and forces fixed (the PreparedSum of a direct sum)."""

    def __init__(self, owner: DirectSum, src: np.ndarray, F: np.ndarray):
        self.owner, self.src, self.F = owner, np.array(src, float), np.array(F, float)

    def evaluate(self, tgt, self_index=None) -> np.ndarray:
        """Return owner.evaluate(src, F, tgt, self_index) (P, 3)."""
        return self.owner.evaluate(self.src, self.F, tgt, self_index)


def freeze(ps, src: np.ndarray, F: np.ndarray):
    """Return ps with sources src (M, 3) and forces F (M, 3) fixed: .evaluate(tgt, self_index) (P, 3).

    An EwaldMeshSum spreads and transforms F once (prepare): later targets cost the real-space
    sum and the gather, with the bits of ps.evaluate(src, F, tgt, self_index)."""
    return ps.prepare(src, F) if hasattr(ps, "prepare") else FrozenDirect(ps, src, F)


def make_point_sum(green: greens.Green, tol: float, n_src_hint: int, n_tgt_hint: int):
    """Return DirectSum or EwaldMeshSum, whichever is faster for n_src_hint x n_tgt_hint pairs (PointSums)."""
    return PointSums(green, tol)(n_src_hint, n_tgt_hint)

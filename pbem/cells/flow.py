"""The coupled flow of eq. 2.12 at the cells, and building it for a scene.

Per stage: if any cell carries force, the cells' Stokeslets at the wall nodes, v_cell, and
one solve of eq. 2.11 with the LU factors of the core (only the right-hand side changes);
the wall traction is f = f0 + f_c with f0 the base traction, solved once. Then the velocity
at the targets: v_inf + the wall term + the periodic Stokeslets of the force-carrying cells
(their own periodic images included). The self-mobility F/(6 pi a) and the RPY pair
correction are the integrator's (cells.step).
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from pathlib import Path
from typing import Callable

import numpy as np

from pbem.bem.pointsums import PointSums, freeze, point_sum_tol
from pbem.cells.rpy import rpy_pair_correction
from pbem.scene import Scene

INV8PI = 1.0 / (8.0 * math.pi)


class CoupledFlow:
    """Velocity of eq. 2.12 at target points for given cell forces (solves eq. 2.11 as needed).

    solver: bem.solver.WallSolver or None (no bodies); wallflow: evaluator of -(1/8pi) int G f dS at
    points (wallflow.WallFlow); sums: a callable (n_src, n_tgt) -> point-sum object with
    evaluate(src, F, tgt, self_index) = sum J^E F (pointsums), for the cells' Stokeslets at
    cells; node_sums: the same for their Stokeslets at the wall nodes (default sums).
    """

    def __init__(self, scene: Scene, solver=None, wallflow=None, sums=None, blobs=None,
                 node_sums=None):
        self.flow = np.asarray(scene.flow, float)
        self.solver = solver
        self.wallflow = wallflow
        self.sums = sums
        # the cells' Stokeslets at the wall nodes (right-hand side of eq. 2.11): part of the
        # walls' response to the cells, summed at its tolerance (quadrature.response_sum_tol)
        self.node_sums = node_sums if node_sums is not None else sums
        self.blobs = blobs  # blobs.BlobCoupling or None (point coupling with the walls)
        self.nodes = solver.mesh.nodes if solver is not None else None
        self.timers: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)

    def velocity(self, tgt: np.ndarray, src: np.ndarray, F: np.ndarray,
                 self_index: np.ndarray | None = None, keys: np.ndarray | None = None,
                 keep: dict | None = None) -> np.ndarray:
        """Return the fluid velocity (P, 3) at tgt (P, 3) with point forces F (M, 3) at src (M, 3).

        self_index (P,): row of src that target p is (its own Stokeslet is left out, its
        periodic images kept), or -1. The self-mobility F/(6 pi a) is the caller's. keys (P,):
        the targets' cell ids, for the memoised near-wall correction (quadrature.cell_reuse).
        keep: a dict that gets this stage's sources, forces, response traction and frozen sums,
        for tracer_velocity at other targets (the same bits as this call's at the same points).
        """
        P, M = len(tgt), len(src)
        u = np.tile(self.flow, (P, 1))
        if self.solver is not None:
            f = self.solver.traction0
            if M:
                t0 = time.perf_counter()
                vn = self.node_sums(M, len(self.nodes)).evaluate(src, F, self.nodes)
                tb = time.perf_counter()
                if self.blobs is not None:
                    vn += self.blobs.at_nodes(src, F)
                t1 = time.perf_counter()
                fc = self.solver.solve(INV8PI * vn)
                f = f + fc
                t2 = time.perf_counter()
                self.timers["cell_wall_s"] += tb - t0
                self.timers["cell_wall_nodes_s"] += tb - t0
                self.timers["cell_wall_blob_s"] += t1 - tb
                self.timers["wall_solve_s"] += t2 - t1
                self.counts["solves"] += 1
            if P:
                t0 = time.perf_counter()
                # the base flow from its prepared grid; the response to the cells, if any, by
                # the (looser) response sum
                wf = self.wallflow
                if M:
                    wall = {} if keep is not None else None
                    u += wf.velocity_with_base(tgt, fc, keys=keys, keep=wall)
                    if keep is not None:
                        keep["wall"] = wall
                else:
                    u += wf.velocity_base(tgt, keys)
                t1 = time.perf_counter()
                if M and self.blobs is not None:
                    # the response to the cells, blob-averaged at the force-carrying targets
                    # (the symmetric pairing with at_nodes; tracers take the point value)
                    car = np.flatnonzero(self_index >= 0) if self_index is not None else np.arange(0)
                    if len(car):
                        u[car] -= INV8PI * self.blobs.at_cells(tgt[car], fc,
                                                           None if keys is None else keys[car])
                t2 = time.perf_counter()
                self.timers["cell_wall_s"] += t1 - t0
                last = wf.last  # the wall flow's own split: local correction, base, response
                self.timers["cell_wall_local_s"] += last.get("local_s", 0.0)
                self.timers["cell_wall_far_s"] += last.get("point_sum_s", 0.0)
                # the far part's two halves: the base flow's prepared grid (real space and
                # gather) and, when cells carry force, the response traction's point sum
                self.timers["cell_wall_far_base_s"] += last.get("base_s", 0.0)
                self.timers["cell_wall_far_response_s"] += last.get("response_s", 0.0)
                self.timers["cell_wall_blob_s"] += t2 - t1
        if keep is not None:
            keep.setdefault("wall", None)
            keep["src"], keep["F"] = np.array(src, float), np.array(F, float)
        if M and P:
            t0 = time.perf_counter()
            if keep is not None:
                keep["cells"] = freeze(self.sums(M, P), src, F)
                u += INV8PI * keep["cells"].evaluate(tgt, self_index)
            else:
                u += INV8PI * self.sums(M, P).evaluate(src, F, tgt, self_index)
            self.timers["cell_cell_s"] += time.perf_counter() - t0
        self.counts["stages"] += 1
        return u

    def tracer_velocity(self, tgt: np.ndarray, kept: list, weights, keys=None,
                        rows=None) -> np.ndarray:
        """Return the velocity (P, 3) at tracers tgt (P, 3) in sum_i w_i (flow of kept stage i).

        kept: velocity's `keep` dicts; weights: w_i summing to 1. Tracers carry no force: no
        solve, and the stages' sums are evaluated with their sources and forces fixed. keys,
        rows: the tracers' ids and their own wallflow.LocalRows. The RPY pair correction is
        the caller's, as in velocity.
        """
        t0 = time.perf_counter()
        P = len(tgt)
        u = np.tile(self.flow, (P, 1))
        if P == 0:
            return u
        if self.solver is not None:
            u += self.wallflow.velocity_tracers(tgt, [k["wall"] for k in kept], weights, keys, rows)
        for k, w in zip(kept, weights):
            if w != 0.0 and k.get("cells") is not None:
                u += (w * INV8PI) * k["cells"].evaluate(tgt, None)
        self.timers["tracers_s"] += time.perf_counter() - t0
        return u



def build_flow(scene: Scene, prefix: str = "", progress: Callable[[str], None] | None = None,
               mesh_dir: Path | None = None):
    """Return (solver or None, CoupledFlow) for a scene: factored wall operator, sums, wall flow."""
    from pbem.bem.solver import build_green, log

    progress = progress or log
    tol = point_sum_tol(scene)
    solver = None
    wallflow = None
    if scene.bodies:
        from pbem.bem.solver import WallSolver, on_root
        from pbem.bem.wallflow import WallFlow

        solver = WallSolver(scene, prefix=prefix, mesh_dir=mesh_dir, progress=progress,
                            condition=False)
        if not on_root(solver):
            progress = lambda msg: None  # noqa: E731 - one voice under mpiexec
        green = solver.green
        win = solver.quad.ewald_window
        sums = PointSums(green, tol, win)
        wtol = solver.quad.wall_sum_tol
        n_q = 3 * solver.mesh.n_elements
        wallflow = WallFlow(solver.mesh, green, solver.quad, PointSums(green, wtol, win)(n_q, 1000),
                            local_ratio=solver.quad.wall_local_ratio)
        base = response = None
        if green.periodic:
            from pbem.bem.spectral import EwaldMeshSum

            # the base traction never changes: its grid is spread and transformed once
            base = EwaldMeshSum(green.box, wtol, n_src_hint=n_q, n_tgt_hint=1000,
                                fixed_sources=True, window=win)
            # the response to the cells changes every stage, and is a small part of the flow; its
            # real space grows with the cells, so its xi is chosen per size class of the cells
            response = PointSums(green, solver.quad.response_sum_tol, win)
        t0 = time.perf_counter()
        wallflow.set_base(solver.traction0, base)
        wallflow.response_sum = response
        if solver.quad.cell_reuse > 0:
            from pbem.bem.wallflow import LocalRows

            wallflow.rows = LocalRows(wallflow, solver.quad.cell_reuse * scene.cells.radius)
        progress(f"wall flow at cells: {n_q} far-field sources, base flow prepared in "
                 f"{time.perf_counter() - t0:.1f} s (wall_sum_tol {wtol:g}, response_sum_tol "
                 f"{solver.quad.response_sum_tol:g})")
    else:
        green = build_green(scene)
        sums = PointSums(green, tol, scene.quad.ewald_window)
    blobs = None
    if solver is not None and solver.quad.cell_blob > 0:
        from pbem.cells.blobs import BlobCoupling

        blobs = BlobCoupling(solver.mesh, solver.quad.cell_blob * scene.mesh_size, scene.box,
                             solver.quad.cell_reuse * scene.cells.radius)
    node_sums = (PointSums(green, solver.quad.response_sum_tol, solver.quad.ewald_window)
                 if solver is not None else None)
    return solver, CoupledFlow(scene, solver, wallflow, sums, blobs, node_sums)



def coupled_mobility(flow: CoupledFlow, pos: np.ndarray, radius: float, box) -> np.ndarray:
    """Return the discrete mobility (3n, 3n) of point forces at pos (n, 3): dv/dF of eq. 2.12.

    Column 3j+c is the velocity change of every cell for a unit force on cell j along c:
    self-mobility, the periodic Stokeslets made RPY at short range and the walls' response (one
    solve of eq. 2.11 each, so 3n solves). The exact Stokes mobility is symmetric positive
    definite; this one's asymmetry and negative eigenvalues measure how well the mesh
    resolves cells near the walls (docs/journal.md, "Dense clusters").
    """
    pos = np.asarray(pos, float).reshape(-1, 3)
    n = len(pos)
    mobility = 1.0 / (6.0 * math.pi * radius)
    M = np.zeros((3 * n, 3 * n))
    # every cell is a force carrier (zero force but in column j), as bonded cells are in
    # a run; the reference with no force takes the same path (solve, full wall sum)
    where = np.arange(n)
    rest = flow.velocity(pos, pos, np.zeros((n, 3)), where)
    for j in range(n):
        for c in range(3):
            F = np.zeros((n, 3))
            F[j, c] = 1.0
            v = flow.velocity(pos, pos, F, where) - rest
            v += rpy_pair_correction(pos, pos, F, where, radius, box)
            v[j] += mobility * F[j]
            M[:, 3 * j + c] = v.reshape(-1)
    return M


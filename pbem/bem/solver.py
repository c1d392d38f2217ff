"""User-facing pipeline: scene -> mesh -> Green's function -> PETSc operator -> tractions.

Each stage is built only when the scene needs it: no Ewald set-up for an unbounded scene,
no mesh, operator or PETSc for a scene without bodies.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pbem.bem.mesh import SurfaceMesh
from pbem.parameters import QuadratureParams
from pbem.scene import Scene


def default_mesh_dir() -> Path:
    """Return the mesh cache folder: $PBEM_MESH_DIR, else ./meshes."""
    import os

    return Path(os.environ.get("PBEM_MESH_DIR", "meshes"))


def log(msg: str) -> None:
    """Print one progress line to stderr (stdout stays clean for data)."""
    print(f"pbem: {msg}", file=sys.stderr, flush=True)


def _quiet(msg: str) -> None:
    pass


def build_green(scene: Scene, max_diameter: float = 0.0):
    """Return the Green's function the scene needs (free space, or Ewald for a box).

    The remainder table must reach every quadrature point of the nearest image of an
    element, i.e. half a box plus an element diameter beyond the origin.
    """
    from pbem.bem.greens import make_green

    if scene.box is None:
        return make_green(None)
    e = scene.ewald
    margin = min(max(0.125 * min(scene.box), 1.25 * max_diameter), 0.45 * min(scene.box))
    return make_green(scene.box, tol=e.tol, xi=e.xi, images=e.images, margin=margin)


def build_mesh(scene: Scene, cache_dir: Path | None = None, stats: dict | None = None) -> SurfaceMesh:
    """Mesh every body of the scene (cached under cache_dir), corner-graded if the scene asks."""
    from pbem.bem.geometry import build_mesh as _build

    return _build(scene.bodies, scene.box, scene.mesh_size,
                  cache_dir or default_mesh_dir(), stats=stats,
                  corner_size=scene.mesh_corner_size,
                  corner_distance=scene.mesh_corner_distance)


def null_space_constraints(mesh: SurfaceMesh) -> list[tuple[np.ndarray, np.ndarray]]:
    """Return (u, w) pairs, one per closed body: w.f = integral of f.n over it, u = its normals.

    A uniform normal traction on a closed surface (a z-spanning tube included) produces no
    velocity, so the first-kind operator has the nodal normal field in its null space.
    """
    n = mesh.n_nodes
    out = []
    nn = mesh.nodal_normals()
    nb = mesh.node_body
    na = mesh.normals_area / 2.0  # n_e * A_e
    for b, closed in enumerate(mesh.body_closed):
        if not closed:
            continue
        w = np.zeros((n, 3))
        sel = mesh.body == b
        for k in range(3):
            np.add.at(w, mesh.tris[sel, k], na[sel] / 3.0)
        u = np.where((nb == b)[:, None], nn, 0.0)
        out.append((u.reshape(-1), w.reshape(-1)))
    return out


class _Progress:
    """Report the fraction done and an ETA every few seconds of a long loop."""

    def __init__(self, progress: Callable[[str], None], what: str, every_s: float = 5.0):
        self.progress, self.what, self.every_s = progress, what, every_s
        self.reset(0)

    def reset(self, total: int, quiet: bool = False) -> None:
        self.total, self.done, self.quiet = total, 0, quiet
        self.t0 = self.last = time.perf_counter()

    def advance(self, k: int) -> None:
        self.done += k
        now = time.perf_counter()
        if self.quiet or self.total <= 0 or now - self.last < self.every_s or self.done >= self.total:
            return
        self.last = now
        frac = self.done / self.total
        eta = (now - self.t0) * (1 - frac) / max(frac, 1e-12)
        self.progress(f"{self.what} {100 * frac:.0f}% ({self.done}/{self.total} rows of nodes), "
                      f"ETA {eta:.0f} s")


@dataclass
class Solution:
    """A solved scene: wall tractions and everything needed to evaluate the flow."""

    scene: Scene
    mesh: SurfaceMesh | None
    green: Any
    traction: np.ndarray            # (N, 3) fluid traction on the wall, mu U / a
    forces: np.ndarray              # (n_bodies, 3) force of the fluid on each body, mu a U
    quad: QuadratureParams = field(default_factory=QuadratureParams)
    info: dict[str, Any] = field(default_factory=dict)

    def velocity(self, points: np.ndarray) -> np.ndarray:
        """Return the fluid velocity (P, 3) at points (P, 3) from eq. 2.1."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        v = np.tile(np.asarray(self.scene.flow, float), (len(pts), 1))
        if self.mesh is None or self.mesh.n_nodes == 0:
            return v
        from pbem.bem.kernels import velocity

        return v + velocity(pts, self.mesh, self.traction, self.green, self.quad,
                            remainder=self.quad.remainder)


class WallSolver:
    """The factored wall operator of a scene, kept for many right-hand sides (eq. 2.11).

    Owns PETSc objects: call destroy() (or use it as a context manager). The base traction
    `traction0` (N, 3) solves the scene's background flow; `solve(rhs)` returns the traction
    for any other wall velocity rhs (N, 3) reusing the LU factors (only the right-hand side
    changes from one time step to the next).
    """

    def __init__(self, scene: Scene, *, quad: QuadratureParams | None = None, prefix: str = "",
                 mesh_dir: Path | None = None, progress: Callable[[str], None] = log,
                 condition: bool = True):
        from pbem.bem.petsc import WallOperator, petsc_module, mean_diagonal

        self.scene = scene
        self.quad = quad = quad or scene.quad
        t0 = time.perf_counter()
        timings = {"mesh_s": 0.0, "assemble_s": 0.0, "factor_s": 0.0, "solve_s": 0.0}
        self.info: dict[str, Any] = {"operator": None, "ewald": None, "ranks": 1}
        self.op = None
        if petsc_module().COMM_WORLD.getRank() != 0:
            progress = _quiet  # one voice under mpiexec
        self.progress = progress
        stats: dict[str, Any] = {}
        ta = time.perf_counter()
        mesh = self.mesh = _mesh_on_rank0_first(scene, mesh_dir, stats)
        timings["mesh_s"] = time.perf_counter() - ta
        progress(f"mesh: {mesh.n_nodes} nodes, {mesh.n_elements} triangles "
                 f"({stats.get('cache_hits', 0)} from cache) in {timings['mesh_s']:.1f} s")
        self.info["mesh"] = {"nodes": mesh.n_nodes, "elements": mesh.n_elements,
                             "size": scene.mesh_size,
                             **{k: v for k, v in stats.items() if k != "mesh_s"}}
        tg = time.perf_counter()
        green = self.green = build_green(scene, float(mesh.diameters.max()))
        if green.periodic:
            self.info["ewald"] = (green.describe() if hasattr(green, "describe")
                                  else green.params.to_dict())
            e = self.info["ewald"]
            tab = e.get("table") or {}
            what = (f"remainder {tab.get('interpolation')} {tab.get('shape') or ''} "
                    f"({tab.get('bytes', 0) / 2**20:.0f} MiB, error {tab.get('max_error_estimate', 0):.1e})"
                    if tab else f"xi {e.get('xi')}")
            head = (f"images {e.get('images')}" if e.get("mode") == "paper" else f"tol {e.get('tol')}")
            progress(f"Ewald: {head}, xi {e.get('xi', 0):.3g}, {what} "
                     f"({time.perf_counter() - tg:.1f} s; all of it in summary.json's ewald)")
        timings["green_s"] = time.perf_counter() - tg

        from pbem.bem.kernels import assemble_rows

        ticker = _Progress(progress, "assembly")

        def fill(i0: int, i1: int, out: np.ndarray) -> None:
            assemble_rows(mesh, green, quad, i0, i1, out, remainder=quad.remainder)
            ticker.advance(i1 - i0)

        # u_c scaled like the operator's diagonal keeps the augmented matrix's conditioning
        scale = mean_diagonal(mesh.n_nodes, fill)
        cons = [(scale * u, w) for u, w in null_space_constraints(mesh)]
        op = self.op = WallOperator(mesh.n_nodes, fill, constraints=cons, prefix=prefix)
        lo, hi = op.node_range
        ticker.reset(hi - lo, quiet=op.comm.getRank() != 0)
        try:
            progress(f"assembling the {3 * mesh.n_nodes}x{3 * mesh.n_nodes} wall operator "
                     f"on {op.ranks} rank(s)")
            op.assemble()
            n = op.n
            progress(f"factoring ({op.mat_type}, 2/3 n^3 = {2 * n ** 3 / 3e9:.0f} GF: "
                     f"~{2 * n ** 3 / 3e11:.0f} s at 100 GF/s)")
            op.factor()
            rhs = np.tile(np.asarray(scene.flow, float), mesh.n_nodes)
            x = op.solve(rhs)
            desc = _solver_description(op)  # iterations of this solve, not the estimate's
            timings.update({k: float(v) for k, v in op.timings.items() if k in timings})
            cond = None
            if condition:
                tc = time.perf_counter()
                cond = float(op.condition_estimate())  # ~10 more solves; timed on its own
                timings["condition_s"] = time.perf_counter() - tc
            self.info["operator"] = {"n": op.n, "mat_type": op.mat_type,
                                     "condition_estimate": cond, **desc}
            self.info["ranks"] = op.ranks
            self.info["rank"] = op.comm.getRank()
        except BaseException:
            self.destroy()
            raise
        self.traction0 = x.reshape(-1, 3)
        self.forces0 = mesh.integrate(self.traction0)
        timings["total_s"] = time.perf_counter() - t0
        self.info["timings"] = timings
        self.n_solves = 0
        self.solve_s = 0.0

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """Return the traction (N, 3) whose single layer equals the wall velocity rhs (N, 3)."""
        t0 = time.perf_counter()
        x = self.op.solve(np.ascontiguousarray(rhs, dtype=float).reshape(-1))
        self.solve_s += time.perf_counter() - t0
        self.n_solves += 1
        return x.reshape(-1, 3)

    def solution(self) -> "Solution":
        """Return the background-flow Solution (tractions, body forces) of this solver."""
        return Solution(self.scene, self.mesh, self.green, self.traction0, self.forces0,
                        self.quad, self.info)

    def destroy(self) -> None:
        """Destroy the PETSc objects (collective); calling it again does nothing."""
        if self.op is not None:
            self.op.destroy()
            self.op = None

    def __enter__(self) -> "WallSolver":
        return self

    def __exit__(self, *exc) -> None:
        self.destroy()


def solve_scene(scene: Scene, *, quad: QuadratureParams | None = None, prefix: str = "",
                mesh_dir: Path | None = None, progress: Callable[[str], None] = log) -> Solution:
    """Solve the wall tractions of a scene for its background flow (eqs 2.1, 2.11)."""
    quad = quad or scene.quad
    if not scene.bodies:
        progress("no bodies: the flow is the background flow; nothing to mesh or solve")
        info = {"operator": None, "ewald": None, "ranks": 1,
                "timings": {"mesh_s": 0.0, "assemble_s": 0.0, "factor_s": 0.0, "solve_s": 0.0,
                            "total_s": 0.0},
                "mesh": {"nodes": 0, "elements": 0}}
        return Solution(scene, None, None, np.zeros((0, 3)), np.zeros((0, 3)), quad, info)
    with WallSolver(scene, quad=quad, prefix=prefix, mesh_dir=mesh_dir, progress=progress) as ws:
        return ws.solution()


def _solver_description(op) -> dict[str, Any]:
    """Return the KSP/PC configuration that actually ran (after PETSc options)."""
    ksp = op.ksp
    pc = ksp.getPC()
    d = {"ksp_type": ksp.getType(), "pc_type": pc.getType(),
         "iterations": int(ksp.getIterationNumber())}
    if pc.getType() == "lu":
        try:
            d["factor_solver_type"] = pc.getFactorSolverType()
        except Exception:  # not every PETSc build answers before/after setup
            pass
    return d


def _mesh_on_rank0_first(scene: Scene, mesh_dir, stats) -> SurfaceMesh:
    """Mesh on rank 0 first (it fills the cache), then on the other ranks (cache hits)."""
    from pbem.bem.petsc import petsc_module  # petsc4py is imported in the operator module only

    comm = petsc_module().COMM_WORLD
    if comm.getSize() == 1:
        return build_mesh(scene, mesh_dir, stats)
    mesh = build_mesh(scene, mesh_dir, stats) if comm.getRank() == 0 else None
    comm.barrier()
    if comm.getRank() != 0:
        mesh = build_mesh(scene, mesh_dir, stats)
    return mesh


def plane_grid(sol: Solution, z0: float, spacing: float | None = None):
    """Return (x (nx,), y (ny,), points (ny*nx, 3)) covering the plane z = z0 of the scene."""
    h = spacing or min(1.0, sol.scene.mesh_size)
    if sol.scene.box is not None:
        lo, hi = np.zeros(2), np.asarray(sol.scene.box[:2], float)
    else:
        v = sol.mesh.nodes[:, :2]
        c, ext = 0.5 * (v.min(0) + v.max(0)), (v.max(0) - v.min(0))
        lo, hi = c - 1.5 * ext, c + 1.5 * ext
    nx, ny = (np.maximum(2, np.ceil((hi - lo) / h)).astype(int) + 1)
    x, y = np.linspace(lo[0], hi[0], nx), np.linspace(lo[1], hi[1], ny)
    X, Y = np.meshgrid(x, y)
    return x, y, np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z0)])


def on_root(obj) -> bool:
    """Return True on MPI rank 0, or without MPI; obj: a WallSolver, a Solution or None (no walls)."""
    return obj is None or obj.info.get("rank", 0) == 0


def summary_dict(sol: Solution) -> dict[str, Any]:
    """Return the summary.json contract for a solution."""
    bodies = []
    for i, b in enumerate(sol.scene.bodies):
        bodies.append({"name": b.name, "kind": b.kind,
                       "force": [float(v) for v in sol.forces[i]] if len(sol.forces) else [0, 0, 0]})
    return {
        "pbem_version": __import__("pbem").__version__,
        "units": "lengths a, velocity U, force mu*a*U, traction mu*U/a",
        "bodies": bodies,
        "mesh": sol.info.get("mesh"),
        "operator": sol.info.get("operator"),
        "ewald": sol.info.get("ewald"),
        "quadrature": __import__("dataclasses").asdict(sol.quad),
        "flow": list(sol.scene.flow),
        "box": list(sol.scene.box) if sol.scene.box else None,
        "timings": sol.info.get("timings"),
        "ranks": sol.info.get("ranks", 1),
    }

"""The wall-adherent cells at t = 0: a file, or the Appendix A.1 pre-run (cached by scene hash)."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Callable

import numpy as np

from pbem.cells import model as C
from pbem.cells.dynamics import Dynamics
from pbem.cells.flow import CoupledFlow
from pbem.cells.state import RunState
from pbem.errors import InputError
from pbem.scene import Scene
from pbem.sim.progress import Progress


def wall_cells(scene: Scene, flow: CoupledFlow, progress: Callable[[str], None],
               cache_dir: Path) -> tuple[np.ndarray | None, str]:
    """Return (positions (k, 3) of the wall-adherent cells, where they came from)."""
    cs = scene.cells
    if cs.wall_adherent_file is not None:
        p = read_cell_file(cs.wall_adherent_file)
        return p, str(cs.wall_adherent_file)
    if not cs.wall_adherent:
        return None, "none"
    path = cache_path(scene, cache_dir)
    if path.is_file():
        progress(f"wall-adherent cells: {path} (cached)")
        return read_cell_file(path), str(path)
    p = generate_wall_cells(scene, flow, progress)
    cache_dir.mkdir(parents=True, exist_ok=True)
    write_cell_file(path, p, f"{cs.wall_adherent} wall-adherent cells (Appendix A.1), scene "
                             f"hash {path.stem.split('-', 1)[1]}")
    return p, str(path)


def cache_path(scene: Scene, cache_dir: Path) -> Path:
    """Return the file cache_dir/wallcells-HASH.csv of the scene's A.1 pre-run (the hash of what it depends on)."""
    cs = scene.cells
    key = {k: scene.raw.get(k) for k in ("domain", "ewald", "mesh", "quadrature", "bodies")}
    # the pre-run's tracers do not memoise the near-wall correction (Integrator.hydro); the
    # window changes its sums within their tolerance only, so the cached (committed) cells of
    # the Gaussian era stay the initial state of every run
    quad = {k: v for k, v in (key["quadrature"] or {}).items() if k not in ("cell_reuse", "ewald_window")}
    key["quadrature"] = quad or None
    key["cells"] = {"radius": cs.radius, "influx_rate": cs.influx_rate, "seed": cs.seed,
                    "wall_adherent": cs.wall_adherent}
    key["r_ad_wall"] = scene.adhesion.r_ad_wall
    key["time"] = [cs.wall_adherent_dt or scene.time.dt, scene.time.scheme]
    h = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:20]
    return cache_dir / f"wallcells-{h}.csv"


def generate_wall_cells(scene: Scene, flow: CoupledFlow, progress) -> np.ndarray:
    """Run the Appendix A.1 procedure: flowing cells stick within r_ad_wall of a wall, no bonds."""
    n_target = scene.cells.wall_adherent
    dt = scene.cells.wall_adherent_dt or scene.time.dt
    dyn = Dynamics(scene, flow, wall_adhesion=True, dt=dt)
    st = RunState(0, C.CellSet(), C.BondSet(),
                  np.random.default_rng([scene.cells.seed, 1]))  # its own stream
    dyn.step_events.influx(st)
    t_max = 50.0 * scene.box[0] / max(abs(scene.flow[0]), 1e-12)
    n_max = int(math.ceil(t_max / dt))
    progress(f"wall-adherent cells: Appendix A.1 pre-run until {n_target} stick "
             f"(r_ad_wall = {scene.adhesion.r_ad_wall:g})")
    bar = Progress(progress, n_target, "A.1")  # progress counts stuck cells
    while st.step < n_max:
        dyn.integrator.advance(st)
        st.step += 1
        dyn.events(st)
        n_wall = int((st.cells.state == C.WALL).sum())
        bar.update(min(n_wall, n_target), f"t={dyn.scene.time.at(st.step):.1f} wall {n_wall}/{n_target} "
                                          f"cells {st.cells.n}")
        if n_wall >= n_target:
            break
    bar.close()
    wall = st.cells.state == C.WALL
    if wall.sum() < n_target:
        raise InputError("cells.wall_adherent", f"only {int(wall.sum())} of {n_target} cells "
                                                f"stuck to a wall by t = {t_max:g}")
    return st.cells.pos[np.flatnonzero(wall)[:n_target]]


def read_cell_file(path: Path) -> np.ndarray:
    """Read cell centres (k, 3) from a text file of x y z rows ('#' comments, commas allowed)."""
    try:
        txt = Path(path).read_text().replace(",", " ")
        rows = [ln.split("#")[0].split() for ln in txt.splitlines()]
        p = np.array([[float(v) for v in r] for r in rows if r], float).reshape(-1, 3)
    except (ValueError, OSError) as e:
        raise InputError("cells.wall_adherent_file", f"{path}: not rows of x y z ({e})") from None
    return p


def write_cell_file(path: Path, p: np.ndarray, comment: str) -> None:
    """Write cell centres (k, 3) as a CSV that read_cell_file reads back exactly."""
    from pbem.output.files import write_text

    lines = [f"# {comment}", "# x, y, z (units of a)"]
    lines += [f"{x!r}, {y!r}, {z!r}" for x, y, z in np.asarray(p, float)]
    write_text(Path(path), "\n".join(lines) + "\n")


"""Ready-made scenes: the paper's pillar array (its §2.4 geometry, §3.1 run) and a dense test cluster."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pbem.errors import InputError
from pbem.parameters import EWALD_TOL
from pbem.scene import TimeSpec


# --------------------------------------------------------------------------- test scenes

def cluster_scene_raw(n: int = 40, radius: float = 1.5, k: float = 100.0, c: float = 1000.0,
                      dt: float = 0.05, tol: float = 0.2, t_end: float = 2.0, seed: int = 2,
                      every: float | None = None, checkpoint_every: float | None = None,
                      cluster_radius: float = TimeSpec.cluster_radius) -> dict:
    """Return a dense cluster scene (raw dict): n free cells within radius (a) of a wall cell.

    Unbounded, uniform flow U = 1, every pair within r_ad = 3a bonds after the first step. The
    cluster's collective mobility is ~n times a cell's own: the stiff case of the paper run's
    clogged gaps at t* ~ 537 in miniature (docs/dynamics.md, "Adaptive sub-steps").
    """
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p *= (radius * rng.random(n) ** (1 / 3) / np.linalg.norm(p, axis=1))[:, None]
    place = [{"position": [0.0, 0.0, 0.0], "state": "wall"}]
    place += [{"position": [float(v) for v in q], "state": "free"} for q in p]
    return {"domain": {"flow": [1.0, 0.0, 0.0]}, "cells": {"radius": 1.0, "place": place},
            "adhesion": {"k": k, "c": c, "r_ad": 3.0, "r_det": 1e3},
            "time": {"t_end": t_end, "dt": dt, "tol": tol, "cluster_radius": cluster_radius},
            "output": {"every": every or t_end, "checkpoint_every": checkpoint_every or t_end}}


# --------------------------------------------------------------------------- paper scene

# Our reading of Fig. 1: rows of two 15a pillars, 10a gaps, rows spanning x in [20a, 85a]
# so that 90a remain downstream of the third row (the paper's l_st max = 90a).
PAPER_BOX = (175.0, 50.0, 50.0)
PAPER_SIDE = 15.0
PAPER_ROWS_X = (27.5, 52.5, 77.5)
# Target edge length that reproduces the paper's ~1920 triangles per 15 x 15 x 50 square
# pillar (paper section 2.4). Calibration, gmsh 4.15.2, Frontal-Delaunay, the six paper
# pillars (triangles per pillar; merged nodes = triangles / 2 on the periodic tube):
#   size 1.85 -> 2320; 1.875-1.92 -> 2092-2130; 1.925-1.97 -> 1918-1932; 2.0 -> 1860-1864.
# The count moves in jumps (number of segments on the rims and vertical edges), so the
# value sits in the middle of the ~1920 plateau, where round-off cannot tip it over a jump.
PAPER_MESH_SIZE = 1.95


def paper_bodies(layout: str = "staggered") -> list[dict[str, Any]]:
    """Return the six square pillars of the paper (layout 'staggered' or 'aligned')."""
    if layout not in ("staggered", "aligned"):
        raise InputError("layout", f"must be 'staggered' or 'aligned', got {layout!r}")
    out = []
    for r, x in enumerate(PAPER_ROWS_X):
        shift = 12.5 if (layout == "staggered" and r == 1) else 0.0
        for c, y in enumerate((12.5, 37.5)):
            yy = (y + shift) % PAPER_BOX[1]
            out.append({"kind": "pillar", "name": f"row{r + 1}_{c + 1}", "section": "square",
                        "center": [x, yy], "side": PAPER_SIDE})
    return out


# the time stepping of the §3.1 scene (`pbem scene paper --step`): "record" is the run of
# record's (rk2, dt 0.05); "fast" is rk2 with RKC2 bond steps at dt 0.5 under time.tol, the
# cluster gain over the wall distance, bonds along the step's paths and the near-wall and
# blob memo, ~13x the record's rate at its statistics (docs/journal.md, 2026-12-22)
PAPER_STEPS = {
    "record": ["[time]", "t_end = 1600.0", "dt = 0.05", 'scheme = "rk2"',
               "cluster_radius = 4.0          # the clogged gaps' dense clusters (docs/dynamics.md)"],
    "fast": ["[quadrature]", "cell_reuse = 0.1              # near-wall and blob rows kept per 0.1a cube",
             "", "[time]", "t_end = 1600.0",
             "dt = 0.5                      # the largest step; time.tol halves it where needed",
             'scheme = "rk2"', 'local = "rkc"                 # the bonds by RKC2 steps',
             "local_stages = 64", "tol = 0.5",
             "cluster_radius = 4.0          # the clogged gaps' dense clusters (docs/dynamics.md)",
             "cluster_radius_max = 8.0      # over the wall distance for cells in open flow",
             "swept_bonds = true            # bonds along the step's paths, not only at its end"],
}


# the cells' own point sums at the full resolution: ewald.tol there is 1e-6 for the wall
# operator, which they would inherit; 1e-4, the coarse scene's, costs 0.44x per evaluation on
# the record's t* 1600 state at 2.1e-3 U of error, below the near-wall memo's 2e-2 U
# (benchmarks/cell_sum_tol.py, docs/accuracy.md)
PAPER_CELL_SUM_TOL = 1e-4


def _with_cell_sum_tol(step_lines: list, variant: str) -> list:
    """Return the step's scene lines with quadrature.cell_sum_tol = PAPER_CELL_SUM_TOL for the full variant."""
    if variant != "full":
        return list(step_lines)
    line = f"cell_sum_tol = {PAPER_CELL_SUM_TOL:g}          # the cells' sums as in the coarse scene (docs/accuracy.md)"
    if "[quadrature]" in step_lines:
        i = step_lines.index("[quadrature]") + 1
        return [*step_lines[:i], line, *step_lines[i:]]
    return ["[quadrature]", line, "", *step_lines]


# cells per unit time through the whole inlet: the reading under which the streamer grows,
# reaches the outlet and dissociates again and again (Fig. 3b); at 4, the run of record's,
# the network clogs the gaps after t* ~750 (issue 22; docs/journal.md, 2026-12-23)
PAPER_INFLUX = 2.0


def paper_scene_toml(layout: str = "staggered", variant: str = "coarse", cells: bool = True,
                     step: str = "record", influx: float = PAPER_INFLUX) -> str:
    """Return the paper's scene (§2.1, with §3.1's cells unless cells=False) as TOML text.

    variant 'full' is the paper's resolution; step: PAPER_STEPS' time stepping of the cells;
    influx: cells per unit time through the inlet (the A.1 pre-run's too, as in the paper).
    """

    if variant not in ("coarse", "full"):
        raise InputError("variant", f"must be 'coarse' or 'full', got {variant!r}")
    if step not in PAPER_STEPS:
        raise InputError("step", f"must be one of {', '.join(PAPER_STEPS)}, got {step!r}")
    if isinstance(influx, bool) or not (isinstance(influx, (int, float)) and math.isfinite(influx) and influx > 0):
        raise InputError("influx", f"must be a positive number of cells per unit time, got {influx!r}")
    size, tol = (PAPER_MESH_SIZE, EWALD_TOL) if variant == "full" else (3.0, 1e-4)
    lines = [
        f"# The paper's pillar array (seed paper §2.1, Fig. 1), layout = {layout!r}, variant = {variant!r}.",
        "# Six square pillars 15a x 15a, 10a gaps, three rows spanning x in [20a, 85a];",
        "# the staggered layout shifts the middle row by half a pitch in y (docs/scene.md).",
        "[domain]",
        f"box = [{PAPER_BOX[0]}, {PAPER_BOX[1]}, {PAPER_BOX[2]}]",
        "flow = [1.0, 0.0, 0.0]",
        "",
        "[ewald]",
        f"tol = {tol:g}",
        "",
        "[mesh]",
        f"size = {size}" + ("   # the paper's resolution, ~1920 triangles per pillar" if variant == "full"
                             else "   # coarse; `pbem scene paper --variant full` for the paper's"),
    ]
    for b in paper_bodies(layout):
        lines += ["", "[[bodies]]", f'kind = "pillar"', f'name = "{b["name"]}"',
                  f'section = "square"', f"center = [{b['center'][0]}, {b['center'][1]}]",
                  f"side = {b['side']}"]
    if not cells:
        return "\n".join(lines) + "\n"
    lines += [
        "",
        "# §3.1: the run of Figs 2-3 (docs/dynamics.md gives our readings of the paper)",
        "[cells]",
        "radius = 1.0",
        f"influx_rate = {float(influx)!r}" + " " * max(1, 16 - len(repr(float(influx))))
        + "# cells per unit time through the whole inlet x = 0 (docs/dynamics.md)",
        "seed = 1",
        "wall_adherent = 100           # Appendix A.1 pre-run at the same influx, cached in the mesh folder",
        "wall_adherent_dt = 0.25       # its time step: tracers in the steady base flow",
        "",
        "[adhesion]",
        "k = 100.0                     # k* = k / (mu U)",
        "c = 1000.0                    # c* = c / (mu a)",
        "r_ad = 3.0",
        "r_det = 12.0",
        "r_ad_wall = 1.0               # Appendix A.1",
        "",
        *_with_cell_sum_tol(PAPER_STEPS[step], variant),
        "",
        "[output]",
        "every = 1.0                   # snapshot and series interval (t*)",
        "checkpoint_every = 50.0",
        "# average_from = t_end / 4 by default: time averages over [400, 1600], growth excluded",
    ]
    return "\n".join(lines) + "\n"

"""Wall part of a cell's self-mobility near a pillar face: point vs blob coupling against a fine mesh.

Usage: .venv/bin/python benchmarks/near_wall_mobility.py [--sizes 3,2] [--blobs 0,0.5,1]
                                                         [--ref 0.75] [--d 1,1.5,2,3,4,6]

One cell at distance d from the middle of the downstream face of a 15a square pillar in a
40 x 40 x 20 periodic box. W = M - M_nowalls (the walls' part of its 3x3 mobility, from
Dynamics.coupled_mobility) normal (n) and parallel (t) to the face, in units of the
self-mobility 1/(6 pi a). Reference: point coupling on a mesh of size --ref (resolved for
d >= 2 ref); Blake's image system for an infinite plane, -9/(8d) normal and -9/(16d)
parallel, beside it. Errors are |W - W_ref| / (6 pi a)^-1.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def wall_part(size: float, blob: float, ds, cache: Path) -> np.ndarray:
    """Return (len(ds), 2): normal and parallel wall mobility for each distance."""
    from pbem.cells.dynamics import Dynamics
    from pbem.scene import parse_scene
    from pbem.cells.flow import build_flow

    raw = {"domain": {"box": [40.0, 40.0, 20.0], "flow": [0.0, 0.0, 0.0]},
           "mesh": {"size": size}, "ewald": {"tol": 1e-5},
           "quadrature": {"cell_blob": blob},
           "bodies": [{"kind": "pillar", "name": "p", "section": "square",
                       "center": [20.0, 20.0], "side": 15.0}],
           "cells": {"radius": 1.0},
           "adhesion": {"k": 1.0, "c": 1.0, "r_ad": 1.0, "r_det": 2.0},
           "time": {"t_end": 1.0, "dt": 0.5}, "output": {"every": 1.0, "checkpoint_every": 1.0}}
    sc = parse_scene(raw)
    solver, flow = build_flow(sc, progress=lambda m: None, mesh_dir=cache)
    free = dict(raw)
    free.pop("bodies"), free.pop("mesh"), free.pop("quadrature")
    sc0 = parse_scene(free)
    _, flow0 = build_flow(sc0, progress=lambda m: None)
    out = []
    try:
        dyn, dyn0 = Dynamics(sc, flow), Dynamics(sc0, flow0)
        for d in ds:
            x = np.array([[27.5 + d, 20.0, 10.0]])
            W = dyn.coupled_mobility(x) - dyn0.coupled_mobility(x)
            out.append([W[0, 0], 0.5 * (W[1, 1] + W[2, 2])])
    finally:
        solver.destroy()
    return np.array(out) * 6.0 * math.pi


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="3,2")
    ap.add_argument("--blobs", default="0,0.5,1")
    ap.add_argument("--ref", type=float, default=0.75)
    ap.add_argument("--d", default="1,1.5,2,3,4,6")
    args = ap.parse_args()
    ds = [float(v) for v in args.d.split(",")]
    cache = Path(os.environ.get("PBEM_MESH_DIR", Path(__file__).resolve().parent.parent / "meshes"))
    t0 = time.perf_counter()
    ref = wall_part(args.ref, 0.0, ds, cache)
    print(f"# near_wall_mobility.py  {time.strftime('%Y-%m-%d %H:%M')}  {platform.node()}  "
          f"{os.cpu_count()} cores")
    print(f"# wall part of the self-mobility / (1/(6 pi a)); reference: point coupling, mesh.size {args.ref}")
    print(f"{'d':>5} {'Blake n':>8} {'Blake t':>8} {'ref n':>8} {'ref t':>8}")
    for d, r in zip(ds, ref):
        print(f"{d:5.2f} {-9 / (8 * d):8.3f} {-9 / (16 * d):8.3f} {r[0]:8.3f} {r[1]:8.3f}")
    print(f"# error |W - W_ref| (normal, parallel) for mesh.size h and quadrature.cell_blob")
    print(f"{'h':>4} {'blob':>5} " + " ".join(f"{'d=' + format(d, 'g'):>13}" for d in ds))
    for h in [float(v) for v in args.sizes.split(",")]:
        for b in [float(v) for v in args.blobs.split(",")]:
            w = wall_part(h, b, ds, cache)
            err = np.abs(w - ref)
            print(f"{h:4.1f} {b:5.2f} " + " ".join(f"{e[0]:6.3f},{e[1]:6.3f}" for e in err))
    print(f"# {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()

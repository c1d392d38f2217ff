"""Stepping time per unit t* on the run of record's own states: this code against an older checkout.

Usage: .venv/bin/python benchmarks/rate_vs_base.py --base ../base [--t 400,800,1600] [--span 2]
           [--new "time.scheme=ros2 time.dt=0.2 quadrature.cell_reuse=0.05"] [--old ""] [--repeat 1]

--base: a `git worktree` of the older commit (e.g. `git worktree add ../base 3eabbb9`, issue 19's
baseline); it is imported in a child process of its own. For each --t, the snapshot of
run/progress/streamers-coarse-influx4.h5 nearest it is continued --span t* by each code (this one with
the --new overrides, the old one with --old; bond events, influx and outflow as in a run), in
alternating child processes, --repeat times each. Prints the seconds of stepping per unit t*
(set-up excluded) and their ratio old / new, with l_st-like counts at the end (cells, bonds).
Times are of whole child runs on whatever else the machine runs: state both in the same sitting.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CHILD = r'''
import json, sys, time
sys.path.insert(0, {path!r})
import numpy as np
new = {new!r}
if new:
    from pbem.cells import model as C
    from pbem.cells.dynamics import Dynamics
    from pbem.cells.flow import build_flow
    from pbem.cells.state import RunState
    from pbem.output.runfile import nearest_snapshot, read_snapshot, scene_of
    from pbem.scene import override, parse_value
else:
    from pbem import cells as C
    from pbem.dynamics import Dynamics, RunState
    from pbem.simulation import build_flow
    from pbem.figures import _scene_of as scene_of, nearest_snapshot
    from pbem.runio import read_snapshot
    from pbem.scene import override, parse_value
src = {src!r}
base = scene_of(src)
snap = read_snapshot(src, nearest_snapshot(src, {t!r}))
t0 = float(snap.t)
s = base
for kv in {sets!r}:
    k, v = kv.split("=", 1)
    s = override(s, k, parse_value(v))
s = override(s, "time.t_end", t0 + {span!r})
s = override(s, "output.average_from", 0.0)
dt = s.time.dt
L = snap.extra_bonds["length"] - snap.extra_bonds["tension"] / base.adhesion.k
cells = C.CellSet(snap.ids.astype(np.int64), snap.positions.astype(float).copy(),
                  snap.states.astype(np.int8), int(snap.ids.max()) + 1)
bonds = C.BondSet(snap.bonds.astype(np.int64).reshape(-1, 2), L.copy(), np.zeros(len(L)))
st = RunState(int(round(t0 / dt)), cells, bonds, np.random.default_rng(7),
              n_entered=int(np.floor(t0 * base.cells.influx_rate + 1e-9)) + 1,
              connected=snap.ids[snap.extra_cells["connected"] > 0].astype(np.int64))
solver, flow = build_flow(s, progress=lambda m: None)
dyn = Dynamics(s, flow)
step = (lambda: dyn.integrator.advance(st)) if new else (lambda: dyn.advance(st))
step(); st.step += 1; dyn.events(st)  # warm-up: compiles, fills the sums' plans
n = int(round((t0 + {span!r}) / dt)) - st.step
tt = time.perf_counter()
for _ in range(n):
    step(); st.step += 1; dyn.events(st)
sec = time.perf_counter() - tt
print(json.dumps({{"t": t0, "steps": n, "seconds": sec, "per_t": sec / (n * dt), "cells": int(st.cells.n),
                  "bonds": int(st.bonds.m)}}))
if solver is not None:
    solver.destroy()
'''


def child(path: Path, new: bool, t: float, span: float, sets: list[str]) -> dict:
    code = CHILD.format(path=str(path), new=new, src=str(ROOT / "run" / "progress" / "streamers-coarse-influx4.h5"),
                        t=t, span=span, sets=sets)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if out.returncode:
        sys.exit(f"rate_vs_base: the {'new' if new else 'old'} code failed at t = {t:g}:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True)
    ap.add_argument("--t", default="400,800,1600")
    ap.add_argument("--span", type=float, default=2.0)
    ap.add_argument("--new", default="time.scheme=ros2 time.dt=0.2 quadrature.cell_reuse=0.05")
    ap.add_argument("--old", default="")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    if not (args.base / "pbem").is_dir():
        sys.exit(f"rate_vs_base: --base {args.base}: no pbem/ there (make one with git worktree add)")
    print(f"# new: {args.new or '(the scene as recorded)'}; old ({args.base}): {args.old or '(the scene as recorded)'}")
    print(f"{'t*':>6} {'cells':>6} {'old s/t*':>9} {'new s/t*':>9} {'old/new':>8}")
    for t in map(float, args.t.split(",")):
        old, new = [], []
        for _ in range(args.repeat):
            old.append(child(args.base.resolve(), False, t, args.span, args.old.split()))
            new.append(child(ROOT, True, t, args.span, args.new.split()))
        o = min(r["per_t"] for r in old)
        n = min(r["per_t"] for r in new)
        print(f"{old[0]['t']:6g} {new[0]['cells']:6d} {o:9.2f} {n:9.2f} {o / n:8.2f}", flush=True)


if __name__ == "__main__":
    main()

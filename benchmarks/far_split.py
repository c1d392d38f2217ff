"""The far part of the wall flow at the cells, split into the base grid and the response sum, per xi.

Usage: .venv/bin/python benchmarks/far_split.py [--src run/progress/streamers-coarse-influx4.h5] [--t 1600]
           [--span 1] [--xi auto,0.45,0.6] [--set "time.local=rkc time.tol=0.5 time.local_stages=64 quadrature.cell_reuse=0.05"]

Continues the run file's snapshot nearest --t by --span t* at dt 0.2 (tools/from_snapshot, in a
child process per xi) with the walls' response sum (cells.flow.build_flow's `response`
EwaldMeshSum) built at the given xi instead of the cost model's ("auto"). Prints, per xi, the
sum's rc and grid, and ms per step of the base flow's far part (WallFlow._far_base) and of the
response sum (velocity_with_base's response_s), with from_snapshot's per-part line. The cost
model's choice is checked by being the fastest. Whole child processes on whatever else runs.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CHILD = r'''
import atexit, runpy, sys, time
sys.path.insert(0, {root!r}); sys.path.insert(0, {tools!r})
from pbem.bem import spectral, wallflow as W
from pbem.cells import flow as CF
xi = {xi!r}
acc = {{"base": 0.0, "response": 0.0}}
build = CF.build_flow
def build_at_xi(*a, **k):
    solver, flow = build(*a, **k)
    wf = flow.wallflow
    old = wf.response_sum   # a PointSums: one sum per size class of the cells
    if xi is None:
        print(f"response sum: tol {{old.tol:g}}, xi by the cost model per size class of the cells")
        return solver, flow
    # one sum at this xi for every size class
    wf.response_sum = spectral.EwaldMeshSum(old.green.box, old.tol, xi, n_src_hint=wf.n_sources,
                                            window=old.window)
    p = wf.response_sum.params
    print(f"response sum: tol {{p.tol:g}}, xi {{p.xi:.3g}}, rc {{p.rc:.3g}}, grid {{p.grid}}, support {{p.support}}")
    return solver, flow
CF.build_flow = build_at_xi
far = W.WallFlow._far_base
def timed_far(self, pts, s):
    t = time.perf_counter(); r = far(self, pts, s); acc["base"] += time.perf_counter() - t; return r
W.WallFlow._far_base = timed_far
vwb = W.WallFlow.velocity_with_base
def timed_vwb(self, *a, **k):
    r = vwb(self, *a, **k); acc["response"] += self.last.get("response_s", 0.0); return r
W.WallFlow.velocity_with_base = timed_vwb
steps = {steps!r}
atexit.register(lambda: print(f"far part per step: base {{1e3 * acc['base'] / steps:.1f}} ms, "
                              f"response sum {{1e3 * acc['response'] / steps:.1f}} ms"))
sys.argv = ["from_snapshot"] + {args!r}
runpy.run_path({script!r}, run_name="__main__")
'''


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--src", default=str(ROOT / "run/progress/streamers-coarse-influx4.h5"))
    ap.add_argument("--t", type=float, default=1600.0)
    ap.add_argument("--span", type=float, default=1.0)
    ap.add_argument("--xi", default="auto,0.45,0.6")
    ap.add_argument("--set", default="time.local=rkc time.tol=0.5 time.local_stages=64 "
                                     "quadrature.cell_reuse=0.05")
    a = ap.parse_args()
    dt = 0.2
    args = [a.src, "--t", str(a.t), "--t-end", str(a.t + a.span), "--dt", str(dt), "--every",
            str(a.span)]
    for kv in a.set.split():
        args += ["--set", kv]
    for x in a.xi.split(","):
        xi = None if x == "auto" else float(x)
        code = CHILD.format(root=str(ROOT), tools=str(ROOT / "tools"), xi=xi,
                            steps=int(round(a.span / dt)), args=args,
                            script=str(ROOT / "tools/from_snapshot"))
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             check=True).stdout.splitlines()
        keep = [ln for ln in out if ln.startswith(("response sum", "far part", "per step"))]
        print(f"xi = {x}:")
        for ln in keep:
            print("   ", ln)


if __name__ == "__main__":
    main()

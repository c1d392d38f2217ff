"""The memoised near-wall and blob corrections (quadrature.cell_reuse): saving and error on the run of record.

Usage: NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/cell_reuse.py [--t 1600] [--span 3]
                      [--reuse 0.02,0.05,0.1] [--dt 0.2] [--time "scheme=rk2 local=rkc ..."]

From the snapshot of run/progress/streamers-coarse-influx4.h5 nearest --t, the step of --time (default
`./run/streamers --rkc`'s: rk2 with RKC2 local steps of up to 64 stages, tol 0.5; "scheme=ros2"
for the first measurement of 2026-12-18) at --dt continues --span t* (bond events, influx and
outflow as in a run) once with cell_reuse = 0 and once per value of --reuse, in this one
process after a warm-up. Per value: the stepping time, the near-wall correction's and the
blob correction's time per step (the flow's cell_wall_local_s, cell_wall_blob_s), the share
of cells whose near-wall rows were reused, and the position difference against cell_reuse =
0 at the end (median, 90th percentile, largest over the cells in both). Prints a table;
writes nothing.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t", type=float, default=1600.0)
    ap.add_argument("--span", type=float, default=3.0)
    ap.add_argument("--dt", type=float, default=0.2)
    ap.add_argument("--reuse", default="0.02,0.05,0.1")
    ap.add_argument("--time", default="scheme=rk2 local=rkc local_stages=64 tol=0.5",
                    help="[time] keys of the step, KEY=VALUE separated by spaces")
    args = ap.parse_args()
    from pbem.bem.wallflow import CubeRows, LocalRows
    from pbem.cells import model as C
    from pbem.cells.dynamics import Dynamics
    from pbem.cells.flow import build_flow
    from pbem.cells.periodic import separation
    from pbem.cells.state import RunState
    from pbem.output.runfile import nearest_snapshot, read_snapshot, scene_of
    from pbem.scene import override, parse_value

    src = ROOT / "run" / "progress" / "streamers-coarse-influx4.h5"
    base = scene_of(src)
    snap = read_snapshot(src, nearest_snapshot(src, args.t))
    L = snap.extra_bonds["length"] - snap.extra_bonds["tension"] / base.adhesion.k
    t0 = float(snap.t)
    s = base
    keys = [(f"time.{kv.split('=')[0]}", parse_value(kv.split("=", 1)[1])) for kv in args.time.split()]
    for k, v in (("time.t_end", t0 + args.span), *keys, ("time.dt", args.dt),
                 ("output.every", args.span), ("output.checkpoint_every", args.span),
                 ("output.average_from", 0.0)):
        s = override(s, k, v)
    solver, flow = build_flow(s, progress=lambda m: None)
    wf = flow.wallflow

    def run(reuse: float):
        wf.rows = LocalRows(wf, reuse * s.cells.radius) if reuse > 0 else None
        if flow.blobs is not None:
            flow.blobs.memo = CubeRows(reuse * s.cells.radius, flow.blobs.rows) if reuse > 0 else None
        cells = C.CellSet(snap.ids.astype(np.int64), snap.positions.astype(float).copy(),
                          snap.states.astype(np.int8), int(snap.ids.max()) + 1)
        bonds = C.BondSet(snap.bonds.astype(np.int64).reshape(-1, 2), L.copy(), np.zeros(len(L)))
        st = RunState(int(round(t0 / args.dt)), cells, bonds, np.random.default_rng(7),
                      n_entered=int(np.floor(t0 * base.cells.influx_rate + 1e-9)) + 1,
                      connected=snap.ids[snap.extra_cells["connected"] > 0].astype(np.int64))
        dyn = Dynamics(s, flow)
        flow.timers.clear()
        n = int(round((t0 + args.span) / args.dt)) - st.step
        tt = time.perf_counter()
        for _ in range(n):
            dyn.integrator.advance(st)
            st.step += 1
            dyn.events(st)
        sec = time.perf_counter() - tt
        r = wf.rows
        share = r.reused / max(r.reused + r.built, 1) if r is not None else 0.0
        return st.cells.ids.copy(), st.cells.pos.copy(), st.cells.state.copy(), sec, \
            flow.timers["cell_wall_local_s"] / n, share, flow.timers["cell_wall_blob_s"] / n

    try:
        run(0.05)  # warm-up: compiles, fills the point sums' plans
        ref = run(0.0)
        print(f"t* {t0:g} -> {t0 + args.span:g}, {args.time}, dt {args.dt:g}, {len(snap.ids)} cells at the start")
        print(f"{'cell_reuse':>10} {'stepping s':>10} {'local s/step':>12} {'blob s/step':>11} {'reused':>7} "
              f"{'diff median':>11} {'p90':>9} {'largest':>9} (a)")
        print(f"{0:10g} {ref[3]:10.1f} {ref[4]:12.3f} {ref[6]:11.3f} {0:7.0%} {'-':>11} {'-':>9} {'-':>9}")
        for v in map(float, args.reuse.split(",")):
            ids, pos, state, sec, loc, share, blob = run(v)
            common, ia, ib = np.intersect1d(ref[0], ids, return_indices=True)
            mob = ref[2][ia] != C.WALL
            d = np.sqrt((separation(ref[1][ia], pos[ib], base.box) ** 2).sum(axis=1))[mob]
            print(f"{v:10g} {sec:10.1f} {loc:12.3f} {blob:11.3f} {share:7.0%} {np.median(d):11.2e} "
                  f"{np.percentile(d, 90):9.2e} {d.max():9.2e}", flush=True)
    finally:
        if solver is not None:
            solver.destroy()


if __name__ == "__main__":
    main()

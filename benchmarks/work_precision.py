"""Error against wall time of the time step: rk2 (multirate Heun) beside ros2, imex2 and rosw3 (implicit bonds).

Usage: NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/work_precision.py
                  [--problems bond,stiff_bond,cluster,paper] [--schemes rk2,rk2-rkc,...]
                  [--dts 0.5,0.25] [--out benchmarks/results/work_precision]

Problems (issue 19), each run in this one process after a warm-up, timing only the stepping:
- bond: the single Maxwell bond of tests/test_dynamics.py (k* = 10, c* = 20, r0 = 2.5a, U = 1,
  t* in [0, 3]) against its exact creep; fixed steps dt (time.tol = 0) and adaptive steps
  (time.dt = 0.5, time.tol varied).
- stiff_bond: the same with k* = c* = 1000 to t* = 0.1 (relaxation rate 54 per unit time, so
  the creep's transient is over by then; rk2 takes multirate bond sub-steps).
- cluster: presets.cluster_scene_raw, 40 cells within 1.5a of a wall cell, all pairs bonded,
  k* = 100, t* in [0, 2], cluster gain within 4a (as the paper scene); error = largest
  position error against ros2 at fixed dt = 0.05/64 (rk2 at that step agrees to 3e-7 a).
- paper: the paper run of record's t* = 800 snapshot (run/progress/streamers-coarse-influx4.h5),
  continued 10 t* (coarse mesh, 2 LU solves per step); error = median and largest position
  error over the cells present in both runs at t* = 810 against ros2 at 1/8 the smallest
  step. Bond events that differ between two runs make the largest error O(a) whatever the
  step; the median is the step's own error. ~30 min.
- paper_smooth: the same state continued 1 t* with the topology frozen (no bond events, no
  influx): a smooth problem, so each scheme's observed order is printed (fit of log median
  error against log dt), against rk2 at dt = 0.05/8. ~10 min.
Writes OUT.txt (the table), OUT.json and OUT.png (error against wall time, log-log); a problem
run again replaces its own rows. One numba thread: these problems are small, and on a shared
2-core machine two threads wait on each other in every parallel loop (docs/journal.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def stepper(scene, flow=None, state=None, events=True):
    """Return (run() -> (ids, positions, seconds), dynamics) for a scene from its initial state or `state`.

    events False: no bond events, influx or outflow between steps (the topology stays frozen)."""
    import copy

    from pbem.cells.dynamics import Dynamics
    from pbem.cells.state import initial_state

    dyn = Dynamics(scene, flow)
    st = copy.deepcopy(state) if state is not None else initial_state(scene, None, dyn)
    n = int(round(scene.time.t_end / scene.time.dt)) - st.step

    def run():
        t0 = time.perf_counter()
        for _ in range(n):
            dyn.integrator.advance(st)
            st.step += 1
            if events:
                dyn.events(st)
        return st.cells.ids.copy(), st.cells.pos.copy(), time.perf_counter() - t0

    return run, dyn


def unbounded_flow(scene):
    from pbem.bem.pointsums import PointSums
    from pbem.bem.solver import build_green
    from pbem.cells.flow import CoupledFlow

    return CoupledFlow(scene, sums=PointSums(build_green(scene), 1e-8))


def time_keys(name: str) -> dict:
    """Return the [time] keys of a scheme label: "rk2-rkc" is rk2 with its local part by RKC2,
    "rk2-rkcN" the same with at most N stages per RKC2 step (time.local_stages); a suffix
    "+crR" sets time.cluster_radius = R (e.g. "rk2-rkc64+cr8"), "+cmR" time.cluster_radius_max."""
    name, _, cm = name.partition("+cm")
    name, _, cr = name.partition("+cr")
    extra = {"cluster_radius": float(cr)} if cr else {}
    if cm:
        extra["cluster_radius_max"] = float(cm)
    if name.startswith("rk2-rkc"):
        keys = {"scheme": "rk2", "local": "rkc", **extra}
        return {**keys, "local_stages": int(name[7:])} if name[7:] else keys
    return {"scheme": name, **extra}


def sweep(make, ref_fn, dts, tols, dt_adapt, schemes=("rk2", "rk2-rkc", "ros2", "imex2", "rosw3")):
    """Return {label: [(seconds, error, point label, extra)]} over fixed dts and adaptive tols per scheme."""
    lines = {}
    for scheme in schemes:
        for kind, values in (("dt", dts), ("tol", tols)):
            pts = []
            for v in values:
                dt, tol = (v, 0.0) if kind == "dt" else (dt_adapt, v)
                run, dyn = make(scheme, dt, tol)
                ids, pos, sec = run()
                err = ref_fn(ids, pos)
                steps = dyn.integrator.counts.get("steps", 0)
                pts.append((sec, err, f"{v:g}", {"steps": int(steps)}))
                print(f"  {scheme:5s} {kind} = {v:<9g} error {err[0] if isinstance(err, tuple) else err:10.3e} "
                      f"steps {steps:6d} {sec:8.2f} s", flush=True)
            lines[f"{scheme}, fixed dt" if kind == "dt" else f"{scheme}, tol (dt {dt_adapt:g})"] = pts
    return lines


def bond_problem(k=10.0, c=20.0, T=3.0, dts=(0.2, 0.1, 0.05, 0.025, 0.0125), dt_adapt=0.5):
    from pbem.scene import parse_scene

    r0 = 2.5
    m = 1.0 / (6 * math.pi)
    tau = 1.0 / (k * (m + 1.0 / c))
    exact = r0 + T - k * m * tau * (T - tau * (1.0 - math.exp(-T / tau)))

    def make(scheme, dt, tol):
        raw = {"domain": {"flow": [1.0, 0.0, 0.0]},
               "cells": {"radius": 1.0, "place": [{"position": [0.0, 0.0, 0.0], "state": "wall"},
                                                  {"position": [r0, 0.0, 0.0]}]},
               "adhesion": {"k": k, "c": c, "r_ad": 3.0, "r_det": 12.0},
               "time": {"t_end": T, "dt": dt, "tol": tol, **time_keys(scheme)},
               "output": {"every": T, "checkpoint_every": T}}
        s = parse_scene(raw)
        return stepper(s, unbounded_flow(s))

    def err(ids, pos):
        return abs(pos[1, 0] - exact)

    for sch in ("ros2", "imex2", "rosw3"):  # warm-up
        make(sch, 0.1, 0.0)[0]()
    make("rk2", 0.1, 0.0)[0]()
    make("rk2-rkc", 0.1, 0.0)[0]()
    return sweep(make, err, list(dts), [1e-2, 1e-3, 1e-4, 1e-5], dt_adapt)


def cluster_problem():
    from pbem.presets import cluster_scene_raw
    from pbem.scene import parse_scene

    def make(scheme, dt, tol):
        raw = cluster_scene_raw(n=40, radius=1.5, k=100.0, dt=dt, tol=tol, t_end=2.0,
                                cluster_radius=4.0)
        raw["time"].update(time_keys(scheme))
        s = parse_scene(raw)
        return stepper(s, unbounded_flow(s))

    for sch in ("ros2", "imex2", "rosw3", "rk2", "rk2-rkc"):  # warm-up
        make(sch, 0.05, 0.0)[0]()
    ids_ref, ref, _ = make("ros2", 0.05 / 64, 0.0)[0]()
    _, ref_rk2, _ = make("rk2", 0.05 / 64, 0.0)[0]()
    print(f"  cluster reference: ros2 and rk2 at dt = 0.05/64 differ by {np.abs(ref - ref_rk2).max():.2e} a")

    def err(ids, pos):
        return float(np.abs(pos - ref).max())

    return sweep(make, err, [0.2, 0.1, 0.05, 0.025, 0.0125], [0.5, 0.2, 0.05, 0.01], 0.2)


def paper_problem(span=10.0, events=True, schemes=None, steps=None):
    from pbem.cells import model as C
    from pbem.cells.flow import build_flow
    from pbem.cells.state import RunState
    from pbem.output.runfile import nearest_snapshot, read_snapshot, scene_of
    from pbem.scene import override
    from pbem.sim.converge import position_error

    src = ROOT / "run" / "progress" / "streamers-coarse-influx4.h5"
    base = scene_of(src)
    snap = read_snapshot(src, nearest_snapshot(src, 800.0))
    L = snap.extra_bonds["length"] - snap.extra_bonds["tension"] / base.adhesion.k
    t0, T = float(snap.t), float(snap.t) + span
    solver, flow = build_flow(base, progress=lambda m: None)

    def state(dt):
        cells = C.CellSet(snap.ids.astype(np.int64), snap.positions.astype(float).copy(),
                          snap.states.astype(np.int8), int(snap.ids.max()) + 1)
        bonds = C.BondSet(snap.bonds.astype(np.int64).reshape(-1, 2), L.copy(), np.zeros(len(L)))
        return RunState(int(round(t0 / dt)), cells, bonds, np.random.default_rng(7),
                        n_entered=int(np.floor(t0 * base.cells.influx_rate + 1e-9)) + 1,
                        connected=snap.ids[snap.extra_cells["connected"] > 0].astype(np.int64))

    def make(scheme, dt, tol):
        s = base
        for k, v in (("output.every", span), ("output.checkpoint_every", span),
                     ("output.average_from", 0.0), ("time.t_end", T),
                     *((f"time.{k}", v) for k, v in time_keys(scheme).items()),
                     ("time.dt", dt), ("time.tol", tol)):
            s = override(s, k, v)
        return stepper(s, flow, state(dt), events)

    try:
        dts = [0.4, 0.2, 0.1, 0.05] if events else [0.2, 0.1, 0.05, 0.025, 0.0125]
        w = make("ros2", 0.2, 0.0)  # warm-up (compiles, fills caches)
        w[0]()
        # with events the reference is ros2's (cheaper); without, rk2's, which converges at
        # order ~1.5 there while ros2 is still ~5e-3 a from it at dt = 0.05/8
        ref_scheme = "ros2" if events else "rk2"
        print(f"  paper reference: {ref_scheme} at dt = 0.05/8", flush=True)
        ref_ids, ref_pos, ref_s = make(ref_scheme, 0.05 / 8, 0.0)[0]()
        print(f"  (reference took {ref_s:.0f} s)", flush=True)

        def err(ids, pos):
            common, ia, ib = np.intersect1d(ids, ref_ids, return_indices=True)
            from pbem.cells.periodic import separation
            d = np.sqrt((separation(ref_pos[ib], pos[ia], base.box) ** 2).sum(axis=1))
            return (float(np.median(d)), float(d.max()), position_error(ids, pos, ref_ids, ref_pos, base.box)[1])

        lines = {}
        rk2_dts = [0.05, 0.025] if events else [0.2, 0.1, 0.05, 0.025]
        others = [] if events else [("imex2", dts[:3]), ("rosw3", dts[:3])]
        only = [x for x in (schemes or "").split(",") if x]
        todo = [(sch, v) for sch, v in [("rk2", rk2_dts), ("rk2-rkc", rk2_dts), ("ros2", dts)] + others
                if not only or sch in only]
        todo += [(sch, rk2_dts[:1]) for sch in only if sch.startswith("rk2-rkc") and sch[7:]]
        if steps:  # --dts: these steps for every scheme run
            todo = [(sch, list(steps)) for sch, _ in todo]
        for scheme, values in todo:
            pts = []
            for dt in values:
                run, dyn = make(scheme, dt, 0.2 if scheme.startswith("rk2") and events else 0.0)
                ids, pos, sec = run()
                e = err(ids, pos)
                # rate evaluations of rk2's local part per step (2 per Heun sub-step)
                ev = dyn.integrator.timers.get("local_evals", 0.0) / round(span / dt)
                pts.append((sec, e[0], f"{dt:g}", {"max": e[1], "unmatched": e[2],
                                                   "local_evals_per_step": ev}))
                print(f"  {scheme:5s} dt = {dt:<6g} median error {e[0]:.3e} largest {e[1]:.3e} "
                      f"unmatched {e[2]} local evaluations per step {ev:.0f}  {sec:7.1f} s",
                      flush=True)
            lines[f"{scheme}, fixed dt" + (" (tol 0.2)" if scheme.startswith("rk2") and events else "")] = pts
            if not events and len(pts) > 1:
                h = np.log([float(p[2]) for p in pts])
                e = np.log([p[1] for p in pts])
                print(f"  {scheme}: observed order {np.polyfit(h, e, 1)[0]:.2f} (median error "
                      "against log dt)", flush=True)
        return lines
    finally:
        if solver is not None:
            solver.destroy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", default="bond,cluster")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "work_precision")
    ap.add_argument("--schemes", default="", help="paper problems: only these (comma-separated; "
                    "rk2, rk2-rkc, ros2, imex2, rosw3; rk2-rkcN: N stages at most, first dt only; "
                    "+crR: with time.cluster_radius R; +cmR: time.cluster_radius_max R)")
    ap.add_argument("--dts", default="", help="paper problems: these fixed steps for every scheme run "
                    "(comma-separated)")
    args = ap.parse_args()
    dts = [float(v) for v in args.dts.split(",") if v]
    from pbem.output.matplotlib import plot_work_precision

    titles = {"bond": "single bond, t* 0-3, exact creep",
              "stiff_bond": "stiff bond k* = c* = 1e3, t* 0-0.1, exact",
              "cluster": "40-cell cluster, t* 0-2, ref. dt/64",
              "paper": "paper run t* 800-810, median error, ref. dt 0.05/8",
              "paper_smooth": "paper t* 800-801, no bond events, median error, ref. rk2 dt 0.05/8"}
    funcs = {"bond": bond_problem,
             "stiff_bond": lambda: bond_problem(1000.0, 1000.0, 0.1, (0.05, 0.025, 0.0125, 0.00625,
                                                                      0.003125), 0.05),
             "cluster": cluster_problem, "paper": lambda: paper_problem(schemes=args.schemes, steps=dts),
             "paper_smooth": lambda: paper_problem(1.0, events=False, schemes=args.schemes,
                                                   steps=dts)}
    stamp = time.strftime("%Y-%m-%dT%H:%MZ", time.gmtime())
    out, panels = {}, []
    for p in args.problems.split(","):
        print(f"{p}:", flush=True)
        lines = funcs[p]()
        out[p] = {k: [{"seconds": s, "error": e, "value": v, **x} for s, e, v, x in pts]
                  for k, pts in lines.items()}
        panels.append((titles[p], {k: [(s, e, v) for s, e, v, _ in pts] for k, pts in lines.items()}))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    prev = json.loads(args.out.with_suffix(".json").read_text()) if args.out.with_suffix(".json").exists() else {}
    prev.update({p: {"date": stamp, "lines": v} for p, v in out.items()})
    args.out.with_suffix(".json").write_text(json.dumps(prev, indent=1))
    all_panels = [(titles[p], {k: [(r["seconds"], r["error"], r["value"]) for r in pts]
                              for k, pts in prev[p]["lines"].items()}) for p in funcs if p in prev]
    plot_work_precision(all_panels, args.out.with_suffix(".png"))
    with open(args.out.with_suffix(".txt"), "w") as f:
        for p in funcs:
            if p not in prev:
                continue
            f.write(f"# {p}: {titles[p]} ({prev[p]['date']}, 2-core machine)\n")
            for k, pts in prev[p]["lines"].items():
                for r in pts:
                    extra = "".join(f" {a} {b}" for a, b in r.items() if a not in ("seconds", "error", "value"))
                    f.write(f"{k:24s} {r['value']:>8s} error {r['error']:10.3e} time {r['seconds']:8.2f} s{extra}\n")
    print(f"wrote {args.out}.txt, .json, .png")


if __name__ == "__main__":
    main()

"""Time of the multirate step's local part (the bond sub-steps) and of the cluster gain on a run's state.

Usage: .venv/bin/python benchmarks/local_substeps.py [RUN.h5] [--t 860] [--reps 5]
                                                     [--out benchmarks/results/local_substeps.txt]

Loads the run's snapshot nearest --t (default: the paper run, out/streamers-coarse/run.h5),
and times, median of --reps:
- `Integrator._local` (cells/step.py): the sub-steps of one predictor or corrector (the step's count from the
  cluster gain), with flow terms of 3 a per unit time (random, fixed seed), on all numba
  threads and on one (the ratio is the parallel speed-up, measured in the same run);
- the same without the wall contact (what the contact tests cost);
- `Integrator.cluster_gain` (the x-window pair sum).
No flow solve: nothing but the state and the scene is needed.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("HDF5_USE_FILE_LOCKING", "FALSE")  # readable while the run writes

import numba
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pbem.cells import model as C  # noqa: E402
from pbem.cells.dynamics import Dynamics
from pbem.cells.state import RunState  # noqa: E402
from pbem.output.runfile import nearest_snapshot, scene_of  # noqa: E402
from pbem.output.runfile import read_snapshot  # noqa: E402


def median_ms(fn, reps: int) -> float:
    fn()  # compile / warm caches
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", nargs="?", type=Path, default=ROOT / "out/streamers-coarse/run.h5")
    ap.add_argument("--t", type=float, default=860.0)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/local_substeps.txt")
    args = ap.parse_args()
    if not args.run.is_file():
        sys.exit(f"{args.run}: no such file (run ./run/streamers first, or pass a run file)")
    scene = scene_of(args.run)
    snap = read_snapshot(args.run, nearest_snapshot(args.run, args.t))
    k = scene.adhesion.k
    rest = snap.extra_bonds["length"] - snap.extra_bonds["tension"] / k
    cells = C.CellSet(snap.ids.astype(np.int64), snap.positions.astype(float).copy(),
                      snap.states.astype(np.int8), int(snap.ids.max()) + 1)
    bonds = C.BondSet(snap.bonds.astype(np.int64).reshape(-1, 2), rest, np.zeros(len(rest)))
    st = RunState(0, cells, bonds, np.random.default_rng(1))
    dyn = Dynamics(scene, None)
    gain = dyn.integrator.cluster_gain(st)
    n_sub = dyn.integrator.substeps(st, dyn.integrator.dt, gain)
    mob = np.flatnonzero(cells.state != C.WALL)
    rows = cells.rows(bonds.pairs)
    gm = np.zeros(cells.n)
    gm[mob] = dyn.integrator.mobility * gain[mob]
    rng = np.random.default_rng(3)
    u0 = np.zeros_like(cells.pos)
    u0[mob] = rng.normal(0.0, 3.0, (len(mob), 3))
    u1 = u0 + np.where(u0 != 0.0, rng.normal(0.0, 1.0, u0.shape), 0.0)

    # the sub-steps each mobile cell alone would need: ceil(lambda_i dt), lambda_i = g q k/(6 pi a) + k/c
    q = np.bincount(rows.ravel(), minlength=cells.n)
    lam = gain * q * k * dyn.integrator.mobility + k / scene.adhesion.c
    need = np.ceil(lam[mob] * dyn.integrator.dt)
    pct = {p: float(np.percentile(need, p)) for p in (50, 90, 99)}
    # the bond work if each bond took its cells' count, rounded up to a power of two (levels)
    per_cell = np.zeros(cells.n)
    per_cell[mob] = 2.0 ** np.ceil(np.log2(np.maximum(need, 1.0)))
    level_work = float(per_cell[rows].max(axis=1).sum()) / (len(rows) * n_sub) if len(rows) else 1.0

    def local():
        dyn.integrator._local(rows, bonds, cells.pos, bonds.damper, gm, u0, u1, n_sub, dyn.integrator.dt, mob)

    threads = numba.get_num_threads()
    res = {"local": median_ms(local, args.reps)}
    walls, dyn.bodies.analytic = dyn.bodies.analytic, []
    res["local_no_walls"] = median_ms(local, args.reps)
    dyn.bodies.analytic = walls
    numba.set_num_threads(1)
    res["local_1"] = median_ms(local, args.reps)
    numba.set_num_threads(threads)
    res["gain"] = median_ms(lambda: dyn.integrator.cluster_gain(st), args.reps)

    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo")
                if ln.startswith("model name")), platform.processor())
    lines = [f"# local_substeps.py  {time.strftime('%Y-%m-%d %H:%M')}  {platform.node()}  "
             f"{os.cpu_count()} cores  {cpu}",
             f"# {args.run} at t* = {snap.t:g}: {cells.n} cells, {bonds.m} bonds, "
             f"{n_sub} sub-steps per dt = {dyn.integrator.dt:g}; median of {args.reps}, ms",
             f"# sub-steps a cell alone would need: median {pct[50]:g}, 90 % {pct[90]:g}, "
             f"99 % {pct[99]:g}, most {need.max():g}; cells needing > 32: {int((need > 32).sum())}; "
             f"bond work by levels (powers of 2): {level_work:.2f} of one count for all",
             f"  local part, {threads} threads        {res['local']:8.1f}",
             f"  local part, no wall contact       {res['local_no_walls']:8.1f}",
             f"  local part, 1 thread              {res['local_1']:8.1f}"
             f"   ({res['local_1'] / res['local']:.2f} x the {threads}-thread time)",
             f"  cluster gain                      {res['gain']:8.1f}"]
    text = "\n".join(lines)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()

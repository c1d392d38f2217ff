"""The cells' own point sums (eq. 2.12's Stokeslets at the other cells) against their tolerance, on a run's state.

Usage: .venv/bin/python benchmarks/cell_sum_tol.py [--file run/progress/streamers-coarse-influx4.h5]
           [--tols 1e-5,1e-4,1e-3,1e-2] [--xis 0.3,0.4,0.5] [--reps 9]

Takes the file's checkpoint (positions; the bonded cells as sources, every cell as a
target, the bonds' forces as in a run) and evaluates the periodic Stokeslet sum with the
sum pbem would choose at each `quadrature.cell_sum_tol` (PointSums), against the same sum
at 1e-8. Prints the time per evaluation (the median of --reps rounds after a warm-up, each
round evaluating every sum once, so that a loaded machine weighs on all alike), the error as a
fraction of max|u| of the sum and of the flow speed |v_inf| = 1, and the ratio to the
time at the first tolerance. Quadrature.cell_sum_tol unset is ewald.tol (1e-4 in the
paper's scene). --xis: the same sum at each tolerance with these Ewald splits instead of
the cost model's (EwaldMeshSum(box, tol, xi)), to check its choice on this clustered state.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--file", default=str(ROOT / "run/progress/streamers-coarse-influx4.h5"))
    ap.add_argument("--tols", default="1e-5,1e-4,1e-3,1e-2")
    ap.add_argument("--xis", default="", help="comma-separated xi to try beside the cost model's")
    ap.add_argument("--reps", type=int, default=9, help="rounds of timing, every sum once per round")
    a = ap.parse_args()
    from pbem.bem.pointsums import PointSums
    from pbem.bem.solver import build_green
    from pbem.cells import model as C
    from pbem.output.runfile import read_checkpoint, read_root_attrs
    from pbem.scene import parse_scene

    arr, _ = read_checkpoint(a.file)
    raw = json.loads(read_root_attrs(a.file)["scene_toml"])
    scene = parse_scene(raw, ROOT)
    box = np.asarray(scene.box, float)
    cells = C.CellSet(arr["ids"], arr["pos"], arr["state"], int(arr["ids"].max()) + 1)
    bonds = C.BondSet(arr["pairs"], arr["rest"], arr["damper"])
    rows = cells.rows(bonds.pairs)
    F = C.bond_forces(cells.pos, rows, bonds.rest, bonds.damper, scene.adhesion.k, box)[0]
    car = np.flatnonzero(cells.state == C.BONDED)
    where = np.full(cells.n, -1, np.int64)
    where[car] = np.arange(len(car))
    src, Fc, tgt = cells.pos[car], F[car], cells.pos
    green = build_green(scene)
    ref = PointSums(green, 1e-8)(len(src), len(tgt)).evaluate(src, Fc, tgt, where) / (8 * np.pi)
    print(f"# {a.file}: {cells.n} cells, {len(car)} carrying force, max|F| {np.abs(Fc).max():.3g}, "
          f"max|u| of the sum {np.abs(ref).max():.3g} U")
    from pbem.bem.spectral import EwaldMeshSum

    print(f"{'tol':>8} {'xi':>6} {'ms':>8} {'err/max|u|':>11} {'err/U':>9} {'time ratio':>10}")
    # all sums built first, then timed in turn (median of --reps rounds), so that a noisy
    # machine's load weighs on every tolerance alike
    xis = [None] + [float(x) for x in a.xis.split(",") if x]
    cases = []
    for tol, xi in [(float(t), x) for t in a.tols.split(",") for x in xis]:
        s = (PointSums(green, tol)(len(src), len(tgt)) if xi is None
             else EwaldMeshSum(box, tol, xi, n_src_hint=len(src), n_tgt_hint=len(tgt)))
        u = s.evaluate(src, Fc, tgt, where) / (8 * np.pi)
        cases.append((tol, s, u, []))
    for _ in range(a.reps):
        for tol, s, u, ts in cases:
            t0 = time.perf_counter()
            s.evaluate(src, Fc, tgt, where)
            ts.append(time.perf_counter() - t0)
    t_first = None
    for tol, s, u, ts in cases:
        shown = getattr(s, "params", None)
        t = statistics.median(ts)
        t_first = t_first or t
        err = float(np.abs(u - ref).max())
        xs = f"{shown.xi:.3f}" if shown is not None else "direct"
        print(f"{tol:8.0e} {xs:>6} {1e3 * t:8.1f} {err / np.abs(ref).max():11.2e} {err:9.2e} {t / t_first:10.2f}")


if __name__ == "__main__":
    main()

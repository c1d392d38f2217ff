"""WallFlow (point-sum far part + local correction) against kernels.velocity on the paper's pillar mesh.

Run from the repository root (the paper mesh is cached in meshes/):

    .venv/bin/python benchmarks/wallflow.py [--sizes 100 500 2000] [--tol 1e-6] [--quick]

Traction: the solved paper traction from out/paper-full/fields.h5 when its nodes match the
mesh (else a smooth synthetic field, flagged in the output). Targets: 70% uniform in the fluid
(outside the pillars), 30% at 1-3 a from a wall (along the node normals); one extra set is all
within 0.05-3 a of a wall (the worst case for the local correction). Errors are max |u -
u_ref| / max |u_ref| against kernels.velocity (remainder "edges", the solver's default, and
"quadrature"), timed in the same run. Times are the best of --repeat calls after a warm-up.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()} {os.cpu_count()} cores, {model}"


def best(fn, repeat):
    """Return (result of the last call, best wall time, best process CPU time of `repeat` calls).

    CPU time sums the threads of this process, so it is less sensitive to other jobs on a
    shared machine than wall time (ideal wall time = CPU time / threads).
    """
    t = c = np.inf
    for _ in range(repeat):
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = fn()
        t = min(t, time.perf_counter() - t0)
        c = min(c, time.process_time() - c0)
    return out, t, c


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 500, 2000])
    ap.add_argument("--tol", type=float, default=1e-6, help="EwaldMeshSum tolerance")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="coarse paper variant, small sizes")
    ap.add_argument("--tols", type=float, nargs="+", default=[1e-4, 1e-5, 1e-6],
                    help="tolerances of the time-loop section (normal and base path)")
    args = ap.parse_args()

    from pbem.bem import kernels
    from pbem.bem.solver import build_green, build_mesh
    import tomllib

    from pbem.scene import parse_scene

    from pbem.presets import paper_scene_toml
    from pbem.bem.wallflow import WallFlow
    from test_wallflow import RefSum

    print(f"# {datetime.now(timezone.utc):%Y-%m-%dT%H:%MZ} {machine()}")
    print(f"numba {numba.__version__}, threads {numba.get_num_threads()}, numpy {np.__version__}, "
          f"load average at start {os.getloadavg()[0]:.2f} (a shared machine: times are indicative)")
    scene = parse_scene(tomllib.loads(paper_scene_toml(variant="coarse" if args.quick else "full")))
    t0 = time.perf_counter()
    mesh = build_mesh(scene)
    green = build_green(scene, float(mesh.diameters.max()))
    print(f"paper mesh: {mesh.n_nodes} nodes, {mesh.n_elements} triangles, diameters "
          f"{mesh.diameters.min():.2f}-{mesh.diameters.max():.2f} a, box {list(scene.box)}; "
          f"mesh + Green {time.perf_counter() - t0:.1f} s")
    quad = scene.quad
    box = np.asarray(scene.box, float)

    f, fsrc = None, "synthetic smooth field"
    h5 = ROOT / "out" / "paper-full" / "fields.h5"
    if h5.is_file() and not args.quick:
        import h5py

        with h5py.File(h5) as h:
            nodes = h["solver_mesh/nodes"][:]
            if nodes.shape == mesh.nodes.shape and np.allclose(nodes, mesh.nodes):
                f, fsrc = h["solver_mesh/traction"][:], f"solved traction ({h5.relative_to(ROOT)})"
    if f is None:
        x = mesh.nodes
        f = np.column_stack([1 + 0.5 * np.cos(2 * np.pi * x[:, 0] / box[0]),
                             0.3 * np.sin(2 * np.pi * x[:, 1] / box[1]), 0.1 * np.ones(len(x))])
    print(f"traction: {fsrc}")

    def inside(p):
        out = np.zeros(len(p), bool)
        for b in scene.bodies:
            d = p[:, :2] - np.asarray(b.center)
            d -= box[:2] * np.round(d / box[:2])
            out |= (np.abs(d) < b.side / 2).all(axis=1)
        return out

    nn = mesh.nodal_normals()

    def targets(rng, P, near_frac=0.3, lo=1.0, hi=3.0):
        nw = int(round(near_frac * P))
        idx = rng.integers(0, mesh.n_nodes, nw)
        near = mesh.nodes[idx] + nn[idx] * rng.uniform(lo, hi, nw)[:, None]
        fl = np.zeros((0, 3))
        while len(fl) < P - nw:
            x = rng.uniform(0, 1, (2 * P, 3)) * box
            fl = np.vstack([fl, x[~inside(x)]])
        return np.vstack([near, fl[:P - nw]])

    try:
        from pbem.bem import pointsums
    except Exception as exc:  # noqa: BLE001 - report and fall back to the test reference
        pointsums = None
        print(f"pbem.bem.pointsums not importable ({exc!r}): using the test reference RefSum")

    t = time.perf_counter()
    wf0 = WallFlow(mesh, green, quad, None)
    print(f"WallFlow set-up {time.perf_counter() - t:.3f} s ({wf0.n_sources} far-rule sources, "
          f"local radius {wf0.describe()['local_radius']:.2f} a, cells {wf0._grid[4].tolist()})")
    src, F = wf0.sources(f)

    rng = np.random.default_rng(2024)
    sets = [(f"{P}", targets(rng, P)) for P in args.sizes]
    sets.append((f"{args.sizes[1] if len(args.sizes) > 1 else args.sizes[0]} wall", None))
    Pw = int(sets[-1][0].split()[0])
    sets[-1] = (sets[-1][0], targets(rng, Pw, near_frac=1.0, lo=0.05, hi=3.0))

    # warm-ups (numba compile)
    kernels.velocity(sets[0][1][:2], mesh, f, green, quad, remainder="edges")
    kernels.velocity(sets[0][1][:2], mesh, f, green, quad, remainder="quadrature")
    wf0.local_correction(sets[0][1][:2], f)

    print(f"\nreference kernels.velocity: errors on all targets of each set; ms/pt best of "
          f"{args.repeat} calls on (up to) its first 100 targets (wall, and process cpu)")
    refs = {}
    for name, x in sets:
        re = kernels.velocity(x, mesh, f, green, quad, remainder="edges")
        rq = kernels.velocity(x, mesh, f, green, quad, remainder="quadrature")
        xs = x[:100]
        _, te, ce = best(lambda: kernels.velocity(xs, mesh, f, green, quad, remainder="edges"), args.repeat)
        _, tq, cq = best(lambda: kernels.velocity(xs, mesh, f, green, quad, remainder="quadrature"),
                         args.repeat)
        refs[name] = (re, rq, te / len(xs), ce / len(xs))
        print(f"  P = {name:>9}: edges {1e3 * te / len(xs):6.2f} ms/pt (cpu {1e3 * ce / len(xs):6.2f}), "
              f"quadrature {1e3 * tq / len(xs):6.2f} ms/pt (cpu {1e3 * cq / len(xs):6.2f}), "
              f"max|u| {np.abs(rq).max():.3f}, "
              f"edges vs quadrature {np.abs(re - rq).max() / np.abs(rq).max():.1e}")

    def err(u, ref):
        return np.abs(u - ref).max() / np.abs(ref).max()

    kinds = []
    if pointsums is not None:
        kinds.append(("direct", lambda P: pointsums.DirectSum(green)))
        kinds.append(("ewald", lambda P: pointsums.EwaldMeshSum(box, args.tol, n_src_hint=len(src),
                                                                n_tgt_hint=P)))
    else:
        kinds.append(("RefSum", lambda P: RefSum(green)))
    print(f"\nWallFlow.velocity (default: local_ratio = mid_ratio = {quad.mid_ratio}, no R correction); "
          f"ewald = EwaldMeshSum(tol {args.tol:g}); times ms per call (best of {args.repeat})")
    hdr = (f"{'P':>9} {'sum':>7} {'setup':>7} {'sources':>8} {'local':>8} {'ptsum':>8} {'total':>8} "
           f"{'cpu':>8} {'us/pt':>7} {'speedup':>7} {'(cpu)':>6} {'err_edges':>9} {'err_quad':>9} "
           f"{'pairs/pt':>8}")
    print(hdr)
    for name, x in sets:
        P = len(x)
        re, rq, tk, ck = refs[name]
        for kind, make in kinds:
            t = time.perf_counter()
            ps = make(P)
            t_setup = time.perf_counter() - t
            wf = WallFlow(mesh, green, quad, ps)
            wf.velocity(x[:4], f)  # warm-up (compile, first FFT plans)
            nrep = args.repeat if kind != "direct" or P <= 500 else 1
            u, tv, cv = best(lambda: wf.velocity(x, f), nrep)
            # per-part best times
            _, ts, _ = best(lambda: wf.sources(f), args.repeat)
            _, tl, _ = best(lambda: wf.local_correction(x, f), args.repeat)
            _, tp, _ = best(lambda: ps.evaluate(src, F, x), nrep)
            lt = dict(getattr(ps, "last_timings", {}))
            print(f"{name:>9} {kind:>7} {1e3 * t_setup:7.1f} {1e3 * ts:8.2f} {1e3 * tl:8.1f} "
                  f"{1e3 * tp:8.1f} {1e3 * tv:8.1f} {1e3 * cv:8.1f} {1e6 * tv / P:7.1f} "
                  f"{tk * P / tv:6.0f}x {ck * P / cv:5.0f}x {err(u, re):9.1e} {err(u, rq):9.1e} "
                  f"{wf.last['local_pairs'] / P:8.1f}")
            if kind == "ewald" and lt:
                print(f"{'':>17}(EwaldMeshSum split, ms: " + ", ".join(
                    f"{k[:-2]} {1e3 * v:.0f}" for k, v in lt.items() if k != "total_s") + ")")
        sys.stdout.flush()

    # the time loop's two calls: velocity(x, f) with the same sources every call (plan cache
    # off = the previous behaviour / on), and velocity_base(x) after set_base(f) (prepared grid
    # of the same sum, or of a separate fixed_sources=True sum)
    if pointsums is not None:
        print(f"\ntime-loop paths (ms per call, best of {args.repeat}); err vs kernels.velocity edges / quadrature")
        print(f"{'tol':>6} {'path':>26} " + " ".join(f"{'P=' + n:>24}" for n, _ in sets))
        for tol in args.tols:
            ps_n = pointsums.EwaldMeshSum(box, tol, n_src_hint=len(src), n_tgt_hint=1000)
            t = time.perf_counter()
            ps_f = pointsums.EwaldMeshSum(box, tol, n_src_hint=len(src), n_tgt_hint=1000, fixed_sources=True)
            tf = time.perf_counter() - t
            wf = WallFlow(mesh, green, quad, ps_n)
            wf.velocity(sets[0][1][:4], f)
            pn, pf = ps_n.params, ps_f.params
            print(f"{'':>6} normal sum: xi {pn.xi:.3f} rc {pn.rc:.1f} grid {pn.grid} P {pn.support}; "
                  f"fixed-sources sum: xi {pf.xi:.3f} rc {pf.rc:.1f} grid {pf.grid} P {pf.support}, set-up {tf:.2f} s")
            rows = {}
            ps_n._PLAN_CACHE = 0
            rows["velocity, no plan cache"] = [best(lambda: wf.velocity(x, f), args.repeat) for _, x in sets]
            ps_n._PLAN_CACHE = 2
            rows["velocity, plan cache"] = [best(lambda: wf.velocity(x, f), args.repeat) for _, x in sets]
            t = time.perf_counter()
            wf.set_base(f)
            t1 = time.perf_counter()
            rows["velocity_base, same sum"] = [best(lambda: wf.velocity_base(x), args.repeat) for _, x in sets]
            wf.set_base(f, point_sum=ps_f)
            t2 = time.perf_counter()
            rows["velocity_base, fixed sum"] = [best(lambda: wf.velocity_base(x), args.repeat) for _, x in sets]
            for label, res in rows.items():
                cells = []
                for (name, _), (u, tv, _) in zip(sets, res):
                    re, rq, _, _ = refs[name]
                    cells.append(f"{1e3 * tv:7.1f} {err(u, re):7.1e} {err(u, rq):7.1e}")
                print(f"{tol:6.0e} {label:>26} " + " ".join(f"{c:>24}" for c in cells))
            print(f"{'':>6} set_base: same sum {1e3 * (t1 - t):.0f} ms, fixed sum {1e3 * (t2 - t1):.0f} ms "
                  f"(prepare: spread + FFTs, once per f0)")
            sys.stdout.flush()

    # variants of the local correction: time of the local part alone, error with the direct sum
    name, x = sets[-1] if len(sets) > 1 else sets[0]
    re, rq, tk, ck = refs[name]
    ref_sum = pointsums.DirectSum(green) if pointsums is not None else RefSum(green)
    far = ref_sum.evaluate(src, F, x)
    print(f"\nlocal-correction variants on the {name} set ({len(x)} targets 0.05-3 a from a wall), "
          f"far part by {type(ref_sum).__name__}")
    print(f"{'local_ratio':>11} {'R corr':>6} {'local ms':>9} {'cpu ms':>8} {'us/pt':>7} {'err_edges':>9} "
          f"{'err_quad':>9}")
    for ratio, rc in ((quad.mid_ratio, False), (quad.mid_ratio, True), (3.0, False), (2.0, False),
                      (quad.near_ratio, False)):
        wf = WallFlow(mesh, green, quad, ref_sum, local_ratio=ratio, remainder_correction=rc)
        wf.local_correction(x[:2], f)
        loc, tl, cl = best(lambda: wf.local_correction(x, f), args.repeat)
        u = -far / (8 * np.pi) + loc
        print(f"{ratio:11.1f} {str(rc):>6} {1e3 * tl:9.1f} {1e3 * cl:8.1f} {1e6 * tl / len(x):7.1f} "
              f"{err(u, re):9.1e} {err(u, rq):9.1e}")

    # solved traction: no slip at the nodes
    if fsrc.startswith("solved"):
        wf = WallFlow(mesh, green, quad, ref_sum)
        nodes = mesh.nodes[:: max(1, mesh.n_nodes // 500)]
        v_inf = np.asarray(scene.flow, float)
        slip = np.abs(wf.velocity(nodes, f) + v_inf).max()
        slip_k = np.abs(kernels.velocity(nodes, mesh, f, green, quad, remainder="edges") + v_inf).max()
        print(f"\nno slip at {len(nodes)} wall nodes, max |u + v_inf| (|v_inf| = 1): WallFlow {slip:.1e}, "
              f"kernels.velocity {slip_k:.1e}")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

"""Command line: parse arguments and call the library. Nothing else lives here."""

from __future__ import annotations

import argparse
import sys

from pbem.errors import InputError

EPILOG_PETSC = ("PETSc options (-ksp_type, -pc_type, -mat_type, -pc_factor_mat_solver_type, "
                "-log_view, ...) may follow the arguments and reach the wall solver.")


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose usage errors are one line and exit status 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        print(f"pbem: error: {message} (see '{self.prog} --help')", file=sys.stderr)
        sys.exit(2)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="pbem", description="Periodic Stokes boundary elements (see README.md).",
                allow_abbrev=False)
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)

    r = sub.add_parser("run", help="solve a scene: wall tractions, body forces, fields",
                       description="Solve SCENE and write DIR/summary.json and DIR/fields.h5 "
                                   "(+ fields.xdmf for ParaView).", epilog=EPILOG_PETSC,
                       allow_abbrev=False)
    r.add_argument("scene", help="scene TOML file")
    r.add_argument("--out", required=True, metavar="DIR", help="output folder")
    r.add_argument("--prefix", default="", help="PETSc options prefix of the wall solver")
    r.add_argument("--slice", type=float, default=None, metavar="Z",
                   help="also write the fluid velocity on the plane z = Z (DIR/slice.h5, "
                        "slice.xdmf, slice.png)")
    r.add_argument("--slice-spacing", type=float, default=None, metavar="H",
                   help="grid spacing of the slice (default: min(1, mesh.size))")
    r.add_argument("--restart", default=None, metavar="RUN.h5",
                   help="continue a cell run ([time] in the scene) from the last checkpoint of "
                        "RUN.h5 (DIR/run.h5 itself, or a copy into a new DIR)")

    m = sub.add_parser("mesh", help="mesh the bodies of a scene only",
                       description="Mesh SCENE's bodies and write DIR/mesh.vtu and DIR/mesh.json.",
                       allow_abbrev=False)
    m.add_argument("scene")
    m.add_argument("--out", required=True, metavar="DIR")

    s = sub.add_parser("scene", help="print a built-in scene as TOML",
                       description="Print a built-in scene (only 'paper' so far) to stdout.",
                       allow_abbrev=False)
    s.add_argument("name", choices=["paper"])
    s.add_argument("--layout", default="staggered", choices=["staggered", "aligned"],
                   help="pillar rows staggered by half a pitch (default) or aligned")
    s.add_argument("--variant", default="coarse", choices=["coarse", "full"],
                   help="coarse (quick) or full (the paper's resolution)")
    s.add_argument("--step", default="record", choices=["record", "fast"],
                   help="the cells' time stepping: the run of record's (rk2, dt 0.05) or the "
                        "fast one (rk2 with RKC2 bonds at dt 0.5 under time.tol; docs/dynamics.md)")
    s.add_argument("--influx", type=float, default=None, metavar="R",
                   help="cells per unit time through the inlet, for the run and its A.1 pre-run "
                        "(default 2, the reading that reproduces Fig. 3b; the run of record's was 4)")
    s.add_argument("--no-cells", action="store_true",
                   help="the pillars and the flow only, without §3.1's cells, bonds and time "
                        "(a static solve)")

    pl = sub.add_parser("plot", help="plot a cell run (streamer length, adherent cells) or a "
                                     "sweep (Figs 4-7a)",
                        description="Draw l_st(t) and N(t) (Fig. 3b) from DIR/run.h5 into "
                                    "DIR/streamer.png. For a sweep's folder (DIR/sweep.json, "
                                    "results.csv): the paper's Figs 4-6 and 7a as DIR/fig*.png "
                                    "and DIR/phase.json, from the keys the sweep varies "
                                    "(docs/sweeps.md).", allow_abbrev=False)
    pl.add_argument("dir", metavar="DIR", help="output folder of a cell run or of a sweep")
    pl.add_argument("--snapshots", default=None, metavar="T1,T2,...",
                    help="also draw the snapshots nearest these times (Fig. 2: side and top "
                         "view) into DIR/snapshot_t<T>.png")
    pl.add_argument("--scatter", default=None, metavar="COLUMN=SD,...",
                    help="a sweep only: the seed scatter of results.csv columns, relative "
                         "(sample s.d. of ln of one run's value; of ln(l_st_mean + 1) for "
                         "l_st), such as l_st_mean=40%%,N_mean=7%%,E=33%%, for the "
                         "statements' verdicts (DIR/statements.md) where the sweep itself has "
                         "no point with two seeds")

    rh = sub.add_parser("rheology", help="the streamer's E* and mu_s* from stress-strain fits",
                        description="Fit the mean stress of DIR/run.h5's streamer cubes against "
                                    "their mean strain (E*) and strain rate (mu_s*) (Appendix A.2) "
                                    "and write DIR/rheology.json and DIR/rheology.png.",
                        allow_abbrev=False)
    rh.add_argument("dir", metavar="DIR", help="output folder of a cell run")
    rh.add_argument("--window", default=None, metavar="T0,T1",
                    help="fit the output rows with t* in [T0, T1] only (default: all)")
    rh.add_argument("--strain", default="spring", choices=["spring", "bond"],
                    help="spring: the springs' strain, the dashpots' extension left out (the "
                         "paper's 'strain of spring elements', default); bond: the whole bonds' "
                         "(docs/rheology.md)")
    rh.add_argument("--rate", default="dashpot", choices=["dashpot", "velocity"],
                    help="dashpot: the dashpots' strain rate T/(c r0) (default); velocity: the "
                         "whole bonds' rate from the cells' velocities")
    rh.add_argument("--min-cubes", type=int, default=1, metavar="N",
                    help="leave out the output rows with fewer than N streamer cubes (default 1)")
    rh.add_argument("--fit", default="origin", choices=["origin", "line"],
                    help="origin: sigma = E eps through the origin (default); line: a line with an "
                         "intercept (docs/rheology.md); rheology.json gives the other beside it")

    k = sub.add_parser("compact", help="a small restartable copy of a cell run's run.h5",
                       description="Copy RUN.h5's series, its latest checkpoint and the "
                                   "snapshots at multiples of --every into OUT.h5 (compressed). "
                                   "`pbem run SCENE --out DIR --restart OUT.h5` continues it.",
                       allow_abbrev=False)
    k.add_argument("src", metavar="RUN.h5")
    k.add_argument("dst", metavar="OUT.h5")
    k.add_argument("--every", type=float, default=10.0, metavar="T",
                   help="keep the snapshots at t = 0, T, 2T, ... (default 10) and the last one "
                        "before the checkpoint")

    c = sub.add_parser("converge", help="error against run time for one accuracy knob",
                       description="Solve SCENE once per value of KEY and write "
                                   "DIR/convergence.csv and DIR/convergence.png. A scene with "
                                   "[time] (cells) is run to t_end once per value, into "
                                   "DIR/runs/KEY=V/, and its cells' final positions are "
                                   "compared with the most accurate run's.",
                       epilog=EPILOG_PETSC, allow_abbrev=False)
    c.add_argument("scene")
    c.add_argument("--vary", required=True, metavar="KEY=V1,V2,...",
                   help="e.g. mesh.size=2,1.4,1, ewald.tol=1e-3,1e-5,1e-7 or (cells) "
                        "time.dt=0.04,0.02,0.01")
    c.add_argument("--out", required=True, metavar="DIR")
    c.add_argument("--reference", choices=["auto", "finest"], default="auto",
                   help="auto: the analytic reference when the scene has one, else the finest run")

    sw = sub.add_parser("sweep", help="a campaign of cell runs on Dask (docs/sweeps.md)",
                        description="Run every case x seed of SWEEP.toml into DIR/runs/<name>/ on "
                                    "Dask (a local cluster by default) and write DIR/results.csv "
                                    "and DIR/summary.csv. Again on the same DIR: finished runs are "
                                    "skipped, unfinished ones continue from their checkpoints.",
                        allow_abbrev=False)
    sw.add_argument("sweep", metavar="SWEEP.toml")
    sw.add_argument("--out", required=True, metavar="DIR")
    sw.add_argument("--dry-run", action="store_true",
                    help="print the runs and their estimated cost; run nothing, write nothing")
    sw.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="use the Dask cluster of this scheduler (e.g. tcp://host:8786) instead "
                         "of starting one")
    sw.add_argument("--workers", type=int, default=None, metavar="N",
                    help="worker processes of the local cluster (default: one per core)")
    sw.add_argument("--threads", type=int, default=1, metavar="T",
                    help="numba and BLAS threads of each run, local cluster only (default 1; "
                         "the default workers are then one per T cores): for a campaign's last "
                         "runs, when fewer runs are left than cores")
    sw.add_argument("--only", action="append", default=None, metavar="GLOB",
                    help="run only the runs whose names match this shell pattern (e.g. "
                         "'r_ad=*,seed=2'; again for more); the others are left as they are")
    return p


def _split_petsc(extra: list[str]) -> list[str]:
    """Return the PETSc options among unparsed arguments; anything else is an error."""
    for i, a in enumerate(extra):
        if not a.startswith("-") and (i == 0 or not extra[i - 1].startswith("-")):
            raise InputError(a, "unexpected argument (PETSc options start with '-')")
        if a.startswith("--"):
            raise InputError(a, "unknown option")
    return extra


def main(argv: list[str] | None = None) -> int:
    """Run the pbem command line; return the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    args, extra = parser.parse_known_args(argv)
    try:
        petsc_args = _split_petsc(extra)
        if args.cmd == "scene":
            if petsc_args:
                raise InputError(petsc_args[0], "unexpected argument")
            from pbem.presets import PAPER_INFLUX, paper_scene_toml

            if args.influx is not None and args.no_cells:
                raise InputError("--influx", "sets the cells' influx: not with --no-cells")
            try:
                text = paper_scene_toml(layout=args.layout, variant=args.variant,
                                        cells=not args.no_cells, step=args.step,
                                        influx=PAPER_INFLUX if args.influx is None else args.influx)
            except InputError as e:  # the preset's key is the option's name
                raise InputError(f"--{e.key}", e.message) from None
            try:
                sys.stdout.write(text)
                sys.stdout.flush()
            except BrokenPipeError:  # e.g. `pbem scene paper | head`
                sys.stderr.close()
            return 0
        from pbem import commands

        if args.cmd == "run":
            return commands.run(args.scene, args.out, petsc_args, prefix=args.prefix,
                                slice_z=args.slice, slice_spacing=args.slice_spacing,
                                restart=args.restart)
        if args.cmd == "plot":
            if petsc_args:
                raise InputError(petsc_args[0], "unexpected argument")
            return commands.plot(args.dir, args.snapshots, args.scatter)
        if args.cmd == "rheology":
            if petsc_args:
                raise InputError(petsc_args[0], "unexpected argument")
            return commands.rheology(args.dir, args.window, args.strain, args.rate,
                                     args.min_cubes, args.fit)
        if args.cmd == "compact":
            if petsc_args:
                raise InputError(petsc_args[0], "unexpected argument")
            return commands.compact(args.src, args.dst, args.every)
        if args.cmd == "mesh":
            if petsc_args:
                raise InputError(petsc_args[0], "unexpected argument")
            return commands.mesh(args.scene, args.out)
        if args.cmd == "sweep":
            if petsc_args:
                raise InputError(petsc_args[0], "unexpected argument")
            return commands.sweep(args.sweep, args.out, dry_run=args.dry_run,
                                  scheduler=args.scheduler, workers=args.workers, only=args.only,
                                  threads=args.threads)
        if args.cmd == "converge":
            return commands.converge(args.scene, args.vary, args.out, petsc_args,
                                     reference=args.reference)
    except InputError as e:
        print(f"pbem: error: {e.key}: {e.message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pbem: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - pbem's own fault: one line, the traceback to a file
        print(f"pbem: internal error (a bug in pbem, not in the input): {type(e).__name__}: "
              f"{_first_line(e)}; the full traceback is in {_write_traceback()}", file=sys.stderr)
        return 1
    return 1


def _first_line(e: BaseException) -> str:
    """Return the first line of an exception's message, at most 300 characters."""
    msg = str(e).strip().splitlines()
    return (msg[0] if msg else "")[:300]


def _write_traceback() -> str:
    """Write the current exception's traceback to a new file in the temporary folder; return its path.

    Not into the run's output folder: an error must leave the existing output as it was."""
    import os
    import tempfile
    import time
    import traceback

    fd, path = tempfile.mkstemp(prefix=time.strftime("pbem-traceback-%Y%m%dT%H%M%S-"), suffix=".txt")
    with os.fdopen(fd, "w") as f:
        f.write(f"pbem {' '.join(sys.argv[1:])}\n\n")
        traceback.print_exc(file=f)
    return path


if __name__ == "__main__":
    sys.exit(main())

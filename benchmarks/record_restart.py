"""The run of record's own t* = 1600 state continued 3 t* by `pbem run --restart`: this code against an older checkout.

Usage: .venv/bin/python benchmarks/record_restart.py --base ../base [--span 3] [--repeat 2]
           [--new "time.dt=0.2 time.local=rkc time.tol=0.5 time.local_stages=64 quadrature.cell_reuse=0.05"]

Issue 19's second target: run/progress/streamers-coarse-influx4.h5 (the record's file, today's
checkpoint format) restarted with the record's own scene (out/streamers-coarse-influx4.toml, or the
scene stored in that file) at t_end = 1600 + span, once by this code with the --new
overrides and once by the --base worktree's code (e.g. `git worktree add ../base 3eabbb9`)
as recorded, alternating, --repeat times each, each in its own output folder under
/tmp/record_restart. Prints summary.json's `dynamics.loop_s` (the stepping loop's wall
time, set-up excluded), the ratio old / new of the medians, and l_st and N at the end from
the series, so that the two codes' physical states can be compared (they differ by the
step, not the model). Whole processes on whatever else the machine runs: state the load.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RUNNER = "import sys; sys.path.insert(0, {path!r}); from pbem.cli import main; sys.exit(main(sys.argv[1:]))"


def scene_text(src: Path, t_end: float, sets: list[str]) -> str:
    """Return the TOML of the file's own scene with t_end and the key=value overrides."""
    from pbem.output.runfile import read_root_attrs
    from pbem.scene import dump_toml, parse_value

    raw = json.loads(read_root_attrs(src)["scene_toml"])
    raw.setdefault("time", {})["t_end"] = t_end
    for kv in sets:
        k, v = kv.split("=", 1)
        table, key = k.split(".")
        raw.setdefault(table, {})[key] = parse_value(v)
    return dump_toml(raw)


def one(code: Path, scene: Path, src: Path, out: Path) -> dict:
    """Run `pbem run SCENE --out OUT --restart SRC` with the code at `code`; return its numbers."""
    import h5py

    if out.exists():
        shutil.rmtree(out)
    cmd = [sys.executable, "-c", RUNNER.format(path=str(code)), "run", str(scene), "--out", str(out),
           "--restart", str(src)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   cwd=str(code))
    s = json.loads((out / "summary.json").read_text())
    with h5py.File(out / "run.h5", "r") as h:
        ser = h["series"]
        l_st, n = float(ser["streamer_length"][-1]), int(ser["n_adherent"][-1])
        t = float(ser["t"][-1])
    return {"loop_s": float(s["dynamics"]["loop_s"]), "t": t, "l_st": l_st, "N": n}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", required=True)
    ap.add_argument("--src", default=str(ROOT / "run/progress/streamers-coarse-influx4.h5"))
    ap.add_argument("--span", type=float, default=3.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--new", default="time.dt=0.2 time.local=rkc time.tol=0.5 time.local_stages=64 "
                                     "quadrature.cell_reuse=0.05")
    ap.add_argument("--work", default="/tmp/record_restart")
    a = ap.parse_args()
    src, base = Path(a.src).resolve(), Path(a.base).resolve()
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    from pbem.output.runfile import read_checkpoint, scene_of

    t0 = read_checkpoint(src)[1]["step"] * scene_of(src).time.dt
    t_end = t0 + a.span
    new_scene, old_scene = work / "new.toml", work / "old.toml"
    new_scene.write_text(scene_text(src, t_end, a.new.split()))
    old_scene.write_text(scene_text(src, t_end, []))
    res = {"new": [], "old": []}
    for i in range(a.repeat):
        for which, code, scene in (("old", base, old_scene), ("new", ROOT, new_scene)):
            r = one(code, scene, src, work / f"{which}{i}")
            res[which].append(r)
            print(f"{which} #{i}: loop_s {r['loop_s']:.1f} s, t {r['t']:g}, l_st {r['l_st']:.2f}a, "
                  f"N {r['N']}", flush=True)
    mo = statistics.median(r["loop_s"] for r in res["old"])
    mn = statistics.median(r["loop_s"] for r in res["new"])
    print(f"# {src.name} from t* = {t0:g} to {t_end:g}; new: {a.new}; old ({base}): as recorded")
    print(f"loop_s median: old {mo:.1f} s, new {mn:.1f} s, old/new {mo / mn:.2f}")


if __name__ == "__main__":
    main()

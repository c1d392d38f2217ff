"""Command line contract: bad input is one line on stderr, exit 2, output untouched."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

PBEM = [sys.executable, "-m", "pbem.cli"]


def run(*args, cwd=None):
    return subprocess.run([*PBEM, *args], capture_output=True, text=True, cwd=cwd, timeout=120)


BAD = {
    "unknown_key": ('[domain]\nbox = [50.0, 50.0, 50.0]\ncolour = "red"\n', "domain.colour"),
    "negative_size": ('[mesh]\nsize = -1.0\n', "mesh.size"),
    "flow_length": ('[domain]\nflow = [1.0, 0.0]\n', "domain.flow"),
    "non_numeric": ('[domain]\nbox = [50.0, "x", 50.0]\n', "domain.box[1]"),
    "overlap": ('[domain]\nbox = [50.0, 50.0, 50.0]\n[[bodies]]\nkind = "sphere"\n'
                'center = [0.0, 0.0, 0.0]\nradius = 2.0\n[[bodies]]\nkind = "sphere"\n'
                'center = [49.0, 0.0, 0.0]\nradius = 2.0\n', "bodies[1]"),
    "missing_file": ('[[bodies]]\nkind = "mesh"\nfile = "missing.msh"\n', "bodies[0].file"),
    "not_toml": ('[domain\nbox = 1\n', "scene.toml"),
}
# the time step's and the contact's keys (issue 19), on a one-cell scene
_CELL = '[[cells.place]]\nposition = [0.0, 0.0, 0.0]\n[output]\nevery = 1.0\n'
BAD.update({
    "negative_tol": (_CELL + '[time]\nt_end = 1.0\ntol = -0.1\n', "time.tol"),
    "unknown_scheme": (_CELL + '[time]\nt_end = 1.0\nscheme = "rk4"\n', "time.scheme"),
    "contact_negative": (_CELL.replace("[output]", "[cells]\ncontact = -1.0\n[output]")
                         + '[time]\nt_end = 1.0\nscheme = "ros2"\n', "cells.contact"),
    "contact_too_far": (_CELL.replace("[output]", "[cells]\ncontact = 1e3\ncontact_distance = 3.0\n[output]")
                        + '[time]\nt_end = 1.0\nscheme = "ros2"\n', "cells.contact_distance"),
    "contact_explicit": (_CELL.replace("[output]", "[cells]\ncontact = 1e3\n[output]")
                         + '[time]\nt_end = 1.0\n', "cells.contact"),
    "speed_limit": (_CELL + '[time]\nt_end = 1.0\nspeed_limit = -5\n', "time.speed_limit"),
    "unknown_local": (_CELL + '[time]\nt_end = 1.0\nlocal = "exact"\n', "time.local"),
    "local_stages": (_CELL + '[time]\nt_end = 1.0\nlocal = "rkc"\nlocal_stages = 0\n',
                     "time.local_stages"),
})


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_scene_one_line_exit2_output_kept(tmp_path, name):
    text, key = BAD[name]
    (tmp_path / "scene.toml").write_text(text)
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("previous result\n")
    r = run("run", str(tmp_path / "scene.toml"), "--out", str(out))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert (out / "summary.json").read_text() == "previous result\n"
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]


def test_missing_scene_file(tmp_path):
    r = run("run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_usage_error_is_one_line():
    r = run("run")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_help_for_each_command():
    for cmd in ("run", "mesh", "scene", "converge"):
        r = run(cmd, "--help")
        assert r.returncode == 0 and "usage: pbem" in r.stdout


def test_scene_paper_roundtrip(tmp_path):
    r = run("scene", "paper")
    assert r.returncode == 0
    p = tmp_path / "paper.toml"
    p.write_text(r.stdout)
    from pbem.scene import load_scene

    sc = load_scene(p)
    assert sc.box == (175.0, 50.0, 50.0) and len(sc.bodies) == 6
    # §3.1's run: k* = 100, c* = 1000, r_ad* = 3, r_det* = 12, t* in [0, 1600], 100 wall cells
    a, t, c = sc.adhesion, sc.time, sc.cells
    assert (a.k, a.c, a.r_ad, a.r_det, t.t_end) == (100.0, 1000.0, 3.0, 12.0, 1600.0)
    # influx 2 through the inlet: the reading that reproduces Fig. 3b (issue 22, docs/dynamics.md)
    assert c.wall_adherent == 100 and c.influx_rate == 2.0
    assert (t.dt, t.scheme, t.local, t.tol, t.swept_bonds) == (0.05, "rk2", "heun", 0.2, False)
    r = run("scene", "paper", "--step", "fast")
    p.write_text(r.stdout)
    f = load_scene(p)  # the same scene but its step: rk2-rkc at dt 0.5 (docs/dynamics.md)
    assert (f.time.dt, f.time.local, f.time.tol, f.time.swept_bonds) == (0.5, "rkc", 0.5, True)
    assert (f.time.cluster_radius_max, f.quad.cell_reuse) == (8.0, 0.1)
    assert (f.adhesion, f.cells, f.bodies, f.time.t_end) == (a, c, sc.bodies, t.t_end)
    r = run("scene", "paper", "--influx", "4")  # the run of record's reading, all else equal
    p.write_text(r.stdout)
    r4 = load_scene(p)
    assert r4.cells.influx_rate == 4.0 and r4.raw["cells"] == {**sc.raw["cells"], "influx_rate": 4.0}
    assert (r4.adhesion, r4.time, r4.bodies) == (a, t, sc.bodies)
    for bad in ("0", "-1", "nan", "inf"):
        r = run("scene", "paper", f"--influx={bad}")
        assert r.returncode == 2 and r.stdout == "" and r.stderr.count("\n") == 1, r.stderr
        assert "--influx" in r.stderr and "positive" in r.stderr and "Traceback" not in r.stderr
    r = run("scene", "paper", "--no-cells")
    p.write_text(r.stdout)
    assert r.returncode == 0 and not load_scene(p).dynamic


def test_no_bodies_scene_needs_no_solver(tmp_path):
    (tmp_path / "s.toml").write_text("[domain]\nflow = [1.0, 2.0, 3.0]\n")
    r = run("run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"))
    assert r.returncode == 0, r.stderr
    import json

    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["operator"] is None and s["ewald"] is None and s["bodies"] == []


@pytest.mark.slow
def test_run_writes_summary_and_paraview_fields(tmp_path, cli_env):
    """A fixed sphere in free space: summary.json contract and an XDMF that meshio reads."""
    import json

    import h5py
    import meshio
    import numpy as np

    (tmp_path / "s.toml").write_text('[mesh]\nsize = 0.5\n[[bodies]]\nkind = "sphere"\n'
                                     'name = "ball"\ncenter = [0.0, 0.0, 0.0]\nradius = 1.0\n')
    r = subprocess.run([*PBEM, "run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=300, env=cli_env)
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["bodies"][0]["name"] == "ball" and s["bodies"][0]["kind"] == "sphere"
    assert 0.98 < s["bodies"][0]["force"][0] / (6 * np.pi) < 1.0  # inscribed mesh: from below
    assert s["ewald"] is None and s["ranks"] == 1
    assert s["operator"]["n"] == 3 * s["mesh"]["nodes"] and s["operator"]["condition_estimate"] > 1
    assert set(s["timings"]) >= {"mesh_s", "assemble_s", "factor_s", "solve_s", "total_s"}
    m = meshio.read(tmp_path / "o" / "fields.xdmf")
    t = m.point_data["traction"]
    assert m.cells_dict["triangle"].shape[0] == s["mesh"]["elements"]
    with h5py.File(tmp_path / "o" / "fields.h5") as f:
        assert np.allclose(f["wall/traction"][:], t)
    # the force in summary.json is the integral of the traction in fields.h5
    pts, tri = m.points, m.cells_dict["triangle"]
    area = 0.5 * np.linalg.norm(np.cross(pts[tri[:, 1]] - pts[tri[:, 0]],
                                         pts[tri[:, 2]] - pts[tri[:, 0]]), axis=1)
    F = (t[tri].mean(axis=1) * area[:, None]).sum(0)
    assert np.allclose(F, s["bodies"][0]["force"], rtol=1e-10, atol=1e-10)


def test_mesh_command_writes_vtu_and_counts(tmp_path, own_mesh_dir):
    import json
    import os

    import meshio

    (tmp_path / "s.toml").write_text('[domain]\nbox = [20.0, 20.0, 10.0]\n[mesh]\nsize = 1.0\n'
                                     '[[bodies]]\nkind = "pillar"\nsection = "square"\n'
                                     'center = [0.0, 10.0]\nside = 6.0\n')
    env = dict(os.environ, PBEM_MESH_DIR=str(own_mesh_dir))  # its own cache: looked at below
    r = subprocess.run([*PBEM, "mesh", str(tmp_path / "s.toml"), "--out", str(tmp_path / "m")],
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    info = json.loads((tmp_path / "m" / "mesh.json").read_text())
    m = meshio.read(tmp_path / "m" / "mesh.vtu")
    tri = m.cells_dict["triangle"]
    assert len(tri) == info["elements"]
    # the pillar crosses the face x = 0 and spans z: merged it is a torus (V - E + F = 0),
    # displayed unmerged it is an open tube; its lateral area is exactly 4 * side * Lz
    p = m.points
    area = 0.5 * np.linalg.norm(np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]),
                                axis=1).sum()
    assert abs(area - 4 * 6.0 * 10.0) < 1e-9
    assert info["nodes"] == info["elements"] // 2
    assert list((tmp_path / "meshes").glob("*.vtu"))


@pytest.mark.slow
def test_run_slice_velocity_matches_stokes_solution(tmp_path, cli_env):
    """--slice Z writes the velocity on a plane; for a fixed sphere it is Stokes' solution."""
    import h5py

    (tmp_path / "s.toml").write_text('[mesh]\nsize = 0.4\n[[bodies]]\nkind = "sphere"\n'
                                     'center = [0.0, 0.0, 0.0]\nradius = 1.0\n')
    r = subprocess.run([*PBEM, "run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"),
                        "--slice", "0.5", "--slice-spacing", "0.5"],
                       capture_output=True, text=True, timeout=300, env=cli_env)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "o" / "slice.png").stat().st_size > 1000
    assert "slice.h5:/velocity_3d" in (tmp_path / "o" / "slice.xdmf").read_text()
    with h5py.File(tmp_path / "o" / "slice.h5") as f:
        x, y, u = f["x"][:], f["y"][:], f["velocity"][:]
    X, Y = np.meshgrid(x, y)
    P = np.stack([X, Y, np.full_like(X, 0.5)], axis=-1)
    rr = np.linalg.norm(P, axis=-1)
    out = rr > 1.3
    U = np.array([1.0, 0.0, 0.0])
    xu = P @ U
    exact = (U - 0.75 * (U / rr[..., None] + P * (xu / rr ** 3)[..., None])
             - 0.25 * (U / rr[..., None] ** 3 - 3 * P * (xu / rr ** 5)[..., None]))
    assert np.max(np.abs(u[out] - exact[out])) < 0.02
    assert np.max(np.linalg.norm(u[rr < 0.8], axis=-1)) < 0.02  # inside the fixed sphere: at rest


def _cell_scene(tmp_path, **time):
    t = {"t_end": 2.0, "dt": 0.1, **time}
    lines = ["[cells]", "[[cells.place]]", "position = [0.0, 0.0, 0.0]", 'state = "wall"',
             "[[cells.place]]", "position = [2.5, 0.0, 0.0]",
             "[adhesion]", "k = 10.0", "c = 20.0", "[time]"]
    lines += [f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"' for k, v in t.items()]
    lines += ["[output]", "every = 0.5", "checkpoint_every = 1.0"]
    p = tmp_path / "cells.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


@pytest.mark.slow
def test_restart_changes_step_and_scheme(tmp_path):
    """A restart may take another time.dt and time.scheme; a checkpoint off the new grid is refused."""
    import h5py

    out = tmp_path / "o"
    r = run("run", str(_cell_scene(tmp_path, t_end=2.1)), "--out", str(out))
    assert r.returncode == 0, r.stderr
    before = (out / "run.h5").read_bytes()
    r = run("run", str(_cell_scene(tmp_path, t_end=3.0, dt=0.25)), "--out", str(out),
            "--restart", str(out / "run.h5"))  # 2.1 / 0.25 = 8.4 steps
    assert r.returncode == 2 and r.stderr.startswith("pbem: error: time.dt") and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and (out / "run.h5").read_bytes() == before
    r = run("run", str(_cell_scene(tmp_path, t_end=3.0, dt=0.05, scheme="ros2")), "--out",
            str(out), "--restart", str(out / "run.h5"))
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())["dynamics"]
    assert s["steps_this_run"] == 18 and s["scheme"] == "ros2" and s["dt"] == 0.05
    with h5py.File(out / "run.h5", "r") as h:
        t = h["series/t"][()]
        assert t[-1] == 3.0 and np.all(np.diff(t) > 0)
        log = json.loads(h.attrs["restarts"])
    assert log[-1]["changed"] == {"dt": [0.1, 0.05], "scheme": ["rk2", "ros2"]}, log


@pytest.mark.slow
def test_cell_run_outputs_restart_and_plot(tmp_path):
    """A cell run writes run.h5/.xdmf/summary/plot; refuses to overwrite; restarts; plots."""
    import h5py

    sc = _cell_scene(tmp_path)
    out = tmp_path / "o"
    r = run("run", str(sc), "--out", str(out))
    assert r.returncode == 0, r.stderr
    for f in ("run.h5", "run.xdmf", "summary.json", "streamer.png"):
        assert (out / f).is_file(), f
    s = json.loads((out / "summary.json").read_text())
    assert s["streamer"]["window"][0] == 0.5 and s["dynamics"]["steps_this_run"] == 20
    assert s["streamer"]["dissociations"]["count"] == 0  # one bond that holds: l_st never falls
    with h5py.File(out / "run.h5", "r") as h:
        assert list(h["series/t"][()]) == [0.0, 0.5, 1.0, 1.5, 2.0]
    before = (out / "run.h5").read_bytes()
    r = run("run", str(sc), "--out", str(out))  # a fresh start must not overwrite
    assert r.returncode == 2 and "--out" in r.stderr and "Traceback" not in r.stderr
    assert (out / "run.h5").read_bytes() == before
    other = tmp_path / "other.toml"
    other.write_text(sc.read_text().replace("k = 10.0", "k = 11.0"))
    r = run("run", str(other), "--out", str(out), "--restart", str(out / "run.h5"))
    assert r.returncode == 2 and "--restart" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert (out / "run.h5").read_bytes() == before
    r = run("run", str(_cell_scene(tmp_path, t_end=3.0)), "--out", str(out),
             "--restart", str(out / "run.h5"))
    assert r.returncode == 0, r.stderr
    with h5py.File(out / "run.h5", "r") as h:
        assert h["series/t"][-1] == 3.0 and len(h["snapshots"]) == 7
    (out / "streamer.png").unlink()
    r = run("plot", str(out), "--snapshots", "1.2")
    assert r.returncode == 0 and (out / "streamer.png").stat().st_size > 5000
    st = json.loads((out / "summary.json").read_text())["streamer"]  # the t_end = 3 run's
    line = next(ln for ln in (r.stdout + r.stderr).splitlines() if "streamer: mean length" in ln)
    assert f"mean length {st['mean_length']:.3g} a" in line and f"({st['rows_averaged']} rows)" in line
    assert "the run is at t* = 3 of 3" in line, line
    assert (out / "snapshot_t1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # nearest: t = 1
    r = run("plot", str(out), "--snapshots", "soon")
    assert r.returncode == 2 and "--snapshots" in r.stderr
    r = run("plot", str(tmp_path))
    assert r.returncode == 2 and "DIR" in r.stderr


@pytest.mark.slow
def test_sigterm_ends_a_cell_run_with_a_checkpoint_it_resumes_from(tmp_path):
    """SIGTERM mid-run: one line naming the restart, status 143, run.h5 resumes to t_end."""
    import h5py
    import signal

    out = tmp_path / "o"
    p = subprocess.Popen([*PBEM, "run", str(_cell_scene(tmp_path, t_end=1e4, dt=0.01)),
                          "--out", str(out)], stderr=subprocess.PIPE, text=True)
    lines = []
    for line in p.stderr:  # the handlers are in place once the loop announces itself
        lines.append(line)
        if "stepping t = 0" in line:
            p.send_signal(signal.SIGTERM)
            break
    rest = p.stderr.read()
    assert p.wait(timeout=120) == 128 + signal.SIGTERM, "".join(lines) + rest
    assert "Traceback" not in rest and len(rest.strip().splitlines()) == 1, rest
    assert "stopped by SIGTERM" in rest and f"--restart {out / 'run.h5'}" in rest
    with h5py.File(out / "run.h5", "r") as h:
        t_stop = float(rest.split("at t = ")[1].split(",")[0])
        assert h["series/t"][-1] <= t_stop
    r = run("run", str(_cell_scene(tmp_path, t_end=t_stop + 1.0, dt=0.01)), "--out", str(out),
            "--restart", str(out / "run.h5"))
    assert r.returncode == 0, r.stderr
    with h5py.File(out / "run.h5", "r") as h:
        assert h["series/t"][-1] == 0.5 * int((t_stop + 1.0) / 0.5 + 1e-9)  # every = 0.5


def test_bad_restart_file_is_one_line(tmp_path):
    sc = _cell_scene(tmp_path)
    bad = tmp_path / "junk.h5"
    bad.write_text("not hdf5")
    r = run("run", str(sc), "--out", str(tmp_path / "o"), "--restart", str(bad))
    assert r.returncode == 2 and "--restart" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def blowup_scene() -> str:
    """Return run/scenes/single_bond.toml made unstable: k* = 1e4, a bond that never breaks, Euler at dt = 0.1."""
    text = (Path(__file__).resolve().parents[1] / "run" / "scenes" / "single_bond.toml").read_text()
    for a, b in (("k = 10.0", "k = 10000.0"), ("c = 20.0", "c = 1000000.0"),
                 ("r_det = 12.0", "r_det = 1e300"), ("dt = 0.01", 'dt = 0.1\nscheme = "euler"'),
                 ("checkpoint_every = 10.0", "checkpoint_every = 0.5")):
        assert a in text, a
        text = text.replace(a, b)
    return text


@pytest.mark.parametrize("limit, said", [
    ("", "moved at"),  # time.speed_limit's default, 1000 |v_inf|, comes first
    ("speed_limit = 1e300\n", "cell 1 moved to")])  # then only BLOWUP_BOUND (or NaN) stops it
def test_a_blow_up_stops_the_run_with_status_3_one_line_and_no_runaway_value_written(
        tmp_path, capsys, limit, said):
    """Forward Euler at lambda dt = 53 on a bond that never breaks grows x52 per step (exact
    property of the scheme): the run stops at the step that takes a cell beyond
    time.speed_limit, or past BLOWUP_BOUND, says so in one line naming the cell, and run.h5
    ends at the last finite checkpoint and output row."""
    import h5py

    from pbem.cells.step import BLOWUP_BOUND
    from pbem.cli import main

    scene = tmp_path / "b.toml"
    scene.write_text(blowup_scene().replace('scheme = "euler"', 'scheme = "euler"\n' + limit))
    out = tmp_path / "o"
    assert main(["run", str(scene), "--out", str(out)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert "Traceback" not in "\n".join(err)
    last = err[-1]
    assert last.startswith("pbem: blow-up in the step from t = ") and said in last, last
    if limit == "":
        assert "cell 1 at [" in last and "beyond time.speed_limit = 1000" in last, last
    t_blow = float(last.split("from t = ")[1].split(":")[0])
    t_ck = float(last.split("keeps the checkpoint at t = ")[1].split(" ")[0])
    assert 0.0 < t_blow < 30.0 and t_blow - 0.5 < t_ck <= t_blow, last
    with h5py.File(out / "run.h5", "r") as f:
        s = f["series"]
        assert all(np.isfinite(s[k][()]).all() for k in s)
        assert t_blow - 0.5 < s["t"][-1] <= t_blow + 1e-9  # no row of the failed step
        assert f["checkpoint"].attrs["step"] == round(t_ck / 0.1)
        pos = f["checkpoint"]["pos"][()]
        assert np.isfinite(pos).all() and np.abs(pos).max() < BLOWUP_BOUND
    assert not (out / "summary.json").exists()


def test_rheology_bad_input(tmp_path):
    """pbem rheology: no run.h5, a malformed window, a window without 3 rows, an unknown reading,
    a bad minimum cube count: one line, status 2, nothing written."""
    def pbem(*a):
        p = subprocess.run([sys.executable, "-m", "pbem.cli", "rheology", *a], capture_output=True,
                           text=True)
        return p.returncode, p.stderr.strip()

    rc, err = pbem(str(tmp_path))
    assert rc == 2 and err.count("\n") == 0 and "DIR" in err and "run.h5" in err, err
    src = Path(__file__).resolve().parent.parent / "run" / "progress" / "streamers-coarse-influx4.h5"
    d = tmp_path / "run"
    d.mkdir()
    (d / "run.h5").symlink_to(src)
    rc, err = pbem(str(d), "--window", "5")
    assert rc == 2 and "--window" in err and "T0,T1" in err and "Traceback" not in err, err
    rc, err = pbem(str(d), "--window", "1601,1700")
    assert rc == 2 and "--window" in err and "need at least 3" in err, err
    # the readings and the minimum cube count (docs/rheology.md)
    for opt, bad, what in (("--strain", "whole", "invalid choice"), ("--rate", "total", "invalid choice"),
                           ("--min-cubes", "x", "invalid int"), ("--min-cubes", "0", ">= 1")):
        rc, err = pbem(str(d), opt, bad)
        assert rc == 2 and err.count("\n") == 0 and opt in err and what in err, err
        assert "Traceback" not in err, err
    rc, err = pbem(str(d), "--window", "400,480", "--min-cubes", "100000")
    assert rc == 2 and "--min-cubes" in err and "need at least 3" in err, err
    assert not (d / "rheology.json").exists()

"""Run time-series output: run.h5 (series, snapshots, checkpoint), run.xdmf, streamer.png."""

import json
import math
import subprocess
import sys
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from pbem.output import runfile as runio
from pbem.errors import InputError
from pbem.output.matplotlib import plot_run, series_figure
from pbem.output.runfile import (RunFile, read_checkpoint, read_series, read_snapshot,
                                 write_xdmf)


def row(t, **extra):
    r = dict(t=float(t), streamer_length=0.5 * t, n_adherent=100 + int(t), n_cells=200,
             n_bonds=3 * int(t), n_detachments=int(t) // 3)
    r.update(extra)
    return r


def cells(n, seed=0, first_id=10):
    """Return ids (shuffled, not 0..n-1), positions, states and a chain of bonds."""
    rng = np.random.default_rng(seed)
    ids = rng.permutation(np.arange(first_id, first_id + n))
    pos = rng.random((n, 3)) * [175.0, 50.0, 50.0]
    st = rng.integers(0, 3, n)
    bonds = np.stack([ids[:-1], ids[1:]], axis=1) if n > 1 else np.zeros((0, 2), int)
    return ids, pos, st, bonds


def new_run(tmp_path, attrs=None):
    return RunFile.create(tmp_path / "run.h5", attrs or {"pbem_version": "0.1.0", "seed": 7})


# -- series -------------------------------------------------------------------------------------
def test_series_roundtrip_buffered_and_extra_columns(tmp_path, monkeypatch):
    monkeypatch.setattr(runio, "_SERIES_BUFFER", 7)  # cross the buffer boundary a few times
    with new_run(tmp_path) as rf:
        for i in range(20):
            rf.append_series(row(i, n_shed=np.int32(i % 4), wall_time_s=0.25 * i))
            if i == 9:
                rf.flush()
                assert len(read_series(tmp_path / "run.h5")["t"]) == 10
    s = read_series(tmp_path / "run.h5")
    assert set(s) == set(runio.SERIES_REQUIRED) | {"n_shed", "wall_time_s"}
    assert np.array_equal(s["t"], np.arange(20.0)) and s["t"].dtype == np.float64
    assert np.array_equal(s["n_adherent"], 100 + np.arange(20))
    assert s["n_adherent"].dtype == np.int64
    assert np.array_equal(s["n_shed"], np.arange(20) % 4) and s["n_shed"].dtype == np.int64
    assert np.allclose(s["wall_time_s"], 0.25 * np.arange(20))
    assert np.allclose(s["streamer_length"], 0.5 * np.arange(20))
    with h5py.File(tmp_path / "run.h5") as f:
        ds = f["series/t"]
        assert ds.maxshape == (None,) and ds.chunks is not None


def test_series_rejects_rows_that_do_not_fit(tmp_path):
    with new_run(tmp_path) as rf:
        bad_first = row(0)
        del bad_first["n_bonds"]
        with pytest.raises(ValueError, match="n_bonds"):
            rf.append_series(bad_first)
        rf.append_series(row(0, n_shed=1))
        with pytest.raises(ValueError, match="n_shed"):
            rf.append_series(row(1))  # a column missing
        with pytest.raises(ValueError, match="extra"):
            rf.append_series(row(1, n_shed=1, extra=2.0))
        with pytest.raises(ValueError, match="integers"):
            rf.append_series(row(1, n_shed=1.5))
        with pytest.raises(TypeError):
            rf.append_series(row(1, n_shed="three"))
        rf.append_series(row(1, n_shed=2.0))  # an integral float is fine in an int column
    s = read_series(tmp_path / "run.h5")
    assert list(s["t"]) == [0.0, 1.0] and list(s["n_shed"]) == [1, 2]


# -- snapshots ----------------------------------------------------------------------------------
def test_snapshot_roundtrip_with_extras_and_empty_ones(tmp_path):
    ids, pos, st, bonds = cells(7)
    force = np.random.default_rng(1).random((7, 3))
    tension = np.linspace(0.0, 1.0, 6)
    with new_run(tmp_path) as rf:
        assert rf.write_snapshot(0.5, ids, pos, st, bonds, extra_cells={"force": force},
                                 extra_bonds={"tension": tension}) == 0
        assert rf.write_snapshot(1.0, [], np.zeros((0, 3)), [], []) == 1
        assert rf.write_snapshot(1.5, ids[:3], pos[:3], st[:3], np.zeros((0, 2), int)) == 2
    p = tmp_path / "run.h5"
    s = read_snapshot(p, 0)
    assert s.t == 0.5 and np.array_equal(s.ids, ids) and np.array_equal(s.positions, pos)
    assert np.array_equal(s.states, st) and s.states.dtype == np.int8
    assert np.array_equal(s.bonds, bonds) and s.bonds.dtype == np.int64
    assert np.array_equal(s.ids[s.bond_index], bonds)
    assert np.array_equal(s.extra_cells["force"], force)
    assert np.array_equal(s.extra_bonds["tension"], tension)
    e = read_snapshot(p, 1)
    assert e.t == 1.0 and e.ids.shape == (0,) and e.positions.shape == (0, 3)
    assert e.bonds.shape == (0, 2) and e.bond_index.shape == (0, 2) and e.states.shape == (0,)
    assert e.extra_cells == {} and e.extra_bonds == {}
    c = read_snapshot(p, 2)
    assert c.ids.shape == (3,) and c.bonds.shape == (0, 2)
    with h5py.File(p) as f:
        names = json.loads(f["snapshots"].attrs["state_names"])
        assert names == {"0": "free", "1": "bonded", "2": "wall"}
        assert sorted(f["snapshots"]) == ["000000", "000001", "000002"]
        assert f["snapshots/000000"].attrs["t"] == 0.5


def test_snapshot_rejects_bad_input_without_writing(tmp_path):
    ids, pos, st, bonds = cells(4)
    with new_run(tmp_path) as rf:
        with pytest.raises(ValueError, match="unknown cell id 999"):
            rf.write_snapshot(0.0, ids, pos, st, [[ids[0], 999]])
        with pytest.raises(ValueError, match="unique"):
            rf.write_snapshot(0.0, [1, 1, 2, 3], pos, st, [])
        with pytest.raises(ValueError, match="state"):
            rf.write_snapshot(0.0, ids, pos, [0, 1, 2, 5], [])
        with pytest.raises(ValueError, match="positions"):
            rf.write_snapshot(0.0, ids, pos[:3], st, [])
        with pytest.raises(ValueError, match="force"):
            rf.write_snapshot(0.0, ids, pos, st, [], extra_cells={"force": np.zeros((3, 3))})
        with pytest.raises(ValueError, match="core"):
            rf.write_snapshot(0.0, ids, pos, st, [], extra_cells={"position": pos})
        assert rf.write_snapshot(0.0, ids, pos, st, bonds) == 0
    with h5py.File(tmp_path / "run.h5") as f:
        assert list(f["snapshots"]) == ["000000"]


# -- checkpoint ---------------------------------------------------------------------------------
def _odd_arrays():
    rng = np.random.default_rng(42)
    f64 = rng.standard_normal(17)
    f64[:4] = [np.nan, -0.0, np.inf, -np.inf]
    bits = f64.view(np.uint64)
    bits[0] |= np.uint64(0x1234)  # a NaN with a payload must survive bit for bit
    return {
        "f64": f64,
        "f32": rng.standard_normal((3, 4)).astype(np.float32),
        "f16": rng.standard_normal(5).astype(np.float16),
        "big_endian": rng.standard_normal(6).astype(">f8"),
        "i8": rng.integers(-128, 127, 9, dtype=np.int8),
        "i16": rng.integers(-2**15, 2**15 - 1, 9, dtype=np.int16),
        "i32": rng.integers(-2**31, 2**31 - 1, (2, 5), dtype=np.int32),
        "i64": np.array([np.iinfo(np.int64).min, -1, 0, np.iinfo(np.int64).max]),
        "u8": rng.integers(0, 255, 4, dtype=np.uint8),
        "u64": np.array([0, 2**64 - 1], dtype=np.uint64),
        "flags": rng.random(11) > 0.5,
        "c128": rng.standard_normal(3) + 1j * rng.standard_normal(3),
        "raw": np.array([b"abc", b"\x00\xff", b""], dtype="S3"),
        "scalar": np.array(3.25),
        "empty": np.zeros(0, dtype=np.int64),
        "empty_3d": np.zeros((3, 0, 2)),
        "fortran": np.asfortranarray(rng.standard_normal((4, 3))),
        "bonds": rng.integers(0, 1000, (8, 2)),
    }


def test_checkpoint_bit_for_bit_and_generator_restore(tmp_path):
    rng = np.random.default_rng(2024)
    rng.random(13)  # a generator part way through its stream
    state = json.dumps(rng.bit_generator.state)
    expected_draws = rng.random(50)
    arrays = _odd_arrays()
    attrs = {"t": 12.5, "step": 2**62 + 3, "rng": state, "scene": "[domain]\nbox = [1.0]\n",
             "note": "ünïcödé", "empty": "", "flag": True, "f32": np.float32(0.5),
             "i16": np.int16(-3), "nan": float("nan")}
    with new_run(tmp_path) as rf:
        rf.write_checkpoint(arrays, attrs)
    got, gattrs = read_checkpoint(tmp_path / "run.h5")
    assert set(got) == set(arrays)
    for k, a in arrays.items():
        b = got[k]
        assert b.dtype == a.dtype and b.shape == a.shape, k
        assert b.tobytes() == np.ascontiguousarray(a).tobytes(), k
    assert set(gattrs) == set(attrs)
    for k, v in attrs.items():
        want = v.item() if isinstance(v, np.generic) else v
        assert type(gattrs[k]) is type(want), k
        assert gattrs[k] == want or (isinstance(want, float) and math.isnan(want)), k
    g2 = np.random.default_rng()
    g2.bit_generator.state = json.loads(gattrs["rng"])
    assert np.array_equal(g2.random(50), expected_draws)


def test_checkpoint_rejects_what_it_cannot_round_trip(tmp_path):
    with new_run(tmp_path) as rf:
        with pytest.raises(TypeError):
            rf.write_checkpoint({"names": np.array(["a", "b"])}, {})
        with pytest.raises(TypeError):
            rf.write_checkpoint({"obj": np.array([{}, None])}, {})
        with pytest.raises(TypeError):
            rf.write_checkpoint({}, {"list": [1, 2]})
        with pytest.raises(ValueError):
            rf.write_checkpoint({"a/b": np.zeros(2)}, {})
        with pytest.raises(ValueError):
            rf.write_checkpoint({}, {"_pbem_complete": 1})
    with pytest.raises(InputError, match="no checkpoint"):
        read_checkpoint(tmp_path / "run.h5")


def test_checkpoint_overwrite_keeps_only_the_latest(tmp_path):
    big = np.random.default_rng(3).random(100_000)  # 800 kB
    with new_run(tmp_path) as rf:
        rf.write_checkpoint({"a": np.arange(5), "b": big}, {"t": 1.0, "only_in_first": "x"})
        rf.write_checkpoint({"c": np.arange(3.0)}, {"t": 2.0})
        for i in range(20):
            rf.write_checkpoint({"c": np.arange(3.0), "b": big + i}, {"t": 3.0 + i})
    for i in range(6):  # restarts: freed space is remembered across closing the file
        with RunFile.open_for_restart(tmp_path / "run.h5") as rf:
            rf.write_checkpoint({"c": np.arange(3.0), "b": big - i}, {"t": 50.0 + i})
            rf.write_checkpoint({"c": np.arange(3.0), "b": big + i}, {"t": 60.0 + i})
    with RunFile.open_for_restart(tmp_path / "run.h5") as rf:
        rf.write_checkpoint({"c": np.arange(3.0)}, {"t": 99.0})
    arrays, attrs = read_checkpoint(tmp_path / "run.h5")
    assert set(arrays) == {"c"} and attrs == {"t": 99.0}
    with h5py.File(tmp_path / "run.h5") as f:
        assert "checkpoint_new" not in f and set(f["checkpoint"]) == {"c"}
    # the space of replaced checkpoints is reused, not piled up
    assert (tmp_path / "run.h5").stat().st_size < 4 * big.nbytes


def _fail_on(monkeypatch, name, after=0):
    """Make h5py.Group.<name> raise on its (after+1)-th call: a crash inside a write."""
    orig = getattr(h5py.Group, name)
    calls = [0]

    def boom(self, *a, **k):
        calls[0] += 1
        if calls[0] > after:
            raise RuntimeError("simulated crash")
        return orig(self, *a, **k)

    monkeypatch.setattr(h5py.Group, name, boom)


def test_crash_while_writing_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    rf = new_run(tmp_path)
    rf.write_checkpoint({"x": np.arange(4)}, {"t": 1.0})
    _fail_on(monkeypatch, "create_dataset", after=1)
    with pytest.raises(RuntimeError, match="simulated"):
        rf.write_checkpoint({"x": np.arange(4) + 10, "y": np.ones(3), "z": np.ones(2)}, {"t": 2.0})
    monkeypatch.undo()
    rf.close()
    with h5py.File(tmp_path / "run.h5") as f:
        assert "checkpoint_new" in f  # the half-written one is there, unmarked
        assert "_pbem_complete" not in f["checkpoint_new"].attrs
    arrays, attrs = read_checkpoint(tmp_path / "run.h5")
    assert attrs == {"t": 1.0} and np.array_equal(arrays["x"], np.arange(4))
    RunFile.open_for_restart(tmp_path / "run.h5").close()
    with h5py.File(tmp_path / "run.h5") as f:
        assert "checkpoint_new" not in f and "checkpoint" in f


def test_crash_after_the_new_one_is_complete_recovers_it(tmp_path, monkeypatch):
    rf = new_run(tmp_path)
    rf.write_checkpoint({"x": np.arange(4)}, {"t": 1.0})
    _fail_on(monkeypatch, "move")  # /checkpoint deleted, /checkpoint_new not yet moved
    with pytest.raises(RuntimeError, match="simulated"):
        rf.write_checkpoint({"x": np.arange(4) + 10}, {"t": 2.0})
    monkeypatch.undo()
    rf.close()
    with h5py.File(tmp_path / "run.h5") as f:
        assert "checkpoint" not in f and "checkpoint_new" in f
    arrays, attrs = read_checkpoint(tmp_path / "run.h5")
    assert attrs == {"t": 2.0} and np.array_equal(arrays["x"], np.arange(4) + 10)
    RunFile.open_for_restart(tmp_path / "run.h5").close()
    with h5py.File(tmp_path / "run.h5") as f:
        assert "checkpoint_new" not in f
    assert read_checkpoint(tmp_path / "run.h5")[1] == {"t": 2.0}


def test_unmarked_checkpoint_new_is_ignored_and_marked_one_wins(tmp_path):
    with new_run(tmp_path) as rf:
        rf.write_checkpoint({"x": np.arange(3)}, {"t": 1.0})
    with h5py.File(tmp_path / "run.h5", "r+") as f:
        g = f.create_group("checkpoint_new")
        g["x"] = np.arange(3) + 5
        g.attrs["t"] = 2.0
        g.attrs["_pbem_manifest"] = json.dumps({"x": [g["x"].dtype.str, [3]]})
    assert read_checkpoint(tmp_path / "run.h5")[1] == {"t": 1.0}
    with h5py.File(tmp_path / "run.h5", "r+") as f:
        f["checkpoint_new"].attrs["_pbem_complete"] = True
    arrays, attrs = read_checkpoint(tmp_path / "run.h5")
    assert attrs == {"t": 2.0} and np.array_equal(arrays["x"], np.arange(3) + 5)


CRASH = """
import os, sys
import h5py, numpy as np
from pbem.output.runfile import RunFile
rf = RunFile.create(sys.argv[1], {})
rf.append_series(dict(t=0.0, streamer_length=0.0, n_adherent=1, n_cells=1, n_bonds=0,
                      n_detachments=0))
rf.write_checkpoint({"x": np.arange(100000.0)}, {"t": 1.0})
if sys.argv[2] == "mid":
    orig, n = h5py.Group.create_dataset, [0]
    def cd(self, *a, **k):
        n[0] += 1
        if n[0] == 2:
            os._exit(3)
        return orig(self, *a, **k)
    h5py.Group.create_dataset = cd
else:
    h5py.Group.move = lambda self, a, b: os._exit(3)
rf.write_checkpoint({"x": np.arange(100000.0) + 1, "y": np.ones(100000)}, {"t": 2.0})
"""


@pytest.mark.parametrize("where,t", [("mid", 1.0), ("move", 2.0)])
def test_killed_process_leaves_a_valid_checkpoint(tmp_path, where, t):
    p = tmp_path / "run.h5"
    r = subprocess.run([sys.executable, "-c", CRASH, str(p), where], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 3, r.stderr  # died by os._exit, no cleanup, no h5py close
    arrays, attrs = read_checkpoint(p)
    assert attrs == {"t": t}
    assert np.array_equal(arrays["x"], np.arange(100000.0) + (t - 1.0))
    assert list(read_series(p)["t"]) == [0.0]  # the row buffered before the checkpoint
    with RunFile.open_for_restart(p) as rf:
        rf.truncate_after(attrs["t"])
    assert read_checkpoint(p)[1] == {"t": t}


# -- restart ------------------------------------------------------------------------------------
def test_truncate_after_drops_later_rows_and_snapshots(tmp_path):
    ids, pos, st, bonds = cells(5)
    with new_run(tmp_path) as rf:
        for i in range(10):
            rf.append_series(row(i))
            if i % 2 == 0:
                rf.write_snapshot(float(i), ids, pos + i, st, bonds)
            if i == 4:
                rf.write_checkpoint({"pos": pos + i}, {"t": float(i)})
    p = tmp_path / "run.h5"
    arrays, attrs = read_checkpoint(p)
    with RunFile.open_for_restart(p) as rf:
        rf.truncate_after(attrs["t"])
        assert np.array_equal(read_series(p)["t"], np.arange(5.0))
        assert rf.write_snapshot(5.0, ids, arrays["pos"], st, bonds) == 3
        rf.append_series(row(5))
    assert np.array_equal(read_series(p)["t"], np.arange(6.0))
    with h5py.File(p) as f:
        assert sorted(f["snapshots"]) == ["000000", "000001", "000002", "000003"]
        assert [f[f"snapshots/{k:06d}"].attrs["t"] for k in range(4)] == [0.0, 2.0, 4.0, 5.0]
    times = [float(e.get("Value")) for e in ET.parse(tmp_path / "run.xdmf").iter("Time")]
    assert times == [0.0, 2.0, 4.0, 5.0]


def test_restart_drops_incomplete_snapshot_and_ragged_series(tmp_path):
    ids, pos, st, bonds = cells(4)
    with new_run(tmp_path) as rf:
        for i in range(3):
            rf.append_series(row(i))
        rf.write_snapshot(0.0, ids, pos, st, bonds)
        rf.write_checkpoint({"pos": pos}, {"t": 2.0})
    p = tmp_path / "run.h5"
    with h5py.File(p, "r+") as f:  # a crash halfway through a snapshot and a series row
        g = f.create_group("snapshots/000001")
        g["id"] = ids
        f["series/t"].resize((4,))
    RunFile.open_for_restart(p).close()
    assert all(len(v) == 3 for v in read_series(p).values())
    with h5py.File(p) as f:
        assert list(f["snapshots"]) == ["000000"]
    with RunFile.open_for_restart(p) as rf:
        assert rf.write_snapshot(1.0, ids, pos, st, bonds) == 1
    assert read_snapshot(p, 1).t == 1.0


def test_create_refuses_to_overwrite(tmp_path):
    ids, pos, st, bonds = cells(3)
    with new_run(tmp_path, {"pbem_version": "0.1.0", "seed": 7, "scale": 1.5}) as rf:
        rf.append_series(row(0))
        rf.write_snapshot(0.0, ids, pos, st, bonds)
    p = tmp_path / "run.h5"
    before = p.read_bytes()
    xdmf_before = (tmp_path / "run.xdmf").read_bytes()
    with pytest.raises(FileExistsError):
        RunFile.create(p, {"seed": 8})
    assert p.read_bytes() == before and (tmp_path / "run.xdmf").read_bytes() == xdmf_before
    other = tmp_path / "notes.h5"
    other.write_text("not mine\n")
    with pytest.raises(FileExistsError):
        RunFile.create(other, {})
    assert other.read_text() == "not mine\n"
    with h5py.File(p) as f:
        attrs = {k: runio._py_scalar(v) for k, v in f.attrs.items()}
    assert attrs == {"pbem_version": "0.1.0", "seed": 7, "scale": 1.5}


# -- XDMF ---------------------------------------------------------------------------------------
XDMF_DTYPE = {("Float", "8"): np.float64, ("Float", "4"): np.float32, ("Int", "8"): np.int64,
              ("Int", "4"): np.int32, ("Int", "1"): np.int8}


def _write_mixed_run(tmp_path):
    """Snapshots: full with extras, empty, cells without bonds, full again."""
    ids, pos, st, bonds = cells(6)
    rng = np.random.default_rng(5)
    with new_run(tmp_path) as rf:
        rf.write_snapshot(0.0, ids, pos, st, bonds,
                          extra_cells={"force": rng.random((6, 3)), "age": rng.random(6)},
                          extra_bonds={"tension": rng.random(5), "rest": rng.random((5, 3))})
        rf.write_snapshot(0.5, [], np.zeros((0, 3)), [], [])
        rf.write_snapshot(1.0, ids[:2], pos[:2], st[:2], np.zeros((0, 2), int))
        rf.write_snapshot(1.5, ids, pos * 1.01, st, bonds[:2],
                          extra_cells={"flag": np.ones(6, bool)})  # bool: not in the XDMF
    return tmp_path / "run.h5", tmp_path / "run.xdmf"


def test_xdmf_references_existing_datasets_with_matching_shapes(tmp_path):
    h5, xdmf = _write_mixed_run(tmp_path)
    root = ET.parse(xdmf).getroot()
    assert root.tag == "Xdmf" and root.get("Version") == "3.0"
    (domain,) = root
    (temporal,) = domain
    assert temporal.get("GridType") == "Collection"
    assert temporal.get("CollectionType") == "Temporal"
    steps = list(temporal)
    assert [float(s.find("Time").get("Value")) for s in steps] == [0.0, 0.5, 1.0, 1.5]
    assert all(s.get("CollectionType") == "Spatial" for s in steps)
    names = [[g.get("Name") for g in s.findall("Grid")] for s in steps]
    assert names == [["cells", "bonds"], [], ["cells"], ["cells", "bonds"]]
    n_items = 0
    with h5py.File(h5) as f:
        for item in root.iter("DataItem"):
            assert item.get("Format") == "HDF"
            fname, path = item.text.split(":")
            assert fname == "run.h5"
            ds = f[path]
            assert tuple(int(d) for d in item.get("Dimensions").split()) == ds.shape
            assert 0 not in ds.shape  # no empty DataItems
            assert XDMF_DTYPE[(item.get("NumberType"), item.get("Precision"))] == ds.dtype
            n_items += 1
        for s, k in zip(steps, range(4)):
            g = f[f"snapshots/{k:06d}"]
            for grid in s.findall("Grid"):
                top = grid.find("Topology")
                nel = int(top.get("NumberOfElements"))
                if grid.get("Name") == "cells":
                    assert top.get("TopologyType") == "Polyvertex" and nel == len(g["id"])
                    assert np.array_equal(g["vertex_index"][()], np.arange(nel))
                else:
                    assert top.get("TopologyType") == "Polyline" and nel == len(g["bonds"])
                    assert top.get("NodesPerElement") == "2"
                attrs = {a.get("Name"): a.get("Center") for a in grid.findall("Attribute")}
                assert attrs.get("id") == "Node" and attrs.get("state") == "Node"
                assert "flag" not in attrs
        first = steps[0].findall("Grid")
        assert {a.get("Name"): a.get("AttributeType") for a in first[1].findall("Attribute")} \
            == {"id": "Scalar", "state": "Scalar", "force": "Vector", "age": "Scalar",
                "tension": "Scalar", "rest": "Vector"}
    assert n_items > 20
    text = xdmf.read_text()
    assert write_xdmf(h5) == xdmf and xdmf.read_text() == text  # same from the file alone


def test_each_xdmf_grid_reads_back_with_meshio(tmp_path):
    meshio = pytest.importorskip("meshio")
    h5, xdmf = _write_mixed_run(tmp_path)
    steps = list(ET.parse(xdmf).getroot()[0][0])
    checked = 0
    for k, step in enumerate(steps):
        snap = read_snapshot(h5, k)
        for grid in step.findall("Grid"):
            # meshio reads single-grid XDMF files; give it each grid on its own, beside run.h5
            one = tmp_path / f"one_{k}_{grid.get('Name')}.xdmf"
            doc = ET.Element("Xdmf", Version="3.0")
            ET.SubElement(doc, "Domain").append(grid)
            one.write_text(ET.tostring(doc, encoding="unicode"))
            m = meshio.read(one)
            assert np.array_equal(m.points, snap.positions)
            assert np.array_equal(m.point_data["id"], snap.ids)
            assert np.array_equal(m.point_data["state"], snap.states)
            (block,) = m.cells
            if grid.get("Name") == "cells":
                assert block.type == "vertex"
                assert np.array_equal(block.data.reshape(-1), np.arange(len(snap.ids)))
            else:
                assert block.type == "line" and np.array_equal(block.data, snap.bond_index)
                for name, a in snap.extra_bonds.items():
                    assert np.array_equal(m.cell_data[name][0], a)
            checked += 1
    assert checked == 5


def test_xdmf_with_vtk_readers_if_available(tmp_path):
    """ParaView's readers (vtkXdmfReader, vtkXdmf3Reader): skipped where VTK is absent."""
    xdmf3 = pytest.importorskip("vtkmodules.vtkIOXdmf3")
    from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline as SDDP

    h5, xdmf = _write_mixed_run(tmp_path)
    readers = [xdmf3.vtkXdmf3Reader()]
    try:
        from vtkmodules.vtkIOXdmf2 import vtkXdmfReader
        readers.append(vtkXdmfReader())
    except ImportError:
        pass
    for r in readers:
        r.SetFileName(str(xdmf))
        r.UpdateInformation()
        times = list(r.GetOutputInformation(0).Get(SDDP.TIME_STEPS()))
        assert times == [0.0, 0.5, 1.0, 1.5], type(r).__name__
        for k, t in enumerate(times):
            snap = read_snapshot(h5, k)
            n, m = len(snap.ids), len(snap.bonds)
            r.UpdateTimeStep(t)
            out = r.GetOutputDataObject(0)
            assert out.GetNumberOfCells() == n + m, (type(r).__name__, k)
            assert out.GetNumberOfPoints() == n * (1 + (m > 0)), (type(r).__name__, k)


# -- plot ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("rows", [0, 1, 60])
def test_plot_run_writes_a_png(tmp_path, rows):
    from matplotlib.image import imread

    with new_run(tmp_path) as rf:
        for i in range(rows):
            rf.append_series(row(i, streamer_length=20 * math.sin(i / 9.0) ** 2))
    png = plot_run(tmp_path)
    assert png == tmp_path / "streamer.png"
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    img = imread(png)
    assert img.shape[0] > 400 and img.shape[1] > 500 and img[..., :3].std() > 0.05
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5", "run.xdmf", "streamer.png"]


def test_plot_says_when_the_series_is_empty_or_has_one_row():
    def texts(series):
        fig = series_figure(series)
        axes = fig.get_axes()
        assert len(axes) == 2
        labels = (axes[0].get_ylabel(), axes[1].get_ylabel(), axes[1].get_xlabel())
        assert "l_{st}" in labels[0] and "N" in labels[1] and "t^*" in labels[2]
        return [t.get_text() for ax in axes for t in ax.texts]

    assert any("empty" in t for t in texts({}))
    one = {k: np.array([v]) for k, v in row(3).items()}
    assert any("one output row" in t for t in texts(one))
    many = {k: np.array([row(i)[k] for i in range(5)]) for k in row(0)}
    assert texts(many) == []


def test_plot_shades_a_one_row_dissociation_visibly_and_a_long_one_as_it_is():
    from matplotlib.patches import Polygon, Rectangle

    from pbem.output.matplotlib import SHADE_MIN_FRACTION

    t = np.arange(1601.0)
    lst = np.full_like(t, 80.0)
    lst[400] = 5.0                  # a fall and regrowth within one output row
    lst[1000:1100] = np.linspace(80.0, 0.0, 100)  # a long descent, 99 rows
    lst[1100:] = 80.0
    fig = series_figure({"t": t, "streamer_length": lst, "n_adherent": np.zeros_like(t)})

    def spans(ax):
        out = []
        for p in ax.patches:
            if isinstance(p, (Polygon, Rectangle)):
                x = (p.get_xy()[:, 0] if isinstance(p, Polygon)
                     else np.array([p.get_x(), p.get_x() + p.get_width()]))
                out.append((x.min(), x.max()))
        return sorted(out)

    for ax in fig.get_axes():
        (a1, b1), (a2, b2) = spans(ax)
        assert b1 - a1 == pytest.approx(SHADE_MIN_FRACTION * 1600) and a1 < 399.5 < b1
        assert (a2, b2) == pytest.approx((1000.0, 1099.0))


# -- bad files ----------------------------------------------------------------------------------
def _run_with_checkpoint(p):
    with RunFile.create(p, {}) as rf:
        rf.append_series(row(0))
        rf.write_checkpoint({"x": np.arange(3), "y": np.ones(2)}, {"t": 0.0})


def _edit(p, fn):
    _run_with_checkpoint(p)
    with h5py.File(p, "r+") as f:
        fn(f)


BAD = {
    "missing": (lambda p: None, "no such file"),
    "directory": (lambda p: p.mkdir(), "not a file"),
    "text": (lambda p: p.write_text("t,l\n0,1\n"), "not an HDF5 file"),
    "empty": (lambda p: p.write_bytes(b""), "HDF5"),
    "foreign_hdf5": (lambda p: h5py.File(p, "w").close(), "no /series"),
    "no_checkpoint": (lambda p: RunFile.create(p, {}).close(), "no checkpoint"),
    "dataset_gone": (lambda p: _edit(p, lambda f: f["checkpoint"].__delitem__("y")),
                     "missing dataset y"),
    "unmarked": (lambda p: _edit(p, lambda f: f["checkpoint"].attrs.__delitem__("_pbem_complete")),
                 "incomplete"),
    "reshaped": (lambda p: _edit(p, lambda f: (f["checkpoint"].__delitem__("x"),
                                               f["checkpoint"].create_dataset("x", data=[1.0]))),
                 "dataset x"),
    "series_column_gone": (lambda p: _edit(p, lambda f: f["series"].__delitem__("n_bonds")),
                           "n_bonds"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_files_raise_one_line_input_error(tmp_path, name):
    make, words = BAD[name]
    p = tmp_path / "run.h5"
    make(p)
    before = p.read_bytes() if p.is_file() else None
    restart_only = name in ("foreign_hdf5", "series_column_gone")
    calls = [lambda: RunFile.open_for_restart(p)]
    if not restart_only:
        calls.append(lambda: read_checkpoint(p))
    for call in calls:
        with pytest.raises(InputError) as e:
            call()
        assert e.value.key == "--restart", e.value
        assert words in e.value.message and "\n" not in str(e.value), e.value
    if before is not None:
        assert p.read_bytes() == before  # a refused restart leaves the file untouched


def test_readers_name_the_file_in_their_errors(tmp_path):
    p = tmp_path / "run.h5"
    p.write_text("not hdf5")
    for call in (lambda: read_series(p), lambda: read_snapshot(p, 0), lambda: write_xdmf(p),
                 lambda: plot_run(tmp_path)):
        with pytest.raises(InputError) as e:
            call()
        assert e.value.key == str(p) and "not an HDF5 file" in e.value.message


def test_restart_adds_a_new_column_with_fill_before_it(tmp_path):
    """A run file from before a series column existed: on restart it gets -1 / 0 before (read as NaN)."""
    ids, pos, st, bonds = cells(2)
    with new_run(tmp_path) as rf:
        for i in range(3):
            rf.append_series(row(i))
        rf.write_checkpoint({"pos": pos}, {"t": 2.0})
    p = tmp_path / "run.h5"
    with RunFile.open_for_restart(p) as rf:
        rf.append_series(row(3, substeps=2, err=0.5))
        with pytest.raises(ValueError, match="missing"):
            rf.append_series(row(4))  # once added, the column is required like the others
    ser = read_series(p)
    assert ser["substeps"].tolist() == [-1, -1, -1, 2]
    assert np.isnan(ser["err"][:3]).all() and ser["err"][3] == 0.5
    import h5py

    with h5py.File(p, "r") as f:  # the file itself holds no NaN: 0 and where the values begin
        assert f["series/err"][()].tolist() == [0.0, 0.0, 0.0, 0.5]
        assert f["series/err"].attrs["first_row"] == 3
    assert ser["t"].tolist() == [0.0, 1.0, 2.0, 3.0]
    (tmp_path / "fresh").mkdir()
    with new_run(tmp_path / "fresh") as rf:  # a file not reopened keeps refusing new keys
        rf.append_series(row(0))
        with pytest.raises(ValueError, match="unexpected"):
            rf.append_series(row(1, substeps=1))

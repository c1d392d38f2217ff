"""Break-offs (issue 22): pieces that lose their wall connection, as events in run.h5 and summary.json;
the wall-connected strands in the series; the ticks on Fig. 3b."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from pbem.cells import model as C
from pbem.cells.events import break_offs
from pbem.output.metrics import SIZE_BINS, breakoff_summary, size_histogram
from pbem.output.runfile import (RunFile, breakoffs_from, read_breakoffs, read_series,
                                 read_snapshot, snapshot_times)
from pbem.scene import parse_scene
from pbem.sim.run import run_dynamic
from pbem.sim.series import strands

NONE = np.zeros((0, 2), np.int64)


def line(n, dx=2.0):
    """Return ids (n,) and positions (n, 3) of n cells on the x axis, dx apart (x = 0, dx, ...)."""
    return np.arange(n, dtype=np.int64), np.c_[dx * np.arange(n), np.zeros(n), np.zeros(n)]


# -- the pure function -------------------------------------------------------------------------
class TestBreakOffs:
    """break_offs(t, connected before, connected after, cells and bonds after) on hand-built states."""

    def test_chain_cut_in_the_middle_is_one_piece(self):
        # wall cell 0 - 1 - 2 - 3 - 4 - 5; the bond 2-3 broke
        ids, pos = line(6)
        after = np.array([[0, 1], [1, 2], [3, 4], [4, 5]])
        got = break_offs(7.5, [1, 2, 3, 4, 5], [1, 2], ids, pos, after)
        assert got == [{"t": 7.5, "cells": 3, "bonds": 2, "x_min": 6.0, "x_max": 10.0}]

    def test_two_pieces_at_once(self):
        # a wall cell 0 holding the chain 1-2-3 and the chain 4-5 through 1 and 4; 0-1, 0-4 broke
        ids, pos = line(6)
        after = np.array([[1, 2], [2, 3], [4, 5]])
        got = break_offs(2.0, [1, 2, 3, 4, 5], [], ids, pos, after)
        assert got == [{"t": 2.0, "cells": 3, "bonds": 2, "x_min": 2.0, "x_max": 6.0},
                       {"t": 2.0, "cells": 2, "bonds": 1, "x_min": 8.0, "x_max": 10.0}]

    def test_a_single_cell_whose_only_bond_breaks(self):
        ids, pos = line(3)
        got = break_offs(1.0, [1, 2], [1], ids, pos, np.array([[0, 1]]))
        assert got == [{"t": 1.0, "cells": 1, "bonds": 0, "x_min": 4.0, "x_max": 4.0}]

    def test_a_cell_through_the_outlet_is_not_a_break_off(self):
        # cell 2 (bonded to 1, connected) left the box: its row and bond are gone
        ids, pos = line(2)
        assert break_offs(3.0, [1, 2], [1], ids, pos, np.array([[0, 1]])) == []
        # ... and of a piece partly through the outlet, the cells still in the box break off
        ids, pos = line(4)
        got = break_offs(3.0, [1, 2, 3, 9], [], ids, pos, np.array([[2, 3]]))
        assert got == [{"t": 3.0, "cells": 1, "bonds": 0, "x_min": 2.0, "x_max": 2.0},
                       {"t": 3.0, "cells": 2, "bonds": 1, "x_min": 4.0, "x_max": 6.0}]

    def test_only_bonds_within_the_lost_cells_count(self):
        # the lost 2-3 bonded a free cell 4 in the same step; 1 stays connected
        ids, pos = line(5)
        after = np.array([[0, 1], [2, 3], [3, 4]])
        got = break_offs(1.0, [1, 2, 3], [1], ids, pos, after)
        assert got == [{"t": 1.0, "cells": 2, "bonds": 1, "x_min": 4.0, "x_max": 6.0}]

    def test_nothing_lost_and_cells_in_any_order(self):
        ids, pos = line(4)
        assert break_offs(1.0, [1, 2], [1, 2, 3], ids, pos, NONE) == []
        perm = np.array([3, 0, 2, 1])
        got = break_offs(1.0, [2, 3], [], ids[perm], pos[perm], np.array([[2, 3]]))
        assert got == [{"t": 1.0, "cells": 2, "bonds": 1, "x_min": 4.0, "x_max": 6.0}]


class TestStrands:
    def test_two_strands_a_lone_wall_cell_and_a_free_piece(self):
        # wall 0 - 1 - 2 (x to 4), wall 3 - 4 - 5 - 6 (x to 12), wall 7 alone, free 8 - 9
        ids, pos = line(10)
        state = np.array([2, 1, 1, 2, 1, 1, 1, 2, 1, 1])
        pairs = np.array([[0, 1], [1, 2], [3, 4], [4, 5], [5, 6], [8, 9]])
        conn = np.array([0, 1, 1, 0, 1, 1, 1, 0, 0, 0], bool)
        ls, ns = strands(ids, pos, state, pairs, conn, face=3.0)
        assert ls.tolist() == [9.0, 1.0] and ns.tolist() == [3, 2]
        ls, ns = strands(ids, pos, state, pairs, conn, face=20.0)  # none reaches past the face
        assert ls.tolist() == [0.0, 0.0] and ns.tolist() == [3, 2]
        ls, ns = strands(ids, pos, state, NONE, np.zeros(10, bool), face=0.0)
        assert len(ls) == 0 and len(ns) == 0

    def test_a_strand_through_two_wall_cells_is_one(self):
        ids, pos = line(4)
        state = np.array([2, 1, 1, 2])
        ls, ns = strands(ids, pos, state, np.array([[0, 1], [1, 2], [2, 3]]),
                         np.array([0, 1, 1, 0], bool), face=1.0)
        assert ls.tolist() == [3.0] and ns.tolist() == [2]


def test_summary_counts_and_sizes_after_the_outlet():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    lst = np.array([0.0, 50.0, 85.0, 10.0])
    bo = [{"t": 1.0, "cells": 5, "bonds": 4, "x_min": 0.0, "x_max": 1.0},
          {"t": 2.0, "cells": 1, "bonds": 0, "x_min": 0.0, "x_max": 1.0},
          {"t": 2.5, "cells": 30, "bonds": 40, "x_min": 0.0, "x_max": 1.0}]
    s = breakoff_summary(bo, t, lst, l_outlet=90.0)  # reached at 0.9 * 90 = 81 <= 85
    assert (s["count"], s["cells"], s["max_cells"], s["t_outlet"]) == (3, 36, 30, 2.0)
    assert (s["count_after_outlet"], s["cells_after_outlet"]) == (2, 31)
    assert s["size_bins"] == list(SIZE_BINS) == [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000]
    assert s["sizes_after_outlet"] == [1, 0, 0, 0, 1, 0, 0, 0, 0, 0]
    assert s["sizes"] == [1, 0, 1, 0, 1, 0, 0, 0, 0, 0]
    assert size_histogram([1, 1999, 1000, 999]) == [1, 0, 0, 0, 0, 0, 0, 0, 1, 2]
    never = breakoff_summary(bo, t, lst, l_outlet=100.0)
    assert never["t_outlet"] is None and never["count_after_outlet"] == 0
    assert breakoff_summary([], [], [], None)["count"] == 0


# -- the events of a step ----------------------------------------------------------------------
def test_a_connected_cell_through_the_outlet_is_not_shed_nor_a_break_off():
    from test_dynamics import box_scene, make

    sc = box_scene(t_end=1.0, rate=0.0, place=[{"position": [18.0, 5.0, 5.0], "state": "wall"},
                                               {"position": [19.95, 5.0, 5.0], "state": "free"}])
    dyn, st = make(sc)
    assert st.bonds.m == 1 and list(st.connected) == [1]
    dyn.integrator.advance(st)
    st.step += 1
    ev = dyn.events(st)
    assert ev["left"] == 1 and ev["breakoffs"] == [] and st.n_shed == 0 and st.bonds.m == 0


# -- a run -------------------------------------------------------------------------------------
def chain_scene(t_end=3.0, every=0.05, checkpoint=1.0):
    """Two wall cells in a 20 x 10 x 10 box in U = 1: one holds a chain of 3 cells 2.5a apart, the
    other 1 cell. The stiff springs (k 100) and soft dashpots (c 20) creep the wall bonds, the
    most loaded first, to r_det = 4: the chain breaks off whole at t = 2.25, the cell at 2.45."""
    place = [{"position": [2.0, 2.5, 5.0], "state": "wall"},
             *({"position": [2.0 + 2.5 * i, 2.5, 5.0], "state": "free"} for i in (1, 2, 3)),
             {"position": [2.0, 7.5, 5.0], "state": "wall"},
             {"position": [4.5, 7.5, 5.0], "state": "free"}]
    return parse_scene({
        "domain": {"box": [20.0, 10.0, 10.0], "flow": [1.0, 0.0, 0.0]}, "ewald": {"tol": 1e-5},
        "cells": {"radius": 1.0, "influx_rate": 0.0, "seed": 3, "place": place},
        "adhesion": {"k": 100.0, "c": 20.0, "r_ad": 3.0, "r_det": 4.0},
        "time": {"t_end": t_end, "dt": 0.05},
        "output": {"every": every, "checkpoint_every": checkpoint}})


def _breakoff_arrays(path):
    with h5py.File(path, "r") as h:
        return {c: h["breakoffs"][c][()] for c in h["breakoffs"]}


@pytest.fixture(scope="module")
def chain_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("chain") / "run"
    run_dynamic(chain_scene(), out, progress=lambda m: None)
    return out


def test_a_run_records_its_break_offs(chain_run):
    """The chain's and the cell's break-offs are in run.h5 and summary.json, with the cells,
    bonds and x range of the pieces in the snapshot at their time, and the shed count's jumps."""
    h5 = chain_run / "run.h5"
    bo = read_breakoffs(h5)
    assert [(b["t"], b["cells"], b["bonds"]) for b in bo] == [(2.25, 3, 2), (2.45, 1, 0)]
    assert breakoffs_from(h5) == 0.0
    ks, ts = snapshot_times(h5)
    for b, cells in zip(bo, ([1, 2, 3], [5])):  # the cells of each piece, ids in file order
        k = int(ks[np.flatnonzero(ts == b["t"])[0]])
        s, before = read_snapshot(h5, k), read_snapshot(h5, k - 1)
        piece = np.isin(s.ids, cells)
        assert (s.extra_cells["connected"][piece] == 0).all()
        assert (before.extra_cells["connected"][np.isin(before.ids, cells)] == 1).all()
        assert b["x_min"] == s.positions[piece, 0].min() and b["x_max"] == s.positions[piece, 0].max()
    ser = read_series(h5)
    jumps = np.flatnonzero(np.diff(ser["n_shed"])) + 1
    assert ser["t"][jumps].tolist() == [2.25, 2.45] and np.diff(ser["n_shed"])[jumps - 1].tolist() == [3, 1]
    summary = json.loads((chain_run / "summary.json").read_text())["streamer"]
    assert summary["breakoffs"] == bo
    stats = summary["breakoff_stats"]
    assert (stats["count"], stats["cells"], stats["max_cells"]) == (2, 4, 3)
    assert stats["outlet_length"] == 18.0 and stats["t_outlet"] is None  # l_st < 16.2 here
    assert stats["sizes"] == [1, 1, 0, 0, 0, 0, 0, 0, 0, 0] and stats["recorded_from"] == 0.0


def test_the_series_has_the_strands(chain_run):
    """n_strands, the second-longest strand's l_st and the longest's cells, from the snapshots:
    2 strands until t = 2.25 (the chain longer: 1 cell, then 3 by recruitment), 1 until 2.45, none after."""
    h5 = chain_run / "run.h5"
    ser = read_series(h5)
    t = ser["t"]
    assert ser["n_strands"].tolist() == [2 if x < 2.25 else 1 if x < 2.45 else 0 for x in t]
    for i in (0, 1, 2, 10, 44, 45, 48, 49, 59):
        s = read_snapshot(h5, i)
        x = s.positions[:, 0]
        on = s.extra_cells["connected"] == 1  # the chain's recruits so far
        cell = x[s.ids == 5][0] - 2.0
        if t[i] < 2.25:
            chain = x[np.isin(s.ids, [1, 2, 3]) & on].max() - 2.0
            assert ser["streamer_length"][i] == max(chain, cell)
            assert ser["streamer_length_2nd"][i] == min(chain, cell)
            assert ser["n_adherent_longest"][i] == min(i + 1, 3)  # one recruit per step
        elif t[i] < 2.45:
            assert (ser["streamer_length"][i], ser["streamer_length_2nd"][i]) == (cell, 0.0)
            assert ser["n_adherent_longest"][i] == 1
        else:
            assert (ser["streamer_length"][i], ser["streamer_length_2nd"][i]) == (0.0, 0.0)
            assert ser["n_adherent_longest"][i] == 0
    assert all(np.isfinite(v).all() for v in ser.values())


def test_pbem_plot_counts_the_break_offs(chain_run, capsys):
    from pbem.cli import main

    assert main(["plot", str(chain_run)]) == 0
    assert "; 2 break-off(s) of 4 cells;" in capsys.readouterr().err


def test_the_plot_ticks_the_break_offs(chain_run):
    from matplotlib.collections import LineCollection

    from pbem.output.matplotlib import series_figure, tick_heights

    assert (chain_run / "streamer.png").stat().st_size > 10_000
    fig = series_figure(read_series(chain_run / "run.h5"), read_breakoffs(chain_run / "run.h5"))
    ax1 = fig.get_axes()[0]
    ticks = [c for c in ax1.collections if isinstance(c, LineCollection)]
    assert len(ticks) == 1
    seg = ticks[0].get_segments()
    assert [(s[0, 0], s[0, 1], s[1, 0]) for s in seg] == [(2.25, 0.0, 2.25), (2.45, 0.0, 2.45)]
    assert [s[1, 1] for s in seg] == pytest.approx(tick_heights([3, 1]).tolist(), abs=0)
    assert tick_heights([1, 10, 1000]).tolist() == pytest.approx([0.03, 0.07, 0.15], abs=1e-15)
    assert any("break-off (2;" in t.get_text() for t in ax1.get_legend().get_texts())
    assert any("second-longest" in t.get_text() for t in ax1.get_legend().get_texts())


def test_restart_and_compact_keep_the_break_offs(chain_run, tmp_path):
    """Stopped at t = 2.3 (between the two break-offs) and restarted to 3, directly and from a
    compacted copy: /breakoffs, series and snapshots are those of the run never stopped."""
    from pbem.cli import main
    from test_dynamics import _assert_same_run

    half = tmp_path / "half"
    run_dynamic(chain_scene(t_end=2.3), half, progress=lambda m: None)
    assert [b["t"] for b in read_breakoffs(half / "run.h5")] == [2.25]
    carry = tmp_path / "small.h5"
    assert main(["compact", str(half / "run.h5"), str(carry), "--every", "1"]) == 0
    assert read_breakoffs(carry) == read_breakoffs(half / "run.h5")
    run_dynamic(chain_scene(), half, restart=half / "run.h5", progress=lambda m: None)
    cont = tmp_path / "cont"
    run_dynamic(chain_scene(), cont, restart=carry, progress=lambda m: None)
    full = _breakoff_arrays(chain_run / "run.h5")
    for d in (half, cont):
        got = _breakoff_arrays(d / "run.h5")
        assert got.keys() == full.keys() and all(np.array_equal(got[c], full[c]) for c in full)
        assert got["t"].dtype == np.float64 and got["cells"].dtype == np.int64
        assert json.loads((d / "summary.json").read_text())["streamer"]["breakoffs"] == \
            read_breakoffs(chain_run / "run.h5")
    _assert_same_run(chain_run, half)


def test_a_file_without_break_offs_reads_empty_and_records_them_from_a_restart(tmp_path):
    """An older run.h5 (no /breakoffs) reads as []; restarted at t = 2.3 it records the later ones."""
    half = tmp_path / "half"
    run_dynamic(chain_scene(t_end=2.3), half, progress=lambda m: None)
    with h5py.File(half / "run.h5", "r+") as h:
        del h["breakoffs"]
    assert read_breakoffs(half / "run.h5") == [] and breakoffs_from(half / "run.h5") is None
    run_dynamic(chain_scene(), half, restart=half / "run.h5", progress=lambda m: None)
    assert [(b["t"], b["cells"]) for b in read_breakoffs(half / "run.h5")] == [(2.45, 1)]
    t_ck = chain_scene().time.at(46)  # the checkpoint's time, 46 steps of 0.05
    assert breakoffs_from(half / "run.h5") == t_ck == pytest.approx(2.3, abs=1e-15)
    stats = json.loads((half / "summary.json").read_text())["streamer"]["breakoff_stats"]
    assert stats["recorded_from"] == t_ck and stats["count"] == 1


def test_truncate_after_cuts_the_break_offs_like_the_series(tmp_path):
    """A restart at t = 2 drops the break-offs after it (one at t = 2 stays); a crash's unequal
    columns are cut to the shortest on reopening; bad rows are refused."""
    p = tmp_path / "run.h5"
    row = {"t": 0.0, "streamer_length": 0.0, "n_adherent": 0, "n_cells": 0, "n_bonds": 0,
           "n_detachments": 0}
    with RunFile.create(p, {}) as rf:
        rf.append_series(row)
        rf.append_breakoffs([{"t": float(t), "cells": t, "bonds": t - 1, "x_min": 1.0, "x_max": 2.0}
                             for t in (1, 2, 2, 3)])
        rf.write_checkpoint({"a": np.zeros(2)}, {"step": 1})
        with pytest.raises(ValueError, match="keys"):
            rf.append_breakoffs([{"t": 1.0}])
        with pytest.raises(ValueError, match="not finite"):
            rf.append_breakoffs([{"t": np.nan, "cells": 1, "bonds": 0, "x_min": 0.0, "x_max": 0.0}])
    assert [b["t"] for b in read_breakoffs(p)] == [1.0, 2.0, 2.0, 3.0]
    assert read_breakoffs(p)[1] == {"t": 2.0, "cells": 2, "bonds": 1, "x_min": 1.0, "x_max": 2.0}
    rf = RunFile.open_for_restart(p)
    rf.truncate_after(2.0)
    rf.close()
    assert [(b["t"], b["cells"]) for b in read_breakoffs(p)] == [(1.0, 1), (2.0, 2), (2.0, 2)]
    with h5py.File(p, "r+") as h:  # a crash between two columns' resizes
        h["breakoffs/x_max"].resize((2,))
    RunFile.open_for_restart(p).close()
    with h5py.File(p, "r") as h:
        assert {c: h["breakoffs"][c].shape for c in h["breakoffs"]} == {
            c: (2,) for c in ("t", "cells", "bonds", "x_min", "x_max")}

"""Time-series output of a bacteria run: DIR/run.h5 (series, snapshots, checkpoint), run.xdmf.

Layout of run.h5:

    /                      attrs: whatever the caller passed to RunFile.create
    /series/<column>       1-D resizable, one row per output time (float64, or int64 for
                           columns whose first value was an integer); at least SERIES_REQUIRED;
                           a column new to a restarted file holds -1 (int) / NaN before it
    /snapshots             attr state_names (JSON {"0": "free", ...})
    /snapshots/000000/     attr t (written last: a snapshot without it is incomplete),
                           id (n,) int64, position (n,3) float64, state (n,) int8,
                           bonds (m,2) int64 ids, bond_index (m,2) int64 rows,
                           vertex_index (n,) int64 (0..n-1, the XDMF Polyvertex connectivity),
                           plus the caller's extra per-cell (n,...) / per-bond (m,...) datasets,
                           named by the JSON lists in attrs extra_cells / extra_bonds
    /breakoffs/<column>    1-D resizable, one row per break-off (pbem.cells.events.break_offs):
                           t, x_min, x_max float64, cells, bonds int64; attr t_from, the time
                           from which break-offs are recorded (0; a restart's checkpoint time
                           for a file made before break-offs were recorded); may be absent
    /checkpoint            the latest restart state: one dataset per array, scalar attrs,
                           _pbem_manifest (JSON name -> [dtype, shape]), _pbem_complete (last)

A checkpoint is written as /checkpoint_new, flushed, marked complete, flushed, and only then
swapped for /checkpoint; readers take a complete /checkpoint_new over /checkpoint, so a crash
at any point leaves one valid checkpoint (as far as HDF5 itself survives: see write_checkpoint).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pbem.errors import InputError
from pbem.output.files import write_text
from pbem.output.xdmf import step_xml, xdmf_text

STATE_NAMES = {0: "free", 1: "bonded", 2: "wall"}
SERIES_REQUIRED = ("t", "streamer_length", "n_adherent", "n_cells", "n_bonds", "n_detachments")
SNAPSHOT_CORE = ("id", "position", "state", "bonds", "bond_index", "vertex_index")
# /breakoffs: one row per piece that lost its wall connection (pbem.cells.events.break_offs)
BREAKOFF_COLUMNS = {"t": np.float64, "cells": np.int64, "bonds": np.int64, "x_min": np.float64,
                    "x_max": np.float64}
_BREAKOFFS = "breakoffs"

_CKPT = "checkpoint"
_CKPT_NEW = "checkpoint_new"
_COMPLETE = "_pbem_complete"
_MANIFEST = "_pbem_manifest"
_RESERVED = "_pbem_"
_SERIES_BUFFER = 1000
# objects readable by the HDF5 (1.10 and later) that ParaView and VisIt ship
_LIBVER = ("earliest", "v110")


@dataclass
class Snapshot:
    """One stored snapshot: cells, bonds (ids and row indices) and the caller's extras."""

    k: int
    t: float
    ids: np.ndarray
    positions: np.ndarray
    states: np.ndarray
    bonds: np.ndarray
    bond_index: np.ndarray
    extra_cells: dict[str, np.ndarray] = field(default_factory=dict)
    extra_bonds: dict[str, np.ndarray] = field(default_factory=dict)


class RunFile:
    """An open DIR/run.h5 being written by a run; DIR/run.xdmf follows at checkpoints and close."""

    def __init__(self, path: Path, f):
        self.path = Path(path)
        self._f = f
        self._columns: dict[str, np.dtype] | None = None
        self._nrows = 0
        self._pending: list[dict[str, Any]] = []  # series rows not yet in the file
        self._pending_breakoffs: list[dict[str, Any]] = []  # break-off rows not yet in the file
        self._steps: dict[int, str] = {}  # k -> the snapshot's XDMF text, made once
        self._next_k = 0
        self._restarted = False  # reopened by open_for_restart: new columns may be added
        self._t_restart = 0.0  # the checkpoint time of truncate_after (/breakoffs' t_from)

    def root_attrs(self) -> dict[str, Any]:
        """Return the file's root attributes (scene_toml, seed, restarts, ...)."""
        return {k: self._f.attrs[k] for k in self._f.attrs}

    def set_root_attrs(self, attrs: dict) -> None:
        """Set root attributes (scalars and strings, as create takes them)."""
        for k, v in _scalar_attrs(attrs, "run attrs").items():
            self._f.attrs[k] = v

    # -- opening ----------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, attrs: dict) -> "RunFile":
        """Create a new run file with these root attrs; raise FileExistsError if path exists."""
        import h5py

        path = Path(path)
        root = _scalar_attrs(attrs, "run attrs")
        if os.path.lexists(path):
            raise FileExistsError(f"{path} exists: refusing to overwrite a run file")
        # mode "x" is O_EXCL: a file appearing meanwhile is not truncated either
        # persistent free-space tracking: space of replaced checkpoints is reused after reopen
        f = h5py.File(path, "x", libver=_LIBVER, fs_strategy="fsm", fs_persist=True)
        try:
            for k, v in root.items():
                f.attrs[k] = v
            f.create_group("series")
            _breakoff_group(f, 0.0)
            s = f.create_group("snapshots")
            s.attrs["state_names"] = json.dumps({str(k): v for k, v in STATE_NAMES.items()})
            f.flush()
        except BaseException:
            f.close()
            raise
        rf = cls(path, f)
        rf._write_xdmf()
        return rf

    @classmethod
    def open_for_restart(cls, path: str | Path, key: str = "--restart") -> "RunFile":
        """Open an existing run file for appending, after recovering its checkpoint.

        Raises InputError(key, ...) if the file is not a run file with a valid checkpoint.
        Leftovers of a crash are cleaned up: a complete /checkpoint_new replaces /checkpoint,
        an incomplete one and incomplete snapshots are dropped, series columns of unequal
        length are cut to the shortest. The caller then calls truncate_after(t of checkpoint).
        """
        import h5py

        path = Path(path)
        # validate read-only: even a refused open for writing would rewrite the superblock
        with _open_read(path, key) as f:
            _check_layout(f, path, key)
            name, _ = _pick_checkpoint(f, path, key)
        try:
            f = h5py.File(path, "r+", libver=_LIBVER)
        except OSError as e:
            raise _open_error(path, key, e) from None
        rf = cls(path, f)
        rf._recover(name)
        return rf

    def _recover(self, ckpt: str) -> None:
        f = self._f
        if ckpt == _CKPT_NEW:
            if _CKPT in f:
                del f[_CKPT]
            f.move(_CKPT_NEW, _CKPT)
        elif _CKPT_NEW in f:
            del f[_CKPT_NEW]
        snaps = f["snapshots"]
        for name in list(snaps):
            if "t" not in snaps[name].attrs:
                del snaps[name]
        series = f["series"]
        if len(series):
            n = min(series[c].shape[0] for c in series)
            for c in series:
                if series[c].shape[0] != n:
                    series[c].resize((n,))
            self._columns = {c: series[c].dtype for c in series}
            self._nrows = n
        b = f.get(_BREAKOFFS)
        if b is not None and len(b):
            n = min(b[c].shape[0] for c in b)
            for c in b:
                if b[c].shape[0] != n:
                    b[c].resize((n,))
        self._restarted = True
        self._reload_grids()
        f.flush()
        self._write_xdmf()

    # -- series -----------------------------------------------------------------------------
    def append_series(self, row: dict) -> None:
        """Append one output row; the first row fixes the columns and their dtypes.

        Rows are buffered and reach the file at flush(), close(), write_snapshot(),
        write_checkpoint() or every _SERIES_BUFFER rows.
        """
        if self._columns is None:
            missing = [k for k in SERIES_REQUIRED if k not in row]
            if missing:
                raise ValueError(f"series row lacks {', '.join(missing)}")
            cols = {}
            for k, v in row.items():
                _check_name(k, "series column")
                cols[k] = np.dtype(np.int64) if _is_int(v) else np.dtype(np.float64)
            values = {k: _series_value(k, v, cols[k]) for k, v in row.items()}
            g = self._f["series"]
            for k, dt in cols.items():
                g.create_dataset(k, shape=(0,), maxshape=(None,), dtype=dt, chunks=(1024,))
            self._columns = cols
        else:
            extra = sorted(set(row) - set(self._columns))
            missing = sorted(set(self._columns) - set(row))
            if extra and self._restarted and not missing:
                self._add_columns(extra, row)
                extra = []
            if extra or missing:
                raise ValueError(f"series row keys differ from the first row's: "
                                 f"missing {missing}, unexpected {extra}")
            values = {k: _series_value(k, v, self._columns[k]) for k, v in row.items()}
        self._pending.append(values)
        if len(self._pending) >= _SERIES_BUFFER:
            self._write_series()

    def _add_columns(self, names: list[str], row: dict) -> None:
        """Add series columns new in this version to a restarted file.

        The file holds no NaN: the earlier rows get -1 (integers) or 0, and the dataset's
        attribute first_row says where its values begin; read_series gives NaN (floats) there.
        """
        self._write_series()
        g = self._f["series"]
        for k in names:
            _check_name(k, "series column")
            dt = np.dtype(np.int64) if _is_int(row[k]) else np.dtype(np.float64)
            ds = g.create_dataset(k, shape=(self._nrows,), maxshape=(None,), dtype=dt,
                                  chunks=(1024,))
            ds[...] = -1 if dt.kind == "i" else 0.0
            ds.attrs["first_row"] = int(self._nrows)
            self._columns[k] = dt

    def _write_series(self) -> None:
        """Move the buffered series (and break-off) rows into the file (one resize per column)."""
        self._write_breakoffs()
        if not self._pending:
            return
        g = self._f["series"]
        n, p = self._nrows, len(self._pending)
        for k, dt in self._columns.items():
            ds = g[k]
            ds.resize((n + p,))
            ds[n:] = np.array([r[k] for r in self._pending], dtype=dt)
        self._nrows = n + p
        self._pending = []

    # -- break-offs -------------------------------------------------------------------------
    def append_breakoffs(self, pieces: list[dict]) -> None:
        """Append break-off rows {t, cells, bonds, x_min, x_max} (pbem.cells.events.break_offs).

        Buffered like series rows; they reach the file with them.
        """
        rows = []
        for p in pieces:  # all checked before any is taken
            if set(p) != set(BREAKOFF_COLUMNS):
                raise ValueError(f"break-off row keys {sorted(p)} are not {sorted(BREAKOFF_COLUMNS)}")
            if not all(np.isfinite(float(v)) for v in p.values()):
                raise ValueError(f"break-off row {p} is not finite")
            rows.append({k: _series_value(f"breakoffs/{k}", p[k], np.dtype(dt))
                         for k, dt in BREAKOFF_COLUMNS.items()})
        self._pending_breakoffs.extend(rows)
        if len(self._pending_breakoffs) >= _SERIES_BUFFER:
            self._write_breakoffs()

    def _write_breakoffs(self) -> None:
        """Move the buffered break-off rows into /breakoffs (made on a restarted older file)."""
        if not self._pending_breakoffs:
            return
        g = self._f.get(_BREAKOFFS)
        if g is None:  # a file from before break-offs were recorded, restarted
            g = _breakoff_group(self._f, self._t_restart)
        n, p = g["t"].shape[0], len(self._pending_breakoffs)
        for k, dt in BREAKOFF_COLUMNS.items():
            ds = g[k]
            ds.resize((n + p,))
            ds[n:] = np.array([r[k] for r in self._pending_breakoffs], dtype=dt)
        self._pending_breakoffs = []

    # -- snapshots --------------------------------------------------------------------------
    def write_snapshot(self, t: float, ids, positions, states, bonds,
                       extra_cells: dict | None = None, extra_bonds: dict | None = None) -> int:
        """Store one snapshot (cells, bonds by id, extras), rewrite run.xdmf; return its k."""
        t = float(t)
        ids = _int_array(ids, "ids").reshape(-1)
        n = len(ids)
        positions = np.asarray(positions, dtype=np.float64)
        if positions.size == 0:
            positions = positions.reshape(0, 3)
        if positions.shape != (n, 3):
            raise ValueError(f"positions must be ({n}, 3), got {positions.shape}")
        states = _int_array(states, "states").reshape(-1)
        if states.shape != (n,):
            raise ValueError(f"states must be ({n},), got {states.shape}")
        bad = ~np.isin(states, list(STATE_NAMES))
        if bad.any():
            raise ValueError(f"unknown state code {states[bad][0]} (known: {STATE_NAMES})")
        bonds = _int_array(bonds, "bonds")
        if bonds.size == 0:
            bonds = bonds.reshape(0, 2)
        if bonds.ndim != 2 or bonds.shape[1] != 2:
            raise ValueError(f"bonds must be (m, 2), got {bonds.shape}")
        bond_index = _rows_of(ids, bonds)
        m = len(bonds)
        cells = _extras(extra_cells, n, "extra_cells")
        bnds = _extras(extra_bonds, m, "extra_bonds")
        both = set(cells) & set(bnds)
        if both:
            raise ValueError(f"extra names used for both cells and bonds: {sorted(both)}")

        self._write_series()
        k = self._next_k
        name = f"{k:06d}"
        snaps = self._f["snapshots"]
        if name in snaps:  # an incomplete leftover
            del snaps[name]
        g = snaps.create_group(name)
        g["id"] = ids
        g["position"] = positions
        g["state"] = states.astype(np.int8)
        g["bonds"] = bonds
        g["bond_index"] = bond_index
        vi = np.arange(n, dtype=np.int64)
        if n:
            g.create_dataset("vertex_index", data=vi, compression="gzip", shuffle=True)
        else:
            g["vertex_index"] = vi
        for k2, a in cells.items():
            g[k2] = a
        for k2, a in bnds.items():
            g[k2] = a
        g.attrs["extra_cells"] = json.dumps(sorted(cells))
        g.attrs["extra_bonds"] = json.dumps(sorted(bnds))
        g.attrs["t"] = t  # last: marks the snapshot complete
        self._f.flush()
        self._steps[k] = step_xml(g, self.path.name, k)
        self._next_k = k + 1
        # run.xdmf is rewritten at checkpoints and on close, not per snapshot: rewriting
        # it whole for each of thousands of snapshots would cost O(snapshots^2) bytes
        return k

    # -- checkpoint -------------------------------------------------------------------------
    def write_checkpoint(self, arrays: dict, attrs: dict) -> None:
        """Replace /checkpoint by these arrays and scalar attrs, never leaving none valid.

        The old checkpoint is dropped only after the new one is complete and flushed, so a
        killed process leaves a file whose checkpoint is the old or the new one. HDF5 has no
        journal: a crash *inside* an HDF5 call may still damage the file as a whole.
        """
        arrs = {}
        for name, a in arrays.items():
            _check_name(name, "checkpoint array")
            arrs[name] = _checkpoint_array(name, a)
        at = _scalar_attrs(attrs, "checkpoint attrs")
        self._write_series()  # the rows up to the checkpoint are on disk before it is
        f = self._f
        if _CKPT_NEW in f:
            del f[_CKPT_NEW]
        g = f.create_group(_CKPT_NEW)
        for name, a in arrs.items():
            g.create_dataset(name, data=a)
        for k, v in at.items():
            g.attrs[k] = v
        g.attrs[_MANIFEST] = json.dumps({k: [a.dtype.str, list(a.shape)] for k, a in arrs.items()})
        f.flush()
        g.attrs[_COMPLETE] = True
        f.flush()
        if _CKPT in f:
            del f[_CKPT]
        f.move(_CKPT_NEW, _CKPT)
        f.flush()
        self._write_xdmf()

    # -- restart ----------------------------------------------------------------------------
    def truncate_after(self, t: float) -> None:
        """Drop the series rows, break-offs and snapshots later than t (restart from a checkpoint at t)."""
        t = float(t)
        self._write_series()
        series = self._f["series"]
        if "t" in series:
            ts = series["t"][: self._nrows]
            later = np.nonzero(ts > t)[0]
            keep = int(later[0]) if len(later) else len(ts)
            for c in series:
                series[c].resize((keep,))
            self._nrows = keep
        self._t_restart = t
        b = self._f.get(_BREAKOFFS)
        if b is None:  # a file from before break-offs were recorded: from the checkpoint on
            _breakoff_group(self._f, t)
        elif "t" in b:
            n = min(b[c].shape[0] for c in b)
            keep = int(np.searchsorted(b["t"][:n], t, side="right"))  # rows are in time order
            for c in b:
                b[c].resize((keep,))
        snaps = self._f["snapshots"]
        for name in list(snaps):
            st = snaps[name].attrs.get("t")
            if st is None or float(st) > t:
                del snaps[name]
        self._reload_grids()
        self._f.flush()
        self._write_xdmf()

    # -- housekeeping -----------------------------------------------------------------------
    def flush(self) -> None:
        """Push everything written so far, buffered series rows too, to the file."""
        self._write_series()
        self._f.flush()

    def close(self) -> None:
        """Flush and close the file (a second call does nothing)."""
        if self._f is not None and self._f.id.valid:
            self._write_series()
            self._f.flush()
            self._f.close()
            self._write_xdmf()
        self._f = None

    def __enter__(self) -> "RunFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _reload_grids(self) -> None:
        snaps = self._f["snapshots"]
        ks = sorted(int(n) for n in snaps if "t" in snaps[n].attrs)
        self._steps = {k: step_xml(snaps[f"{k:06d}"], self.path.name, k) for k in ks}
        self._next_k = (ks[-1] + 1) if ks else 0

    def _write_xdmf(self) -> None:
        write_text(self.path.with_suffix(".xdmf"),
                   xdmf_text([self._steps[k] for k in sorted(self._steps)]))


# -- readers ------------------------------------------------------------------------------------
def read_checkpoint(path: str | Path, key: str = "--restart") -> tuple[dict, dict]:
    """Return (arrays, attrs) of the run file's latest complete checkpoint.

    Raises InputError(key, ...) if the file is missing, not HDF5, has no valid checkpoint.
    """
    with _open_read(path, key) as f:
        _, (arrays, attrs) = _pick_checkpoint(f, Path(path), key)
    return arrays, attrs


def read_root_attrs(path: str | Path, key: str = "--restart") -> dict[str, Any]:
    """Return the root attrs of a run file (as Python scalars)."""
    with _open_read(path, key) as f:
        return {k: _py_scalar(v) for k, v in f.attrs.items()}


def read_series(path: str | Path, key: str | None = None) -> dict[str, np.ndarray]:
    """Return the series columns (all cut to the same length) of a run file.

    A float column added at a restart (attribute first_row) reads NaN in the rows before it
    existed (the file holds 0 there); an integer one -1."""
    key = key or str(path)
    with _open_read(path, key) as f:
        g = f.get("series")
        if not _is_group(g):
            raise _bad(path, key, "no /series group (not a pbem run file?)")
        cols = {}
        for c in g:
            v = g[c][()]
            first = int(g[c].attrs.get("first_row", 0))
            if first and v.dtype.kind == "f":
                v[:first] = np.nan
            cols[c] = v
    if cols:
        n = min(len(v) for v in cols.values())
        cols = {c: v[:n] for c, v in cols.items()}
    return cols


def read_breakoffs(path: str | Path, key: str | None = None) -> list[dict]:
    """Return the run file's break-offs [{t, cells, bonds, x_min, x_max (a)}] in time order ([] without /breakoffs)."""
    key = key or str(path)
    with _open_read(path, key) as f:
        g = f.get(_BREAKOFFS)
        if not _is_group(g) or any(c not in g for c in BREAKOFF_COLUMNS):
            return []
        cols = {c: g[c][()] for c in BREAKOFF_COLUMNS}
    n = min(len(v) for v in cols.values())
    return [{c: (int(v[i]) if v.dtype.kind == "i" else float(v[i])) for c, v in cols.items()}
            for i in range(n)]


def breakoffs_from(path: str | Path, key: str | None = None) -> float | None:
    """Return the time from which the run file records break-offs (None: it records none)."""
    key = key or str(path)
    with _open_read(path, key) as f:
        g = f.get(_BREAKOFFS)
        return float(g.attrs.get("t_from", 0.0)) if _is_group(g) else None


def _breakoff_group(f, t_from: float):
    """Create /breakoffs with its empty resizable columns, recording from t_from."""
    g = f.create_group(_BREAKOFFS)
    for k, dt in BREAKOFF_COLUMNS.items():
        g.create_dataset(k, shape=(0,), maxshape=(None,), dtype=dt, chunks=(1024,))
    g.attrs["t_from"] = float(t_from)
    return g


def read_snapshot(path: str | Path, k: int, key: str | None = None) -> Snapshot:
    """Return snapshot k of a run file."""
    key = key or str(path)
    with _open_read(path, key) as f:
        g = f.get(f"snapshots/{int(k):06d}")
        if not _is_group(g) or "t" not in g.attrs:
            raise _bad(path, key, f"no complete snapshot {k}")
        ec = json.loads(g.attrs.get("extra_cells", "[]"))
        eb = json.loads(g.attrs.get("extra_bonds", "[]"))
        return Snapshot(k=int(k), t=float(g.attrs["t"]), ids=g["id"][()],
                        positions=g["position"][()], states=g["state"][()],
                        bonds=g["bonds"][()], bond_index=g["bond_index"][()],
                        extra_cells={n: g[n][()] for n in ec},
                        extra_bonds={n: g[n][()] for n in eb})


def copy_run(src: str | Path, dst: str | Path, keep, t_checkpoint: float,
             key: str = "RUN.h5") -> dict[str, int]:
    """Copy a run file's attrs, series, break-offs, latest checkpoint and the snapshots keep(t) accepts.

    The last snapshot at or before t_checkpoint is kept too, so that a restart from the copy
    numbers its snapshots as the original run does. The copy is gzip-compressed and
    restartable (`pbem run --restart dst`); it is written beside dst and renamed over it only
    when complete, so a failure leaves dst as it was.
    Returns {"snapshots": kept, "of": stored, "bytes": size of dst}.
    """
    import h5py

    src, dst = Path(src), Path(dst)
    if dst.exists() and os.path.samefile(src, dst):
        raise InputError("DST", f"{dst} is the source file; choose another name")
    tmp = dst.with_name(dst.name + ".tmp")
    with _open_read(src, key) as f:
        _check_layout(f, src, key)
        _, (arrays, attrs) = _pick_checkpoint(f, src, key)
        snaps = f["snapshots"]
        names = sorted(n for n in snaps if "t" in snaps[n].attrs)
        ts = [float(snaps[n].attrs["t"]) for n in names]
        before = [n for n, t in zip(names, ts) if t <= t_checkpoint + 1e-9]
        kept = [n for n, t in zip(names, ts) if keep(t) or (before and n == before[-1])]
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            with h5py.File(tmp, "w", libver=_LIBVER, fs_strategy="fsm", fs_persist=True) as g:
                for k, v in f.attrs.items():
                    g.attrs[k] = v
                f.copy(f["series"], g, name="series")  # resizable columns, as the run made them
                if _is_group(f.get(_BREAKOFFS)):
                    f.copy(f[_BREAKOFFS], g, name=_BREAKOFFS)
                s = g.create_group("snapshots")
                for k, v in snaps.attrs.items():
                    s.attrs[k] = v
                for n in kept:
                    _copy_group(snaps[n], s.create_group(n), last_attr="t")
                c = g.create_group(_CKPT)
                for name, a in arrays.items():
                    _dataset(c, name, a)
                for k, v in attrs.items():
                    c.attrs[k] = v
                c.attrs[_MANIFEST] = json.dumps({k: [a.dtype.str, list(a.shape)]
                                                 for k, a in arrays.items()})
                c.attrs[_COMPLETE] = True
            tmp.replace(dst)
        finally:
            if tmp.exists():
                tmp.unlink()
    return {"snapshots": len(kept), "of": len(names), "bytes": dst.stat().st_size}


def _copy_group(a, b, last_attr: str) -> None:
    """Copy group a's datasets (compressed) and attrs into b, attr last_attr written last."""
    for name, ds in a.items():
        _dataset(b, name, ds[()])
    for k, v in a.attrs.items():
        if k != last_attr:
            b.attrs[k] = v
    b.attrs[last_attr] = a.attrs[last_attr]


def _dataset(g, name: str, a) -> None:
    a = np.asarray(a)
    if a.ndim and a.size > 64:
        g.create_dataset(name, data=a, compression="gzip", shuffle=True)
    else:
        g.create_dataset(name, data=a)


def write_xdmf(h5path: str | Path) -> Path:
    """(Re)write the XDMF beside a run file from its complete snapshots; return its path."""
    h5path = Path(h5path)
    with _open_read(h5path, str(h5path)) as f:
        snaps = f.get("snapshots")
        grids = []
        if _is_group(snaps):
            for k in sorted(int(n) for n in snaps if "t" in snaps[n].attrs):
                grids.append(step_xml(snaps[f"{k:06d}"], h5path.name, k))
    out = h5path.with_suffix(".xdmf")
    write_text(out, xdmf_text(grids))
    return out


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def _check_path(path: Path, key: str) -> None:
    if not path.exists():
        raise _bad(path, key, "no such file")
    if not path.is_file():
        raise _bad(path, key, "not a file")


class _open_read:
    """Open a run file read-only, turning every failure into InputError(key, ...)."""

    def __init__(self, path, key: str):
        self.path, self.key = Path(path), key

    def __enter__(self):
        import h5py

        _check_path(self.path, self.key)
        try:
            if not h5py.is_hdf5(self.path):  # h5py would make an empty file into one
                raise _bad(self.path, self.key, "not an HDF5 file")
            self.f = h5py.File(self.path, "r")
        except OSError as e:
            raise _open_error(self.path, self.key, e) from None
        return self.f

    def __exit__(self, *exc) -> None:
        self.f.close()


def _bad(path: Path, key: str, message: str) -> InputError:
    """Return InputError(key, message), naming the file unless key already does."""
    return InputError(key, message if key == str(path) else f"{path}: {message}")


def _open_error(path: Path, key: str, e: OSError) -> InputError:
    text = _one_line(e)
    if "lock" in text:
        return _bad(path, key, "locked by another process (a run still writing it? "
                               "HDF5_USE_FILE_LOCKING=FALSE reads it anyway)")
    if "signature" in text:
        return _bad(path, key, "not an HDF5 file")
    return _bad(path, key, f"cannot open as HDF5 ({text})")


def _is_group(g) -> bool:
    import h5py

    return isinstance(g, h5py.Group)


def _check_layout(f, path: Path, key: str) -> None:
    import h5py

    series = f.get("series")
    if not _is_group(series):
        raise _bad(path, key, "no /series group (not a pbem run file?)")
    if len(series):
        missing = [c for c in SERIES_REQUIRED if c not in series]
        if missing:
            raise _bad(path, key, f"/series lacks {', '.join(missing)}")
        for c in series:
            ds = series[c]
            if not isinstance(ds, h5py.Dataset) or ds.ndim != 1 or ds.maxshape != (None,):
                raise _bad(path, key, f"/series/{c} is not a resizable 1-D dataset")
    if not _is_group(f.get("snapshots")):
        raise _bad(path, key, "no /snapshots group (not a pbem run file?)")


def _pick_checkpoint(f, path: Path, key: str) -> tuple[str, tuple[dict, dict]]:
    """Return (group name, (arrays, attrs)) of the checkpoint to restart from."""
    problems = []
    for name in (_CKPT_NEW, _CKPT):
        g = f.get(name)
        if g is None:
            continue
        try:  # an unfinished /checkpoint_new fails here and the old /checkpoint stands
            return name, _read_checkpoint_group(g)
        except ValueError as e:
            problems.append(f"/{name}: {e}")
    if problems:
        raise _bad(path, key, f"no valid checkpoint ({'; '.join(problems)})")
    raise _bad(path, key, "no checkpoint")


def _read_checkpoint_group(g) -> tuple[dict, dict]:
    import h5py

    if not _is_group(g):
        raise ValueError("not a group")
    if not g.attrs.get(_COMPLETE, False):
        raise ValueError("incomplete (no completion mark)")
    try:
        manifest = json.loads(g.attrs[_MANIFEST])
    except (KeyError, TypeError, ValueError):
        raise ValueError("no readable manifest") from None
    arrays = {}
    for name, (dt, shape) in manifest.items():
        ds = g.get(name)
        if not isinstance(ds, h5py.Dataset):
            raise ValueError(f"missing dataset {name}")
        a = np.asarray(ds[()])
        if a.dtype.str != dt or list(a.shape) != list(shape):
            raise ValueError(f"dataset {name} is {a.dtype.str} {list(a.shape)}, "
                             f"expected {dt} {list(shape)}")
        arrays[name] = a
    attrs = {k: _py_scalar(v) for k, v in g.attrs.items() if not k.startswith(_RESERVED)}
    return arrays, attrs


def _py_scalar(v):
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, bytes):
        return v.decode()
    return v


def _scalar_attrs(attrs: dict, what: str) -> dict[str, Any]:
    """Check attrs are str -> int/float/str/bool; return them as plain Python values."""
    out = {}
    for k, v in (attrs or {}).items():
        _check_name(k, what)
        if isinstance(v, np.generic):
            v = v.item()
        if not isinstance(v, (bool, int, float, str)):
            raise TypeError(f"{what}: {k} must be an int, float, str or bool, got {type(v)}")
        if isinstance(v, int) and not isinstance(v, bool) and not -2**63 <= v < 2**63:
            raise ValueError(f"{what}: {k} = {v} does not fit in int64")
        out[k] = v
    return out


def _check_name(name, what: str) -> None:
    if not isinstance(name, str) or not name or "/" in name or name in (".", ".."):
        raise ValueError(f"{what}: bad name {name!r}")
    if name.startswith(_RESERVED):
        raise ValueError(f"{what}: names starting with {_RESERVED} are reserved ({name})")


def _checkpoint_array(name: str, a) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in "biufcS" or a.dtype.fields is not None:
        raise TypeError(f"checkpoint array {name}: dtype {a.dtype} cannot be stored")
    return a


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) or (isinstance(v, np.ndarray) and v.ndim == 0
                                                 and v.dtype.kind in "biu")


def _series_value(k: str, v, dt: np.dtype):
    if np.ndim(v) != 0 or isinstance(v, (str, bytes)):
        raise TypeError(f"series column {k}: value must be a number, got {v!r}")
    if dt.kind == "i":
        f = float(v)
        if not (np.isfinite(f) and f == int(f)):
            raise ValueError(f"series column {k} holds integers, got {v!r}")
        return np.int64(int(v))
    return np.float64(v)


def _int_array(a, what: str) -> np.ndarray:
    a = np.asarray(a)
    if a.size == 0:
        return a.astype(np.int64)
    if a.dtype.kind not in "iu":
        raise ValueError(f"{what} must be integers, got dtype {a.dtype}")
    return a.astype(np.int64)


def _rows_of(ids: np.ndarray, bonds: np.ndarray) -> np.ndarray:
    """Return the row index in ids of every id in bonds (ValueError for unknown ids)."""
    if len(np.unique(ids)) != len(ids):
        raise ValueError("ids are not unique")
    if bonds.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if len(ids) == 0:
        raise ValueError(f"bond refers to unknown cell id {bonds.flat[0]}")
    order = np.argsort(ids, kind="stable")
    pos = np.minimum(np.searchsorted(ids, bonds, sorter=order), len(ids) - 1)
    rows = order[pos]
    bad = ids[rows] != bonds
    if bad.any():
        raise ValueError(f"bond refers to unknown cell id {bonds[bad][0]}")
    return rows.astype(np.int64)


def _extras(extra: dict | None, count: int, what: str) -> dict[str, np.ndarray]:
    out = {}
    for name, a in (extra or {}).items():
        _check_name(name, what)
        if name in SNAPSHOT_CORE:
            raise ValueError(f"{what}: {name} is a core snapshot dataset")
        a = np.asarray(a)
        if a.ndim == 0 or a.shape[0] != count:
            raise ValueError(f"{what}: {name} must have {count} rows, got shape {a.shape}")
        out[name] = a
    return out


def scene_of(h5path: Path):
    """Return the Scene a run file was written for (from its root attribute)."""
    from pbem.scene import parse_scene

    attrs = read_root_attrs(h5path, key=str(h5path))
    return parse_scene(json.loads(attrs["scene_toml"]))


def snapshot_times(h5path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Return (indices k, times t) of the complete snapshots, in order of k."""
    import h5py

    with h5py.File(h5path, "r") as f:
        ks = sorted(int(k) for k in f["snapshots"] if "t" in f["snapshots"][k].attrs)
        ts = [float(f["snapshots"][f"{k:06d}"].attrs["t"]) for k in ks]
    return np.array(ks, np.int64), np.array(ts)


def nearest_snapshot(h5path: Path, t: float) -> int:
    """Return the index k of the snapshot whose time is closest to t."""
    import h5py

    with h5py.File(h5path, "r") as f:
        ks = [int(k) for k in f["snapshots"] if "t" in f["snapshots"][k].attrs]
        if not ks:
            raise InputError("--snapshots", f"{h5path} has no snapshots")
        ts = np.array([float(f["snapshots"][f"{k:06d}"].attrs["t"]) for k in ks])
    return ks[int(np.argmin(np.abs(ts - t)))]

"""Pictures of a cell run: snapshots like the paper's Fig. 2 (overview and top view)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .errors import InputError

COLOURS = {0: "#9e9e9e", 1: "#2e7d32", 2: "#c62828"}  # free grey, bonded green, wall red


def _scene_of(h5path: Path):
    """Return the Scene a run file was written for (from its root attribute)."""
    from .runio import read_root_attrs
    from .scene import parse_scene

    attrs = read_root_attrs(h5path, key=str(h5path))
    return parse_scene(json.loads(attrs["scene_toml"]))


def nearest_snapshot(h5path: Path, t: float) -> int:
    """Return the index k of the snapshot whose time is closest to t."""
    import h5py

    with h5py.File(h5path, "r") as f:
        ks = [int(k) for k in f["snapshots"] if "t" in f["snapshots"][k].attrs]
        if not ks:
            raise InputError("--snapshots", f"{h5path} has no snapshots")
        ts = np.array([float(f["snapshots"][f"{k:06d}"].attrs["t"]) for k in ks])
    return ks[int(np.argmin(np.abs(ts - t)))]


def plot_snapshot(run_dir: str | Path, t: float) -> Path:
    """Draw the snapshot nearest t: side view (x-z) and top view (x-y); return DIR/snapshot_t<t>.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle, Rectangle

    from .io import _tmp
    from .runio import read_snapshot

    d = Path(run_dir)
    h5 = d / "run.h5"
    scene = _scene_of(h5)
    snap = read_snapshot(h5, nearest_snapshot(h5, t))
    box = scene.box
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.2), constrained_layout=True)
    for ax, (a, b), title in ((axes[0], (0, 2), "side view (x, z)"),
                              (axes[1], (0, 1), "top view (x, y)")):
        p = snap.positions
        if len(snap.bond_index):
            seg = np.stack([p[snap.bond_index[:, 0]][:, [a, b]], p[snap.bond_index[:, 1]][:, [a, b]]],
                           axis=1)
            # a bond across a periodic face would draw across the box: leave those out
            if box is not None:
                ok = np.abs(seg[:, 0, 1] - seg[:, 1, 1]) < 0.5 * box[b]
                seg = seg[ok]
            ax.add_collection(LineCollection(seg, colors="#66bb6a", linewidths=0.6, zorder=1))
        for code, name in ((0, "free"), (1, "bonded"), (2, "wall")):
            m = snap.states == code
            ax.scatter(p[m, a], p[m, b], s=6 if code == 0 else 9, c=COLOURS[code],
                       label=f"{name} ({int(m.sum())})", zorder=2 + code, linewidths=0)
        if b == 1:
            for body in scene.bodies:
                if body.kind == "pillar" and body.section == "square":
                    h = body.side / 2
                    for dy in ((0.0, -box[1], box[1]) if box else (0.0,)):
                        ax.add_patch(Rectangle((body.center[0] - h, body.center[1] - h + dy),
                                               body.side, body.side, color="#455a64", zorder=0))
                elif body.kind == "pillar":
                    ax.add_patch(Circle(body.center[:2], body.radius, color="#455a64", zorder=0))
        elif b == 2:
            for body in scene.bodies:
                if body.kind == "pillar":
                    h = body.half_extent_xy()[0]
                    ax.axvspan(body.center[0] - h, body.center[0] + h, color="#cfd8dc", zorder=0)
        if box is not None:
            ax.set_xlim(0, box[a])
            ax.set_ylim(0, box[b])
        ax.set_aspect("equal")
        ax.set_xlabel(f"{'xyz'[a]}* = {'xyz'[a]}/a")
        ax.set_ylabel(f"{'xyz'[b]}* = {'xyz'[b]}/a")
        ax.set_title(title, fontsize=9)
    axes[0].legend(loc="upper right", fontsize=8, markerscale=2)
    fig.suptitle(f"t* = {snap.t:g}: {len(snap.ids)} cells, {len(snap.bonds)} bonds")
    out = d / f"snapshot_t{snap.t:g}.png"
    tmp = _tmp(out)
    fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    tmp.replace(out)
    return out

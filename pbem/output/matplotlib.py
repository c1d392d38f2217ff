"""Every picture pbem draws, in one module: matplotlib is imported here and nowhere else.

Snapshots like the paper's Fig. 2, l_st(t) and N(t) (Fig. 3b), the velocity on a slice, and
convergence studies (error against run time). Each function writes a PNG and returns its path
or nothing; none of them is needed to compute anything.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pbem.output.runfile import (nearest_snapshot, read_breakoffs, read_series, read_snapshot,
                                  scene_of)

COLOURS = {0: "#9e9e9e", 1: "#2e7d32", 2: "#c62828"}  # free grey, bonded green, wall red
SHADE_MIN_FRACTION = 0.006  # of the time axis: the narrowest dissociation band drawn (~4 px)
TICK_BASE, TICK_PER_DECADE = 0.03, 0.04  # a break-off's tick height (axes fraction): 1 cell, x10 cells


def plot_snapshot(run_dir: str | Path, t: float) -> Path:
    """Draw the snapshot nearest t: side view (x-z) and top view (x-y); return DIR/snapshot_t<t>.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle, Rectangle

    from pbem.output.files import temp_name

    d = Path(run_dir)
    h5 = d / "run.h5"
    scene = scene_of(h5)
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
    tmp = temp_name(out)
    fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    tmp.replace(out)
    return out


def plot_run(out: str | Path) -> Path:
    """Draw DIR/streamer.png: l_st*(t*) with the break-offs, and the number of adherent cells N(t*) from run.h5."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    out = Path(out)
    fig = series_figure(read_series(out / "run.h5"), read_breakoffs(out / "run.h5"))
    FigureCanvasAgg(fig)
    png = out / "streamer.png"
    tmp = png.with_name(f".{png.name}.tmp{os.getpid()}")
    fig.savefig(tmp, format="png")
    os.replace(tmp, png)
    return png


def tick_heights(cells) -> np.ndarray:
    """Return the tick heights (k,) in axes fraction of break-offs of cells (k,): TICK_BASE + TICK_PER_DECADE log10(cells)."""
    return TICK_BASE + TICK_PER_DECADE * np.log10(np.maximum(np.asarray(cells, float), 1.0))


def series_figure(series: dict[str, np.ndarray], breakoffs: list[dict] | None = None):
    """Return the streamer figure (two panels sharing t*) for a series dict and break-offs [{t, cells, ...}].

    The l_st panel has the second-longest strand's l_st (series streamer_length_2nd) when
    there is one, and a tick at each break-off's t rising from the bottom axis, taller for
    more cells (tick_heights).
    """
    from matplotlib.figure import Figure

    t = np.asarray(series.get("t", []), dtype=float)
    lst = np.asarray(series.get("streamer_length", []), dtype=float)
    nad = np.asarray(series.get("n_adherent", []), dtype=float)
    fig = Figure(figsize=(7.0, 5.5), dpi=110)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    few = len(t) <= 30
    ax1.plot(t, lst, "-", color="C0", marker="o" if few else None, ms=4)
    l2 = np.asarray(series.get("streamer_length_2nd", []), dtype=float)
    if len(l2) == len(t) and np.nanmax(l2, initial=0.0) > 0:
        ax1.plot(t, l2, "-", color="C0", alpha=0.4, lw=0.8, label="second-longest strand")
    if breakoffs:
        tb = np.array([b["t"] for b in breakoffs], float)
        h = tick_heights([b["cells"] for b in breakoffs])
        ax1.vlines(tb, 0.0, h, transform=ax1.get_xaxis_transform(), color="C2", lw=1.0,
                   label=f"break-off ({len(tb)}; tick +{TICK_PER_DECADE:g} per x10 cells)")
    ax2.plot(t, nad, "-", color="C1", marker="o" if few else None, ms=4,
             drawstyle="steps-post")
    ax1.set_ylabel(r"$l_{st}^* = l_{st}/a$")
    ax2.set_ylabel(r"$N$ (adherent cells)")
    ax2.set_xlabel(r"$t^* = tU/a$")
    ax1.set_title("streamer length downstream of the third pillar row", fontsize=10)
    note = None
    if len(t) == 0:
        note = "no output rows yet: the series is empty"
        ax1.set_xlim(0.0, 1.0)
    elif len(t) == 1:
        note = f"only one output row (t* = {t[0]:g})"
        ax1.set_xlim(t[0] - 1.0, t[0] + 1.0)
    if note:
        for ax in (ax1, ax2):
            ax.text(0.5, 0.92, note, transform=ax.transAxes, ha="center", va="top",
                    color="0.35")
    from pbem.output.metrics import dissociations

    events = dissociations(t, lst) if len(t) > 1 else []
    # A fall within one output row of a long run would be a sub-pixel hairline: widen each
    # band, about its middle, to a fraction of the axis that stays visible.
    min_w = SHADE_MIN_FRACTION * (float(t[-1] - t[0]) if len(t) > 1 else 0.0)
    for k, e in enumerate(events):  # each descent into a low, shaded on both panels
        a, b = e.t_fall, e.t_low
        if b - a < min_w:
            mid = 0.5 * (a + b)
            a, b = mid - 0.5 * min_w, mid + 0.5 * min_w
        for ax in (ax1, ax2):
            ax.axvspan(a, b, color="C3", alpha=0.25, lw=0,
                       label="dissociation (pbem.output.metrics)" if k == 0 and ax is ax1 else None)
    if events or breakoffs or ax1.get_legend_handles_labels()[0]:
        ax1.legend(loc="upper left", fontsize=8, frameon=False)
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig


# -- XDMF ---------------------------------------------------------------------------------------


def plot_slice(out: Path, x: np.ndarray, y: np.ndarray, z0: float, u: np.ndarray) -> None:
    """Draw DIR/slice.png: speed and streamlines on the plane z = z0."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    speed = np.linalg.norm(u, axis=2)
    w = 9.0
    h = max(2.5, w * (y[-1] - y[0]) / max(x[-1] - x[0], 1e-9) + 1.2)
    fig, ax = plt.subplots(figsize=(w, h), dpi=110)
    im = ax.pcolormesh(x, y, speed, shading="auto", cmap="viridis")
    # inside rigid bodies the velocity is zero up to discretisation noise: no streamlines there
    still = speed < 0.05 * max(float(np.median(speed)), 1e-300)
    ux = np.ma.masked_where(still, u[..., 0])
    uy = np.ma.masked_where(still, u[..., 1])
    ax.streamplot(x, y, ux, uy, color="w", linewidth=0.5, density=1.2, arrowsize=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x / a")
    ax.set_ylabel("y / a")
    ax.set_title(f"|u| / U on the plane z = {z0:g} (eq. 2.1)", fontsize=10)
    fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    tmp = out / ".slice.png.tmp"
    fig.savefig(tmp, format="png")
    plt.close(fig)
    os.replace(tmp, out / "slice.png")


def plot_convergence(rows, key, ref_name, order, path: Path,
          ylabel: str = "relative error of the body forces") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    pts = [(r["time_s"], r["error"], r["value"]) for r in rows if r["error"]]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9.5, 4.0), dpi=110)
    if pts:
        t, e, v = zip(*pts)
        ax.loglog(t, e, "o-")
        for ti, ei, vi in pts:
            ax.annotate(f"{vi}", (ti, ei), textcoords="offset points", xytext=(5, 5), fontsize=8)
        x = np.array([float(vi) for vi in v])
        bx.loglog(x, e, "o-", label="measured")
        if np.isfinite(order) and len(x) > 1:
            c = np.polyfit(np.log(x), np.log(np.array(e)), 1)
            xx = np.geomspace(x.min(), x.max(), 20)
            bx.loglog(xx, np.exp(np.polyval(c, np.log(xx))), "--", label=f"fit: order {order:.2f}")
        bx.legend(fontsize=8)
        bx.set_xticks(x)
        bx.set_xticklabels([f"{vi}" for vi in v], fontsize=8)
        ax.set_xticks(t)
        ax.set_xticklabels([f"{ti:.3g}" for ti in t], fontsize=8)
    for a in (ax, bx):
        a.grid(True, which="both", alpha=0.3)
        for axis in (a.xaxis, a.yaxis):
            axis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("run time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title("error against run time", fontsize=10)
    bx.set_xlabel(key)
    bx.set_title(f"error against {key}", fontsize=10)
    fig.suptitle(f"reference: {ref_name}", fontsize=9)
    fig.tight_layout()
    tmp = path.with_name("." + path.name)
    fig.savefig(tmp, format="png")
    plt.close(fig)
    tmp.replace(path)


def plot_work_precision(panels: list[tuple[str, dict[str, list[tuple[float, float, str]]]]],
                        path: Path) -> None:
    """Draw error against wall time (log-log), one panel per problem and one line per scheme.

    panels: [(title, {label: [(seconds, error, point label), ...]})].
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.0), dpi=110,
                             squeeze=False)
    for ax, (title, lines) in zip(axes[0], panels):
        for label, pts in lines.items():
            pts = [p for p in pts if p[1] > 0 and np.isfinite(p[1])]
            if not pts:
                continue
            t, e, names = zip(*pts)
            ax.loglog(t, e, "o-" if "dt" in label else "s--", label=label, ms=4)
            for ti, ei, ni in pts:
                ax.annotate(ni, (ti, ei), textcoords="offset points", xytext=(4, 3), fontsize=6)
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xlabel("wall time of the stepping (s)")
        ax.set_ylabel("error (a)")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name("." + path.name)
    fig.savefig(tmp, format="png")
    plt.close(fig)
    tmp.replace(path)


def plot_rheology(result: dict, path: Path) -> Path:
    """Draw Fig. 9b: mean stress against mean strain and against strain rate, with the fitted lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = result["data"]
    sig = np.asarray(d["sigma"])
    # the axes name the readings used (output.rheology.STRAIN_READINGS, RATE_READINGS)
    strain = {"spring": "spring strain ε_s = T/(k r⁰)", "bond": "bond strain (|r| − r⁰)/r⁰"}
    rate = {"dashpot": "dashpot strain rate T/(c r⁰) (U/a)",
            "velocity": "bond strain rate, velocities (U/a)"}
    xe = strain.get(result.get("strain_reading"), "strain ε")
    xr = rate.get(result.get("rate_reading"), "strain rate ε̇ (U/a)")
    if result.get("rate_from_rows"):
        xr = "d ε̄/dt between rows (U/a)"
    fig, axes = plt.subplots(1, 2, figsize=(9.5, 4.0), dpi=110)
    for ax, key, fit, name, label in ((axes[0], "eps", result["fit_strain"], "E*", xe),
                                       (axes[1], "eps_rate", result["fit_strain_rate"], "μ_s*",
                                        xr)):
        x = np.asarray(d[key])
        sc = ax.scatter(x, sig, c=d["t"], s=12, cmap="viridis")
        xx = np.linspace(x.min(), x.max(), 2)
        ax.plot(xx, fit["slope"] * xx + fit["intercept"], "k--",
                label=f"{name} = {fit['slope']:.3g} ± {fit['slope_se']:.2g}, R² = {fit['r2']:.2f}")
        ax.set_xlabel(label)
        ax.set_ylabel("stress σ (μU/a)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.colorbar(sc, ax=axes, label="t*")
    w = result["window"]
    fig.suptitle(f"streamer cubes of {result['cube']:g}a downstream, t* in [{w[0]:g}, {w[1]:g}], "
                 f"{result['points']} output rows (≥ {result.get('min_cubes', 1)} cubes)",
                 fontsize=9)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    fig.savefig(tmp, format="png")
    plt.close(fig)
    os.replace(tmp, path)
    return path


# -- sweeps: `pbem plot DIR` on a sweep folder (Figs 4-7a; the numbers: pbem.output.sweeps) -----

SWEEP_LABELS = {  # axis labels: the paper's starred dimensionless quantities
    "adhesion.r_ad": r"$r_{ad}^* = r_{ad}/a$ (adhesion distance)",
    "adhesion.r_det": r"$r_{det}^* = r_{det}/a$ (detachment distance)",
    "adhesion.k": r"$k^* = k/\mu U$ (spring constant)",
    "adhesion.c": r"$c^* = c/\mu a$ (damping coefficient)",
    "cells.influx_rate": r"influx rate (cells per $a/U$ through the inlet)",
    "influx_density": r"influx density (cells per $a^2$ per $a/U$)",
    "l_st_mean": r"$\bar{l}_{st}^* = \bar{l}_{st}/a$ (streamer length)",
    "N_mean": r"$\bar{N}$ (adherent cells)",
    "E": r"$E^* = Ea/\mu U$ (Young's modulus)",
    "mu_s": r"$\mu_s^* = \mu_s/\mu$ (elongational viscosity)",
}
SWEEP_NAMES = {"adhesion.r_ad": r"$r_{ad}^*$", "adhesion.r_det": r"$r_{det}^*$",
               "adhesion.k": r"$k^*$", "adhesion.c": r"$c^*$", "l_st_mean": r"$\bar{l}_{st}^*$",
               "N_mean": r"$\bar{N}$", "E": r"$E^*$", "mu_s": r"$\mu_s^*$",
               "cells.influx_rate": "influx rate"}


def _save_figure(fig, path: Path) -> Path:
    """Write a matplotlib Figure to path as a PNG, atomically; return path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)
    return path


def _held_text(fixed: dict) -> str:
    from pbem.output.sweeps import show

    return ", ".join(f"{SWEEP_NAMES.get(k, k)} = {show(v)}" for k, v in fixed.items())


def _fit_text(fit: dict) -> str:
    se = f" ± {fit['p_se']:.2g}" if fit.get("p_se") is not None else f" ({fit['n']} points)"
    return f"power law, slope {fit['p']:.3g}{se}"


def seed_bars(n: np.ndarray, sd: np.ndarray, given: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return (the seeds' own s.d. where n > 1 else NaN, the given s.d. where n == 1 else NaN) per point."""
    n, sd = np.asarray(n), np.asarray(sd, float)
    own = np.where(n > 1, sd, np.nan)
    lent = np.where(n == 1, np.nan if given is None else float(given), np.nan)
    return own, lent


def plot_sweep_figure(pl, path: Path, scatter: dict | None = None) -> Path:
    """Draw one of Figs 4-6 from a pbem.output.sweeps.Plan: a panel per column, a line per value
    of pl.line, seed means with ±1 s.d. bars, fitted power laws dashed with their slope in the
    legend; a single-seed point gets the bar of scatter[column] (`pbem plot --scatter`), drawn
    lighter, or none; return path."""
    from matplotlib.figure import Figure

    from pbem.output.statements import LOG_OFFSET
    from pbem.output.sweeps import show

    n = len(pl.panels)
    fig = Figure(figsize=(4.9 * n + 0.9, 4.5), dpi=110)
    axes = fig.subplots(1, n, squeeze=False)[0]
    seeds = 0
    for ax, panel in zip(axes, pl.panels):
        for i, ln in enumerate(panel.lines):
            colour = f"C{i % 10}"
            seeds = max(seeds, int(ln.n.max()))
            label = (f"{SWEEP_NAMES.get(pl.line, pl.line)} = {show(ln.value)}" if ln.value is not None
                     else "mean ± s.d. over seeds")
            if ln.fit:
                label += f": {_fit_text(ln.fit)}"
            own, lent = seed_bars(ln.n, ln.sd, (scatter or {}).get(panel.column))
            ax.errorbar(ln.x, ln.mean, yerr=own, fmt="o-", color=colour, ms=5, capsize=3,
                        lw=1.2, label=label)
            if np.isfinite(lent).any():  # the seed scatter measured elsewhere (--scatter)
                given = scatter[panel.column]
                # a relative s.d. of mean + offset: the bar spans (mean + offset) e^(±s) - offset
                m = np.asarray(ln.mean, float) + LOG_OFFSET[panel.column]
                bar = np.vstack([m * (1.0 - np.exp(-lent)), m * (np.exp(lent) - 1.0)])
                text = f"×/÷ e^{given:.2g}: the relative seed s.d. given (--scatter)"
                ax.errorbar(ln.x, ln.mean, yerr=bar, fmt="none", ecolor=colour, alpha=0.45,
                            capsize=2, lw=0.9, label=text if i == 0 else None)
            if ln.fit:
                xx = np.geomspace(ln.x.min(), ln.x.max(), 50)
                ax.plot(xx, ln.fit["prefactor"] * xx ** ln.fit["p"], "--", color=colour, lw=0.9)
        if pl.logx:
            ax.set_xscale("log")
        if pl.logy:
            ax.set_yscale("log")
        ax.set_xlabel(SWEEP_LABELS.get(pl.x, pl.x))
        ax.set_ylabel(SWEEP_LABELS.get(panel.column, panel.column))
        ax.set_title(f"({panel.letter})", loc="left", fontsize=10)
        ax.grid(True, which="both" if (pl.logx or pl.logy) else "major", alpha=0.3)
        ax.legend(fontsize=7, frameon=False)
    held = _held_text(pl.fixed)
    fig.suptitle(f"{pl.figure}" + (f" at {held}" if held else "") + f"\n{pl.runs} ok runs; "
                 f"mean ± s.d. over up to {seeds} seed(s);\n"   # a line of its own: fits one panel
                 + ("a single seed's bar is the s.d. given by --scatter" if scatter else
                    "no bar on a single seed"), fontsize=9)
    fig.tight_layout()
    return _save_figure(fig, path)


def _contour_lines(x: np.ndarray, y: np.ndarray, z: np.ndarray, level: float) -> list[np.ndarray]:
    """Return the level's contour lines [(k, 2), ...] of z (ny, nx) on the grid x (nx,), y (ny,)
    (NaN: no data), linear in the given coordinates."""
    import warnings

    from matplotlib.figure import Figure

    ax = Figure().subplots()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no contour levels were found"
        cs = ax.contour(x, y, np.ma.masked_invalid(z), levels=[level])
    out = []
    for p in cs.get_paths():
        out += [s for s in p.to_polygons(closed_only=False) if len(s) > 1]
    return out


def plot_phase(ph: dict, path: Path) -> Path:
    """Draw Fig. 7a from pbem.output.sweeps.phase: the seed-mean l_st* over (c*, influx density),
    log-log, coloured about the threshold, the l_st* = threshold contour (linear in l_st*
    against log c*, log influx), the boundary points per c* and the fitted power law with
    p ± p_se; return path."""
    import math

    from matplotlib.colors import Normalize, TwoSlopeNorm
    from matplotlib.figure import Figure
    from matplotlib.ticker import LogFormatterSciNotation

    from pbem.output.sweeps import grid

    pts = ph["points"]
    c = np.array([p["c"] for p in pts])
    q = np.array([p["influx"] for p in pts])
    lst = np.array([p["l_st_mean"] for p in pts])
    thr = ph["threshold"]
    fig = Figure(figsize=(7.0, 5.2), dpi=110)
    ax = fig.subplots()
    # colour: l_st* on a log scale (it spans decades) diverging about the threshold
    floor = thr / 100.0
    v = np.log10(np.maximum(lst, floor))
    lo, hi, mid = float(v.min()), float(v.max()), math.log10(thr)
    norm = (TwoSlopeNorm(vcenter=mid, vmin=lo, vmax=hi) if lo < mid < hi
            else Normalize(lo, hi if hi > lo else lo + 1.0))
    sc = ax.scatter(c, q, c=v, cmap="coolwarm", norm=norm, s=70, edgecolors="k",
                    linewidths=0.5, zorder=3)
    cb = fig.colorbar(sc, ax=ax, label=SWEEP_LABELS["l_st_mean"] + ", log scale")
    ticks = [t for t in (0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000)
             if lo <= math.log10(t) <= hi]
    cb.set_ticks([math.log10(t) for t in ticks], labels=[f"{t:g}" for t in ticks])
    cu, qu, z = grid(c, q, lst)
    if len(cu) > 1 and len(qu) > 1 and np.isfinite(z).sum() >= 3:
        for k, s in enumerate(_contour_lines(np.log10(cu), np.log10(qu), z, thr)):
            ax.plot(10 ** s[:, 0], 10 ** s[:, 1], "-", color="0.3", lw=1.2, zorder=2,
                    label=rf"$\bar{{l}}_{{st}}^* = {thr:g}$ (contour)" if k == 0 else None)
    b = ph["boundary"]
    if b:
        ax.plot([p["c"] for p in b], [p["influx"] for p in b], "D", mfc="none", mec="k", ms=8,
                zorder=4, label=f"boundary per $c^*$ ({len(b)}; interpolated in log influx)")
    if ph["p"] is not None:
        cb_ = [p["c"] for p in b]
        cc = np.geomspace(min(cb_), max(cb_), 50)  # over the boundary's c*, no extrapolation
        se = f" ± {ph['p_se']:.2g}" if ph["p_se"] is not None else " (2 points: no s.e.)"
        ax.plot(cc, ph["prefactor"] * cc ** ph["p"], "-", color="red", lw=1.6, zorder=2,
                label="fitted threshold: influx $\\propto c^{*p}$")
        text = (f"threshold influx = {ph['prefactor']:.3g} $c^{{*p}}$\n"
                f"p = {ph['p']:.3f}{se} ({ph['fit_points']} values of $c^*$)")
        if ph.get("p_range"):
            text += f"\nthe brackets allow p in [{ph['p_range'][0]:.2f}, {ph['p_range'][1]:.2f}]"
    else:
        text = f"{len(b)} boundary point(s): no power-law fit (needs 2)"
    ups = [s for s in ph["skipped"] if "boundary_above" in s]
    if ups:  # all runs below: the boundary lies above the largest influx run there
        ax.plot([s["c"] for s in ups], [s["boundary_above"] * 1.35 for s in ups], "^", mfc="none",
                mec="k", ms=8, zorder=4, label="no crossing: the boundary lies above")
    if ph["skipped"]:
        text += "\nno crossing at $c^*$ = " + ", ".join(f"{s['c']:g}" for s in ph["skipped"])
    inv = ph.get("inverse_law")
    if inv is not None:
        lo_a, hi_a = inv["A"]
        text += ("\ninflux = A/$c^*$ fits every bracket and bound for A in "
                 f"({lo_a:.3g}, {hi_a:.3g}]" if lo_a < hi_a else
                 "\nno influx = A/$c^*$ passes every bracket and bound")
    ax.text(0.02, 0.02, text, transform=ax.transAxes, fontsize=8, va="bottom",
            bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.7"})
    ax.set_xscale("log")
    ax.set_yscale("log")
    # room above the points for the triangles and below them for the fit's box
    ax.set_ylim(float(q.min()) / 5.0, float(q.max()) * 2.2)
    # label some minor ticks too: the range is about two decades, where matplotlib labels none
    ax.yaxis.set_minor_formatter(LogFormatterSciNotation(labelOnlyBase=False, minor_thresholds=(3, 0.4)))
    ax.set_xlabel(SWEEP_LABELS["adhesion.c"])
    ax.set_ylabel(SWEEP_LABELS["influx_density"])
    ax.grid(True, which="both", alpha=0.3)
    # below the axes: inside, it hid the points and triangles of the top row
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, frameon=False)
    held = _held_text({k: v for k, v in ph["fixed"].items()})
    ax.set_title(f"{ph['figure']}: streamer ($\\bar{{l}}_{{st}}^* \\geq {thr:g}$) against influx "
                 f"and damping" + (f"\nat {held}" if held else "") + f"; inlet {ph['inlet_area']:g} $a^2$",
                 fontsize=9)
    fig.tight_layout()
    return _save_figure(fig, path)

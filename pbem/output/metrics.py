"""Quantities read off a run's time series: time averages (Figs 4-5), dissociation events and break-offs (Fig. 3b).

Plain numpy on the arrays of /series and the rows of /breakoffs (pbem.output.runfile.read_series,
read_breakoffs); no PETSc, no files.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

DROP_A = 10.0      # a: the smallest fall of l_st that counts as a dissociation
DROP_FRACTION = 0.3  # ... and at least this fraction of the peak it falls from
OUTLET_FRACTION = 0.9  # l_st has reached the outlet at this fraction of Lx - face (81a of 90a)
SIZE_BINS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)  # lower edges of the break-off size bins (cells)


@dataclass
class Dissociation:
    """One fall of the streamer length from a peak to the lowest value before it regrows."""

    t_peak: float       # t* of the peak
    l_peak: float       # l_st* there (a)
    t_fall: float       # t* where the descent that crosses the threshold starts (the break-off)
    t_low: float        # t* of the lowest l_st* before it regrows
    l_low: float
    n_peak: int         # wall-connected cells N at the peak ...
    n_low: int          # ... and at the low
    shed: int           # cells that lost their connection to the wall in (t_peak, t_low]


def reference_face(x_face: float | None, pos: np.ndarray, states: np.ndarray, wall: int) -> float:
    """Return the x that l_st and the streamer cubes count from: the bodies' downstream face,
    or without bodies the wall cells' largest x (0 without wall cells); wall: their state code."""
    if x_face is not None:
        return float(x_face)
    w = np.asarray(states) == wall
    return float(np.asarray(pos)[w, 0].max()) if w.any() else 0.0


def _threshold(level: float, drop: float, fraction: float) -> float:
    return max(drop, fraction * abs(level))


def dissociations(t, l_st, n_adherent=None, n_shed=None, drop: float = DROP_A,
                  fraction: float = DROP_FRACTION) -> list[Dissociation]:
    """Return the dissociation events of a series t (R,), l_st (R,) in a, optional N and n_shed (R,).

    A zigzag with hysteresis: from a peak P, a fall to P - max(drop, fraction P) or below
    starts an event; the event's low L is the smallest l_st until l_st has regrown to
    L + max(drop, fraction L), and the next peak is sought from there. Noise smaller than the
    thresholds neither starts nor ends an event. A fall still under way at the last row is
    reported with the lowest value so far.
    """
    t = np.asarray(t, float)
    y = np.asarray(l_st, float)
    if t.shape != y.shape or t.ndim != 1:
        raise ValueError(f"t and l_st must be 1-D and of one length, got {t.shape}, {y.shape}")
    nad = np.zeros(len(t), int) if n_adherent is None else np.asarray(n_adherent, int)
    shed = np.zeros(len(t), int) if n_shed is None else np.asarray(n_shed, int)
    events: list[Dissociation] = []
    if len(t) == 0:
        return events
    ip = 0          # the current peak's row (rising) ...
    il = None       # ... or the current low's row (falling)
    ic = 0          # the row where the fall crossed the threshold
    for i in range(1, len(y)):
        if il is None:
            if y[i] > y[ip]:
                ip = i
            elif y[i] <= y[ip] - _threshold(y[ip], drop, fraction):
                il = ic = i
        else:
            if y[i] < y[il]:
                il = i
            elif y[i] >= y[il] + _threshold(y[il], drop, fraction):
                events.append(_event(t, y, nad, shed, ip, ic, il))
                ip, il = i, None
    if il is not None:
        events.append(_event(t, y, nad, shed, ip, ic, il))
    return events


def _event(t, y, nad, shed, ip: int, ic: int, il: int) -> Dissociation:
    # The break-off is the start of the monotone descent through the threshold crossing ic,
    # not of the last descent into the low: a fall in two steps (28a -> 11a, a pause, -> 3a)
    # starts at the first step.
    i = ic
    while i > ip and y[i - 1] >= y[i]:
        i -= 1
    while i < ic and y[i + 1] == y[i]:  # a flat top is not yet the descent
        i += 1
    return Dissociation(float(t[ip]), float(y[ip]), float(t[i]), float(t[il]), float(y[il]),
                        int(nad[ip]), int(nad[il]), int(shed[il] - shed[ip]))


def dissociation_summary(series: dict, drop: float = DROP_A,
                         fraction: float = DROP_FRACTION) -> dict:
    """Return summary.json's streamer.dissociations for a series dict (/series of run.h5)."""
    ev = dissociations(series.get("t", []), series.get("streamer_length", []),
                       series.get("n_adherent"), series.get("n_shed"), drop, fraction)
    peaks = np.array([e.t_peak for e in ev])
    return {
        "count": len(ev),
        "mean_interval": float(np.diff(peaks).mean()) if len(ev) > 1 else None,
        "events": [asdict(e) for e in ev],
        "criterion": (f"l_st falls from a peak P by >= max({drop:g} a, {fraction:g} P); the "
                      f"event's low L ends when l_st regrows by max({drop:g} a, {fraction:g} L)"),
    }


def size_histogram(sizes) -> list[int]:
    """Return the count of break-offs (sizes (k,) cells) in each SIZE_BINS bin [edge, next edge)."""
    edges = np.append(np.asarray(SIZE_BINS, float), np.inf)
    return [int(c) for c in np.histogram(np.asarray(sizes, float), bins=edges)[0]]


def breakoff_summary(breakoffs: list[dict], t, l_st, l_outlet: float | None,
                     t_from: float | None = 0.0) -> dict:
    """Return summary.json's streamer.breakoff_stats: counts and sizes of break-offs
    [{t, cells, ...}], in all and from the first row of t (R,), l_st (R,) a with
    l_st >= OUTLET_FRACTION l_outlet (a: Lx - the face l_st counts from) on; t_from: the
    time recording began (None: the file records none)."""
    t = np.asarray(t, float)
    y = np.asarray(l_st, float)
    sizes = np.array([b["cells"] for b in breakoffs], np.int64)
    tb = np.array([b["t"] for b in breakoffs], float)
    reach = None
    if l_outlet is not None and len(t):
        hit = np.flatnonzero(y >= OUTLET_FRACTION * l_outlet)
        reach = float(t[hit[0]]) if len(hit) else None
    after = tb >= reach if reach is not None else np.zeros(len(tb), bool)
    return {
        "count": len(breakoffs), "cells": int(sizes.sum()),
        "max_cells": int(sizes.max()) if len(sizes) else 0,
        "recorded_from": t_from,
        "outlet_length": l_outlet, "t_outlet": reach,
        "count_after_outlet": int(after.sum()), "cells_after_outlet": int(sizes[after].sum()),
        "size_bins": list(SIZE_BINS), "sizes_after_outlet": size_histogram(sizes[after]),
        "sizes": size_histogram(sizes),
        "definition": ("a break-off is a piece (connected through its own bonds) of the cells "
                       "that lost their wall connection in one step and are still in the box; "
                       f"t_outlet: the first row with l_st >= {OUTLET_FRACTION:g} (Lx - face); "
                       "sizes: counts of break-offs with cells in [size_bins[i], size_bins[i+1])"),
    }


def streamer_summary(series: dict, t_from: float, t_to: float, x_face: float | None,
                     breakoffs: list[dict] | None = None, l_outlet: float | None = None,
                     breakoffs_from: float | None = 0.0) -> dict:
    """Return summary.json's `streamer`: means of l_st (a) and N over the rows with t in [t_from, t_to],
    dissociations, and break-offs.

    series: /series of run.h5 as a dict of arrays; x_face: the downstream face l_st counts from;
    breakoffs: /breakoffs rows (read_breakoffs); l_outlet: Lx - face (a), None without a box.
    """
    t = np.asarray(series.get("t", []), float)
    sel = (t >= t_from - 1e-9) & (t <= t_to + 1e-9)

    def mean(k):
        return float(np.mean(np.asarray(series[k])[sel])) if sel.any() else None

    return {
        "mean_length": mean("streamer_length"), "mean_adherent": mean("n_adherent"),
        "window": [t_from, float(t[sel].max()) if sel.any() else t_to], "rows_averaged": int(sel.sum()),
        "max_length": float(np.max(series["streamer_length"])) if len(t) else None,
        "units": "length a; N = cells joined to a wall cell through bonds",
        "downstream_face_x": x_face,
        "dissociations": dissociation_summary(series),  # Fig. 3b's falls of l_st
        "breakoffs": list(breakoffs or []),  # every piece that lost its wall connection
        "breakoff_stats": breakoff_summary(breakoffs or [], t, series.get("streamer_length", []),
                                           l_outlet, breakoffs_from),
    }

"""Long runs: a progress bar (log lines off a terminal) and a stop on SIGINT/SIGTERM after a whole step."""

from __future__ import annotations

import math
import os
import signal
import sys
import time
from collections import deque
from typing import Callable


class StopRequest:
    """Catch SIGINT and SIGTERM during the step loop so the run ends after a whole step.

    The first signal only sets `signum`; the loop then writes a checkpoint and raises
    Interrupted. A second one restores the previous handlers and raises KeyboardInterrupt at
    once (the last checkpoint written stays valid: checkpoints are replaced atomically).
    Outside the main thread (no handlers possible: a sweep's run in a Dask worker) only the
    file `flag` asks for a stop: a stopping sweep creates it (requested()).
    """

    SIGNALS = ("SIGINT", "SIGTERM")

    def __init__(self, flag: str | os.PathLike | None = None):
        self.signum = 0
        self._old = {}
        self.flag = flag

    def requested(self) -> bool:
        """Return whether a signal came or the flag file exists (one stat per call)."""
        return bool(self.signum) or (self.flag is not None and os.path.exists(self.flag))

    def __enter__(self) -> "StopRequest":
        import threading

        if threading.current_thread() is threading.main_thread():
            for name in self.SIGNALS:
                sig = getattr(signal, name)
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum:
            self._restore()
            raise KeyboardInterrupt
        self.signum = signum

    def _restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}

    def __exit__(self, *exc) -> None:
        self._restore()


ETA_WINDOW = 600.0  # s of wall time the progress line's rate is measured over


def duration(s: float) -> str:
    """Return s seconds as '42 s', '17 min' or '3.4 h' ('?' when not finite)."""
    if not math.isfinite(s):
        return "?"
    if s < 120.0:
        return f"{s:.0f} s"
    if s < 7200.0:
        return f"{s / 60.0:.0f} min"
    return f"{s / 3600.0:.1f} h"


class Progress:
    """A progress bar on a terminal, plain log lines every 30 s otherwise."""

    def __init__(self, progress: Callable[[str], None], total: int, what: str,
                 start: int = 0, stream=None, per_unit: float | None = None):
        """per_unit: counts per unit of simulated time (steps: 1/dt); then the line also
        gives the wall time per unit of simulated time, at the recent rate."""
        self.progress, self.total, self.what = progress, max(total, 1), what
        self.per_unit = per_unit
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = self.last = time.perf_counter()
        self.start = start
        self.every = 0.5 if self.tty else 30.0
        self.samples: deque[tuple[float, int]] = deque([(self.t0, start)])  # (time, done)

    def update(self, done: int, text: str) -> None:
        now = time.perf_counter()
        if now - self.last < self.every and done < self.total:
            return
        self.last = now
        frac = done / self.total
        # the rate over the last ETA_WINDOW s: a run whose cost per step changes (a slow patch,
        # more cells) is not judged by its start
        while len(self.samples) > 1 and now - self.samples[1][0] >= ETA_WINDOW:
            self.samples.popleft()
        t_ref, d_ref = self.samples[0]
        self.samples.append((now, done))
        rate = (done - d_ref) / max(now - t_ref, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        tail = f"ETA {duration(eta)}"
        if self.per_unit and rate > 0:
            tail = f"{duration(self.per_unit / rate)} per unit time, {tail}"
        if self.tty:
            w = 24
            bar = "#" * int(w * frac) + "-" * (w - int(w * frac))
            self.stream.write(f"\r{self.what} [{bar}] {100 * frac:5.1f}% {text} {tail}   ")
            self.stream.flush()
        else:
            self.progress(f"{self.what} {100 * frac:.1f}% {text}, {tail}")

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


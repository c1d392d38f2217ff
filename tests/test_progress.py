"""The progress line: its ETA follows the recent rate, and durations read as s, min or h."""

from __future__ import annotations

import io

from pbem.sim import progress as S


def test_eta_uses_the_rate_of_the_last_window(monkeypatch):
    """10 steps/s for 2000 s, then 1 step/s: after ETA_WINDOW s at the new rate the ETA is
    (steps left) / 1 s, not the run's mean rate."""
    clock = [0.0]
    monkeypatch.setattr(S.time, "perf_counter", lambda: clock[0])
    lines = []
    p = S.Progress(lines.append, total=100_000, what="run", stream=io.StringIO())
    done = 0
    for _ in range(200):  # 10 s per update
        clock[0] += 10.0
        done += 100
        p.update(done, "")
    for _ in range(70):
        clock[0] += 10.0
        done += 10
        p.update(done, "")
    left = 100_000 - done
    assert lines[-1].endswith(f"ETA {S.duration(left / 1.0)}"), lines[-1]
    mean = done / clock[0]
    assert S.duration(left / mean) != S.duration(left / 1.0)


def test_duration_units():
    assert [S.duration(x) for x in (5.2, 119.0, 600.0, 7199.0, 9000.0, float("inf"))] == \
        ["5 s", "119 s", "10 min", "120 min", "2.5 h", "?"]


def test_line_gives_wall_time_per_unit_of_simulated_time(monkeypatch):
    """2 steps/s at dt = 0.05 (20 steps per unit time) is 10 s per unit time."""
    clock = [0.0]
    monkeypatch.setattr(S.time, "perf_counter", lambda: clock[0])
    lines = []
    p = S.Progress(lines.append, total=10_000, what="run", stream=io.StringIO(), per_unit=20.0)
    for k in range(1, 11):
        clock[0] += 60.0
        p.update(120 * k, "t=1")
    assert lines[-1].endswith(f"t=1, 10 s per unit time, ETA {S.duration((10_000 - 1200) / 2.0)}"), lines[-1]
    assert lines[-1].count("ETA") == 1, lines[-1]


def test_terminal_line_names_the_eta_once(monkeypatch):
    clock = [0.0]
    monkeypatch.setattr(S.time, "perf_counter", lambda: clock[0])

    class Tty(io.StringIO):
        def isatty(self):
            return True

    out = Tty()
    p = S.Progress(lambda msg: None, total=1000, what="run", stream=out, per_unit=20.0)
    clock[0] += 10.0
    p.update(20, "t=1")
    line = out.getvalue().split("\r")[-1]
    assert line.count("ETA") == 1 and "10 s per unit time, ETA" in line, line

"""No input ends in a traceback (issue 23): every key of a small cell scene, mutated, gives status 0 or 2.

Each mutation replaces one leaf value (wrong types, NaN, +-inf, 0, negative, huge and tiny
numbers, empty lists and tables) or drops one table, writes the scene as TOML and runs
`pbem run` in this process. A status of 1 (pbem's own fault) or an escaping exception fails;
so does more than one line on stderr for a refused scene.
"""

import copy
import math

import pytest

from pbem.scene import dump_toml

BASE = {
    "domain": {"box": [20.0, 10.0, 10.0], "flow": [1.0, 0.0, 0.0]},
    "ewald": {"tol": 1e-4},
    "cells": {"radius": 1.0, "influx_rate": 2.0, "seed": 1,
              "place": [{"position": [5.0, 5.0, 5.0], "state": "wall"},
                        {"position": [7.0, 5.0, 5.0], "state": "free"}]},
    "adhesion": {"k": 10.0, "c": 20.0, "r_ad": 3.0, "r_det": 6.0},
    "time": {"t_end": 0.4, "dt": 0.1, "scheme": "rk2", "tol": 0.2},
    "output": {"every": 0.2, "checkpoint_every": 0.4},
}

BAD_VALUES = ["x", True, [], {}, [1.0], math.nan, math.inf, -math.inf, 0, -1, -1.5, 1e300,
              1e-300, 7]


def mutations():
    """(label, scene dict) for every leaf value replaced by every bad value, and every table dropped."""
    for table, keys in BASE.items():
        dropped = copy.deepcopy(BASE)
        del dropped[table]
        yield f"no [{table}]", dropped
        empty = copy.deepcopy(BASE)
        empty[table] = {}
        yield f"[{table}] empty", empty
        for key in keys:
            for bad in BAD_VALUES:
                m = copy.deepcopy(BASE)
                m[table][key] = bad
                yield f"{table}.{key} = {bad!r}", m
    for i in range(2):  # the entries of cells.place
        for key in ("position", "state"):
            for bad in BAD_VALUES:
                m = copy.deepcopy(BASE)
                m["cells"]["place"][i][key] = bad
                yield f"cells.place[{i}].{key} = {bad!r}", m


CASES = list(mutations())


@pytest.mark.slow
def test_no_mutated_scene_ends_in_a_traceback(tmp_path, capsys):
    """Every mutation: status 0 (the run is valid) or 2 with one line naming a key; never 1."""
    from pbem.cli import main

    bad, refused, ran = [], 0, 0
    for n, (label, raw) in enumerate(CASES):
        scene = tmp_path / f"s{n}.toml"
        scene.write_text(dump_toml(raw))
        try:
            status = main(["run", str(scene), "--out", str(tmp_path / f"o{n}")])
        except BaseException as e:  # noqa: BLE001 - anything escaping main is the failure
            bad.append(f"{label}: raised {type(e).__name__}: {e}")
            continue
        err = capsys.readouterr().err.strip().splitlines()
        if status == 2:
            refused += 1
            if len(err) != 1 or not err[0].startswith("pbem: error: "):
                bad.append(f"{label}: status 2 with stderr {err}")
        elif status == 0:
            ran += 1
        else:
            bad.append(f"{label}: status {status}: {err[-1] if err else ''}")
    print(f"{len(CASES)} mutated scenes: {refused} refused (status 2), {ran} ran (status 0)")
    assert not bad, "\n".join(bad[:40]) + (f"\n... and {len(bad) - 40} more" if len(bad) > 40 else "")
    assert refused > len(CASES) // 2


def test_the_fuzz_scene_runs_as_is(tmp_path):
    """The unmutated scene is valid (so a status 2 above is the mutation's)."""
    from pbem.cli import main

    (tmp_path / "s.toml").write_text(dump_toml(BASE))
    assert main(["run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o")]) == 0


def test_internal_error_is_one_line_status_1_and_keeps_output(tmp_path, capsys, monkeypatch):
    """A bug in pbem (here: an exception planted in the run) ends in one line naming the file that
    holds the traceback, status 1, and the existing output folder unchanged."""
    from pbem import commands
    from pbem.cli import main

    out = tmp_path / "o"
    out.mkdir()
    (out / "summary.json").write_text('{"kept": true}')

    def boom(*a, **k):
        raise ZeroDivisionError("planted")

    monkeypatch.setattr(commands, "run", boom)
    (tmp_path / "s.toml").write_text(dump_toml(BASE))
    assert main(["run", str(tmp_path / "s.toml"), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pbem: internal error") and "planted" in err[0], err
    path = err[0].split("the full traceback is in ")[1]
    text = open(path).read()
    assert "ZeroDivisionError: planted" in text and "Traceback" in text
    assert (out / "summary.json").read_text() == '{"kept": true}' and len(list(out.iterdir())) == 1

"""tools/fig3b_facts: Fig. 3b's qualitative facts of a run, from its series (issue 22)."""
import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "fig3b_facts"
SCENE = {"domain": {"box": [175.0, 50.0, 50.0]}, "cells": {"influx_rate": 4.0},
         "bodies": [{"center": [77.5, 12.5], "side": 15.0}]}  # last face 85: the outlet is 90a on


def write_run(path, t, l_st, n, breakoffs=None):
    with h5py.File(path, "w") as h:
        h.attrs["scene_key"] = json.dumps(SCENE)
        for k, v in (("t", t), ("streamer_length", l_st), ("n_adherent", n)):
            h.create_dataset(f"series/{k}", data=v)
        if breakoffs is not None:
            g = h.create_group("breakoffs")
            g.attrs["t_from"] = 0.0
            for k in ("t", "cells", "bonds", "x_min", "x_max"):
                g.create_dataset(k, data=np.array([b[k] for b in breakoffs], float))
    return path


def test_a_run_that_grows_reaches_the_outlet_and_dissociates_twice(tmp_path):
    """l_st grows linearly to 90a at t* 300 (monotone), falls to 20a at t* 500 and 800 and
    regrows; N grows at 2 per unit t*; break-offs of 30 and 50 cells after the reach."""
    t = np.arange(0.0, 1001.0)
    y = np.minimum(0.3 * t, 90.0)
    for tf in (500.0, 800.0):
        m = t >= tf
        y[m] = np.minimum(20.0 + 0.7 * (t[m] - tf), 90.0)
    n = 2.0 * t
    bo = [{"t": 100.0, "cells": 7, "bonds": 6, "x_min": 0, "x_max": 1},
          {"t": 500.0, "cells": 30, "bonds": 40, "x_min": 0, "x_max": 1},
          {"t": 800.0, "cells": 50, "bonds": 70, "x_min": 0, "x_max": 1}]
    p = write_run(tmp_path / "run.h5", t, y, n, bo)
    r = subprocess.run([sys.executable, str(SCRIPT), str(p), "--names", "synthetic"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    row = r.stdout.strip().splitlines()[-1]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == "synthetic" and cells[1] == "1000"
    assert cells[2] == "0.0 (monotone)"
    assert cells[3] == "270.0"  # the first row with l_st >= 0.9 x 90 = 81a: 0.3 t = 81
    assert cells[4].startswith("2: ") and cells[5].endswith("/ 1000")
    assert cells[6] == "2, 80, 50"
    assert cells[8] == "2.00 / 4"


def test_bad_input(tmp_path):
    r = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "missing.h5")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no file" in r.stderr and len(r.stderr.splitlines()) == 1

"""Stability of the multirate rk2 step on the scalar model, with and without the cluster gain.

Usage: .venv/bin/python benchmarks/multirate_scan.py

Model: dx/dt = -(a + b) x, a = the cell's own drag times its bond stiffness (the local part,
integrated exactly here: the sub-steps' limit), b = the other cells' flow (the explicit part:
frozen at the start for the predictor, linear between start and predictor for the corrector).
With the gain g the local part is g a and the explicit part b - (g - 1) a. Prints the largest
|amplification per step| over a dt in [1e-2, 1e3] for each ratio b/a (collective over own
mobility minus 1): stable (<= 1) up to b/a = 2g - 1, amplified as (b/a)^2 beyond it.
"""

from __future__ import annotations

import numpy as np


def amplification(A: float, B: float, dt: float = 1.0) -> float:
    """Return x(dt)/x(0) of the multirate step: local rate A exact, explicit rate B."""
    E = np.exp(-A * dt)
    phi1 = (1.0 - E) / A  # int_0^dt e^{-A (dt - s)} ds
    phi2 = (dt - phi1) / (A * dt)  # int_0^dt e^{-A (dt - s)} s / dt ds
    u0 = -B
    xp = E + phi1 * u0
    u1 = -B * xp
    return E + phi1 * u0 + phi2 * (u1 - u0)


def main() -> None:
    ratios = [-0.9, -0.5, 0.0, 1.0, 3.0, 5.0, 10.0, 19.0, 30.0]
    print("largest |amplification| over a dt in [1e-2, 1e3]; columns: b/a")
    print(f"{'gain':>6} " + " ".join(f"{r:>8g}" for r in ratios))
    for g in (1.0, 3.0, 10.0):
        worst = []
        for ba in ratios:
            adt = np.logspace(-2, 3, 400)
            worst.append(max(abs(amplification(g * x, (ba - (g - 1.0)) * x)) for x in adt))
        print(f"{g:6g} " + " ".join(f"{w:8.3g}" for w in worst))


if __name__ == "__main__":
    main()

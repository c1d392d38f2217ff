"""Smallest eigenvalue of the cells' pair mobility on random dense clusters, by pair form and taper.

Usage: .venv/bin/python benchmarks/rpy_taper.py

Clusters of n cells uniform in a ball of radius R (free space, a = 1, seed 3). Forms: the
paper's Stokeslet beyond 2a with RPY inside ("paper"), and RPY with its a^2 term tapered
(cubic) to 0 between t1 and t2 (dynamics.rpy_pair_correction uses RPY_TAPER); "full" keeps
it everywhere (untruncated RPY, positive definite for any configuration). In units of the
self-mobility 1/(6 pi a); negative means an unstable model.
"""

from __future__ import annotations

import math
import os
import platform
import time

import numpy as np


def smallest_eigenvalue(pts: np.ndarray, taper) -> float:
    n, ms = len(pts), 1.0 / (6.0 * math.pi)
    d = pts[:, None, :] - pts[None, :, :]
    r = np.linalg.norm(d, axis=2)
    np.fill_diagonal(r, 1.0)
    e = d / r[..., None]
    ee = e[..., :, None] * e[..., None, :]
    eye = np.eye(3)
    rpy_in = ms * ((1 - 9 * r / 32)[..., None, None] * eye + (3 * r / 32)[..., None, None] * ee)
    oseen = (1 / (8 * math.pi * r))[..., None, None] * (eye + ee)
    rpy_out = (1 / (8 * math.pi * r))[..., None, None] * (
        (1 + 2 / (3 * r * r))[..., None, None] * eye + (1 - 2 / (r * r))[..., None, None] * ee)
    if taper is None:
        w = np.zeros_like(r)
    else:
        x = np.clip((r - taper[0]) / (taper[1] - taper[0]), 0.0, 1.0)
        w = 1 - x * x * (3 - 2 * x)
    M = np.where((r < 2)[..., None, None], rpy_in, oseen + w[..., None, None] * (rpy_out - oseen))
    M[np.arange(n), np.arange(n)] = ms * eye
    return float(np.linalg.eigvalsh(M.transpose(0, 2, 1, 3).reshape(3 * n, 3 * n)).min() / ms)


def main() -> None:
    forms = {"paper": None, "4-6a": (4.0, 6.0), "8-12a": (8.0, 12.0), "full": (1e3, 1e3 + 1)}
    print(f"# rpy_taper.py  {time.strftime('%Y-%m-%d %H:%M')}  {platform.node()}  {os.cpu_count()} cores")
    print(f"{'n':>5} {'R':>4} {'per a^3':>8} " + " ".join(f"{k:>8}" for k in forms))
    rng = np.random.default_rng(3)
    for n, R in ((300, 5), (300, 6), (300, 7), (300, 8), (400, 8), (600, 10), (800, 12)):
        pts = rng.standard_normal((n, 3))
        pts *= (R * rng.random(n) ** (1 / 3) / np.linalg.norm(pts, axis=1))[:, None]
        vals = [smallest_eigenvalue(pts, t) for t in forms.values()]
        print(f"{n:5d} {R:4.0f} {n / (4 / 3 * math.pi * R ** 3):8.2f} " + " ".join(f"{v:8.3f}" for v in vals))


if __name__ == "__main__":
    main()

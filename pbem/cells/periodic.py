"""The cells' periodic images: one compiled minimum image, for kernels and for arrays.

Cells live in a box periodic in y and z; x is not wrapped for cells (they enter at x = 0 and
leave at x >= Lx). The flow (pointsums, RPY, blobs, bodies) is periodic in all three.
`wrap` is the one law; the array functions apply it elementwise, so numpy-side and kernel-side
separations are the same numbers.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def wrap(d, L):
    """Return the scalar d shifted by a multiple of L into [-L/2, L/2] (L <= 0: not periodic)."""
    # the test first spares the division for the (usual) separations within half a period
    if L > 0.0 and abs(d) > 0.5 * L:
        d -= L * np.rint(d / L)
    return d


@njit(cache=True, inline="always")
def separation_yz(x, i, j, Ly, Lz):
    """Return x[j] - x[i] as three scalars, minimum image in y and z when Ly, Lz > 0."""
    return x[j, 0] - x[i, 0], wrap(x[j, 1] - x[i, 1], Ly), wrap(x[j, 2] - x[i, 2], Lz)


@njit(cache=True)
def _wrap_rows(d, L0, L1, L2):
    out = np.empty_like(d)
    for k in range(d.shape[0]):
        out[k, 0] = wrap(d[k, 0], L0)
        out[k, 1] = wrap(d[k, 1], L1)
        out[k, 2] = wrap(d[k, 2], L2)
    return out


def minimum_image(d: np.ndarray, box) -> np.ndarray:
    """Return separations d (k, 3) at their minimum image in box (3,) (None or 0: not periodic)."""
    d = np.ascontiguousarray(np.asarray(d, float).reshape(-1, 3))
    if box is None:
        return d.copy()
    L = [float(v) if v else 0.0 for v in box]
    return _wrap_rows(d, L[0], L[1], L[2])


def separation(xi: np.ndarray, xj: np.ndarray, box) -> np.ndarray:
    """Return xj - xi (k, 3), minimum image in y and z when box is given (x is not wrapped)."""
    d = np.asarray(xj, float) - np.asarray(xi, float)
    return minimum_image(d, None if box is None else (0.0, box[1], box[2]))

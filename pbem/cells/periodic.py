"""The cells' periodic images: the compiled minimum image of the kernels, and the y-z separation.

Cells live in a box periodic in y and z; x is not wrapped for cells (they enter at x = 0 and
leave at x >= Lx). The flow (pointsums, RPY, blobs, bodies) is periodic in all three.
`wrap` is the kernels' scalar minimum image, bem.greens.minimum_image its numpy twin (the
same arithmetic: the same numbers); `separation_yz` / `separation` the cells' y-z separation,
scalar and arrays.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from pbem.bem.greens import minimum_image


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


def separation(xi: np.ndarray, xj: np.ndarray, box) -> np.ndarray:
    """Return xj - xi (k, 3), minimum image in y and z when box is given (x is not wrapped)."""
    d = np.asarray(xj, float) - np.asarray(xi, float)
    return minimum_image(d, None if box is None else (0.0, box[1], box[2]))

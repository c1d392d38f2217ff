"""Every accuracy knob of the solver in one place (mesh size and Ewald tolerance live in the scene)."""

from __future__ import annotations

from dataclasses import dataclass

# the Ewald tolerance (units of greens.g_scale) when the scene gives none: the default of
# ewald.tol, and of the cells' point sums in the paper's fixed-truncation mode
EWALD_TOL = 1e-6
# the window that carries the spectral Ewald point sums' mesh part (bem.ewald.WINDOWS): "es"
# (exponential of semicircle) needs ~2/3 of the Gaussian's support on the same grid, so the
# spreading and the gathers cost ~1/3 (docs/performance.md, "The ES window")
EWALD_WINDOWS = ("es", "gaussian")
EWALD_WINDOW = "es"


@dataclass(frozen=True)
class QuadratureParams:
    """Quadrature orders for the boundary integrals and where each applies.

    A triangle is 'near' a target point x when dist(x, centroid) < near_ratio * diameter,
    'mid' when < mid_ratio * diameter, else 'far'. The triangle that has x as a vertex
    is integrated with a Duffy rule of singular_order x singular_order Gauss points.
    """

    singular_order: int = 6     # Gauss-Legendre points per direction of the Duffy square
    near_ratio: float = 1.5     # near elements: subdivided rule
    near_levels: int = 2        # near elements are split 4**near_levels times
    near_degree: int = 5        # triangle rule degree on each sub-triangle
    mid_ratio: float = 4.0
    mid_degree: int = 5         # degree of the rule on mid elements
    far_degree: int = 2         # degree of the rule on far elements
    # periodic remainder R = J^E - S: "quadrature" evaluates it at every quadrature point
    # (converges to the Ewald tolerance); "nodes" evaluates R only at node pairs and applies
    # the P1 mass matrix: ~2.3x cheaper, but its O(h^2 R'') error is amplified where the
    # bodies carry large forces (the paper's pillars: 4% drag error at mesh.size 1.95,
    # docs/accuracy.md), so it is for quick looks only; "edges" is "quadrature" with R on far
    # elements by the degree-2 edge-midpoint rule, one evaluation per unique mesh edge (about
    # half the look-ups; on smooth tractions at the Ewald tolerance like "quadrature")
    remainder: str = "edges"  # measured: 0.7x the assembly time of "quadrature", same drag to 3e-5
    # tolerance of the spectral Ewald sum that carries the wall's far field to moving cells
    # (pbem.bem.wallflow): measured error 1.2-2e-5 of max|u| against kernels.velocity at 1e-5,
    # 50-100x below the BEM discretisation error; 1e-4 is 20-30 % faster at 1.0-1.6e-4
    wall_sum_tol: float = 1e-5
    # tolerance of the same sum for the walls' response to the cells (the correction traction
    # f_c of each stage; the base traction's flow keeps wall_sum_tol): measured error 5e-5 of
    # max|u| at 1e-3, 0.66x the wall-flow time of 1e-5 (docs/performance.md)
    response_sum_tol: float = 1e-3
    # tolerance of the cells' own point sums (their Stokeslets at the other cells and at the
    # wall nodes, eq. 2.12); None: ewald.tol. Measured on the t* = 1600 state of the paper
    # run (benchmarks/cell_sum_tol.py, docs/accuracy.md)
    cell_sum_tol: float | None = None
    # elements within wall_local_ratio diameters of a moving cell get the wall flow's local
    # correction (the near-singular or mid rule); beyond, the far rule of the point sum. The
    # operator keeps mid_ratio. Measured on the paper mesh against kernels.velocity: 4.1e-5
    # of max|u| at 3.0 against 1.1e-5 at mid_ratio = 4.0, for half the local time
    # (benchmarks/results/wallflow.txt); must be >= near_ratio
    wall_local_ratio: float = 3.0
    # cells' coupling with the walls (pbem.cells.blobs): a force-carrying cell's Stokeslet at the
    # wall nodes, and the velocity it takes from the walls' response, are spread over a blob
    # of radius cell_blob * mesh.size (exact point coupling beyond 2 * that from the walls).
    # 0 is the paper's point coupling, whose mobility is indefinite for cells touching a
    # wall (docs/journal.md, "Dense clusters")
    cell_blob: float = 0.5
    # a moving cell's near-wall local correction, and its blob correction, are taken at the
    # centre of the cube of side cell_reuse (cell radii) that holds it, and kept while the
    # cell stays in that cube (bem.wallflow.CubeRows): bonded cells in a streamer barely
    # move between steps. 0 =
    # evaluated at the cell every stage. Measured error and saving: docs/accuracy.md
    cell_reuse: float = 0.0
    # the window of every spectral Ewald point sum (cells, wall far field, response):
    # "es" or "gaussian" (the only window before 2026-12-25; docs/accuracy.md)
    ewald_window: str = EWALD_WINDOW

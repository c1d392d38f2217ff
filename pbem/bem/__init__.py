"""The boundary element method: wall mesh, quadrature, Green's functions, Ewald sums, the PETSc operator, the wall flow."""

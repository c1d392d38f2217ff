"""pbem: periodic Stokes boundary elements and bacterial streamers.

Units throughout: lengths in cell radii a, velocities in U, viscosity mu = 1, so forces
are in mu*a*U and tractions in mu*U/a.
"""

__version__ = "0.1.0"

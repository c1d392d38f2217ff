"""The cells: bond law and state arrays, bodies' walls, the coupled flow, the time step and the between-step events."""

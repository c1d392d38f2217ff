"""Runs: the step loop with output, checkpoints and restart; convergence studies."""

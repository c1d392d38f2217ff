"""Solve a synthetic wall-operator system under MPI and save the result (run by test_operator).

Usage: mpiexec -n 2 python tests/mpi_operator_check.py OUT.npz [N_NODES] [PETSc options]

Also the home of the synthetic operator the serial tests use, so both sides build the
same matrix. Rank 0 writes OUT.npz with the solutions, the Mat type and the rank count.
"""

from __future__ import annotations

import sys

import numpy as np


def synthetic_nodes(n_nodes: int, seed: int = 0) -> np.ndarray:
    """Return (N, 3) node coordinates in a 4 x 4 x 4 box (lengths in a)."""
    return np.random.default_rng(seed).uniform(0.0, 4.0, size=(n_nodes, 3))


def synthetic_fill_rows(x: np.ndarray):
    """Return fill_rows(i0, i1, out) for a smooth, nonsymmetric 3x3-block kernel on nodes x (N, 3).

    Block (i, j) is s_ij (I/rho + r r^T/rho^3) / N with r = x_i - x_j, rho = sqrt(1 + |r|^2)
    (a regularised Stokeslet) and s_ij = 1 + 0.3 tanh(x_i0 - x_j1) (breaks symmetry), plus
    d_i I on the diagonal with d_i spread over two decades, so cond is ~1e2-1e3.
    """
    n = len(x)
    d = 10.0 ** (-2.0 * (np.arange(n) % 7) / 6.0)

    def fill_rows(i0: int, i1: int, out: np.ndarray) -> None:
        r = x[i0:i1, None, :] - x[None, :, :]
        rho2 = 1.0 + np.einsum("ijk,ijk->ij", r, r)
        inv = 1.0 / np.sqrt(rho2)
        s = (1.0 + 0.3 * np.tanh(x[i0:i1, None, 0] - x[None, :, 1])) / n
        blk = (np.eye(3) * (inv * s)[..., None, None]
               + r[..., :, None] * r[..., None, :] * (inv**3 * s)[..., None, None])
        m = i1 - i0
        blk[np.arange(m), np.arange(i0, i1)] += d[i0:i1, None, None] * np.eye(3)
        out[...] = blk.transpose(0, 2, 1, 3).reshape(3 * m, 3 * n)

    return fill_rows


def dense(n_nodes: int, fill_rows) -> np.ndarray:
    """Return the full (3N, 3N) matrix fill_rows describes (for checks with numpy)."""
    a = np.empty((3 * n_nodes, 3 * n_nodes))
    fill_rows(0, n_nodes, a)
    return a


def synthetic_constraint(n_nodes: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Return one (u, w) pair, (3N,) each, for the augmentation term u w^T."""
    rng = np.random.default_rng(seed)
    return rng.standard_normal(3 * n_nodes) * 0.1, rng.uniform(0.5, 1.0, 3 * n_nodes) / n_nodes


def synthetic_rhs(n_nodes: int, k: int) -> np.ndarray:
    """Return the k-th test right-hand side, (3N,)."""
    return np.cos(np.arange(3 * n_nodes) * (0.37 + k)) + k


def main(argv: list[str]) -> int:
    from pbem.bem.petsc import WallOperator, init_petsc

    rest = init_petsc(argv)
    out_path = rest[0]
    n_nodes = int(rest[1]) if len(rest) > 1 else 160
    from petsc4py import PETSc

    x = synthetic_nodes(n_nodes)
    op = WallOperator(n_nodes, synthetic_fill_rows(x), [synthetic_constraint(n_nodes)])
    try:
        op.assemble()
        mat_type = op.mat_type
        op.factor()
        sols = np.array([op.solve(synthetic_rhs(n_nodes, k)) for k in range(3)])
        cond = op.condition_estimate()
        if PETSc.COMM_WORLD.getRank() == 0:
            np.savez(out_path, sols=sols, mat_type=mat_type, ranks=op.ranks, cond=cond,
                     factorizations=op.factorizations, ksp_type=op.ksp.getType())
    finally:
        op.destroy()  # petsc4py 3.18 hangs at exit under MPI if objects outlive finalize
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

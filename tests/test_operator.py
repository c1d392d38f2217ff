"""WallOperator: dense LU through PETSc, null-space augmentation, options, errors, MPI."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from mpi_operator_check import (dense, synthetic_constraint, synthetic_fill_rows,  # noqa: E402
                                synthetic_nodes, synthetic_rhs)

import pbem.bem.petsc as opmod  # noqa: E402
from pbem.bem.petsc import SolverError, WallOperator, init_petsc, split_petsc_args  # noqa: E402

N = 150  # nodes: a 450 x 450 system


@pytest.fixture(scope="module")
def system():
    """Return (fill_rows, A (3N,3N), u, w, B = A + u w^T) for the synthetic operator."""
    fill = synthetic_fill_rows(synthetic_nodes(N))
    a = dense(N, fill)
    u, w = synthetic_constraint(N)
    return fill, a, u, w, a + np.outer(u, w)


@pytest.fixture
def options():
    """Yield PETSc's global options database; delete what the test set afterwards."""
    PETSc = opmod.petsc_module()  # pbem's import path: sets the OpenBLAS kernel first
    db = PETSc.Options()
    before = set(db.getAll())
    yield db
    for key in set(db.getAll()) - before:
        db.delValue(key)


def rel(x, y):
    return np.linalg.norm(x - y) / np.linalg.norm(y)


def subprocess_env():
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OPENBLAS_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), env.get("PYTHONPATH", "")])
    return env


# ------------------------------------------------------------------ argument splitting

def test_split_petsc_args():
    opts, rest = split_petsc_args(
        ["solve", "-ksp_type", "gmres", "--out", "d", "-log_view", "scene.toml",
         "-ksp_rtol", "1e-9", "-mat_shift", "-2.5", "-ksp_monitor", ":mon.txt",
         "-pc_factor_in_place", "0", "-info", "--", "-x"])
    assert opts == [("ksp_type", "gmres"), ("log_view", None), ("ksp_rtol", "1e-9"),
                    ("mat_shift", "-2.5"), ("ksp_monitor", ":mon.txt"),
                    ("pc_factor_in_place", "0"), ("info", None)]
    assert rest == ["solve", "--out", "d", "scene.toml", "-x"]


def test_init_petsc_twice_is_harmless(options):
    rest = init_petsc(["scene.toml", "-pbemtest_opt", "3"])
    assert rest == ["scene.toml"]
    assert init_petsc(["-pbemtest_opt", "4", "--out", "x"]) == ["--out", "x"]
    assert options.getInt("pbemtest_opt") == 4


def test_openblas_kernel_choice(monkeypatch):
    monkeypatch.setenv("OPENBLAS_CORETYPE", "Haswell")
    monkeypatch.setenv("OMPI_COMM_WORLD_LOCAL_SIZE", "2")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    opmod._tune_openblas()
    assert os.environ["OPENBLAS_CORETYPE"] == "Haswell"  # the user's choice wins
    assert os.environ["OPENBLAS_NUM_THREADS"] == str(max(1, os.cpu_count() // 2))
    monkeypatch.delenv("OPENBLAS_CORETYPE")
    opmod._tune_openblas()
    flags = open("/proc/cpuinfo").read()
    if " avx512f" in flags and " avx512vl" in flags:
        assert os.environ["OPENBLAS_CORETYPE"] == "SkylakeX"


# ------------------------------------------------------------------ direct solves

def test_solve_matches_numpy(system):
    fill, a, u, w, b_mat = system
    with WallOperator(N, fill, [(u, w)]) as op:
        assert op.n == 3 * N and op.ranks == 1
        op.assemble()
        assert op.mat_type == "seqdense"
        op.factor()
        assert (op.ksp.getType(), op.ksp.getPC().getType()) == ("preonly", "lu")
        rhs = synthetic_rhs(N, 0)
        assert rel(op.solve(rhs), np.linalg.solve(b_mat, rhs)) < 1e-10


def test_repeated_solves_reuse_the_factors(system):
    fill, a, *_ = system
    with WallOperator(N, fill) as op:
        op.factor()  # assembles on demand
        t_factor = op.timings["factor_s"]
        for k in range(4):
            rhs = synthetic_rhs(N, k)
            assert rel(op.solve(rhs), np.linalg.solve(a, rhs)) < 1e-10
        assert op.factorizations == 1
        assert op.timings["factor_s"] == t_factor  # solves add nothing to factor time
        assert op.timings["solve_s"] > 0 and op.timings["assemble_s"] > 0


def test_log_view_counts_one_factorisation(tmp_path):
    """-log_view through init_petsc (first initialisation) shows 1 MatLUFactor, 3 MatSolve."""
    log = tmp_path / "log.txt"
    script = (
        "import sys; sys.path.insert(0, %r)\n"
        "from pbem.bem.petsc import init_petsc, WallOperator\n"
        "rest = init_petsc(['-log_view', ':%s', 'keep'])\n"
        "assert rest == ['keep'], rest\n"
        "from mpi_operator_check import *\n"
        "op = WallOperator(60, synthetic_fill_rows(synthetic_nodes(60)))\n"
        "op.factor()\n"
        "[op.solve(synthetic_rhs(60, k)) for k in range(3)]\n"
        "op.destroy()\n" % (str(HERE), log))
    subprocess.run([sys.executable, "-c", script], check=True, timeout=120, env=subprocess_env())
    counts = {}
    for line in log.read_text().splitlines():
        parts = line.split()
        if len(parts) > 1 and parts[0] in ("MatLUFactor", "MatSolve", "MatLUFactorNum"):
            counts[parts[0]] = int(parts[1])
    assert counts.get("MatLUFactor") == 1 and counts.get("MatSolve") == 3, counts


def test_chunks_cover_each_node_once(system, monkeypatch):
    fill, a, *_ = system
    calls = []

    def counting(i0, i1, out):
        calls.append((i0, i1))
        fill(i0, i1, out)

    monkeypatch.setattr(opmod, "CHUNK_BYTES", 7 * 3 * 3 * N * 8)  # 7 nodes per chunk
    with WallOperator(N, counting, keep_operator=True) as op:
        op.assemble()
        assert op.mat.getDenseArray().flags.f_contiguous
        np.testing.assert_array_equal(op.mat.getDenseArray(), a)
    covered = np.concatenate([np.arange(i0, i1) for i0, i1 in calls])
    np.testing.assert_array_equal(covered, np.arange(N))
    assert max(i1 - i0 for i0, i1 in calls) == 7


def test_scalapack_on_one_rank(system, options):
    fill, a, u, w, b_mat = system
    options["sc_mat_type"] = "scalapack"
    with WallOperator(N, fill, [(u, w)], prefix="sc_") as op:
        op.factor()
        assert op.mat_type == "scalapack"
        assert op.ksp.getPC().getFactorSolverType() == "scalapack"
        rhs = synthetic_rhs(N, 1)
        assert rel(op.solve(rhs), np.linalg.solve(b_mat, rhs)) < 1e-10
        est = op.condition_estimate()  # forward-solve fallback: transposes are broken there
        assert np.linalg.cond(b_mat, 1) / 3 <= est <= np.linalg.cond(b_mat, 1) * 1.000001


def test_mult_and_keep_operator(system):
    fill, a, u, w, b_mat = system
    v = synthetic_rhs(N, 2)
    with WallOperator(N, fill, [(u, w)]) as op:
        np.testing.assert_allclose(op.mult(v), b_mat @ v, rtol=1e-12, atol=1e-12)
        op.factor()
        with pytest.raises(SolverError, match="in place"):
            op.mult(v)
    with WallOperator(N, fill, [(u, w)], keep_operator=True) as op:
        op.factor()
        np.testing.assert_allclose(op.mult(v), b_mat @ v, rtol=1e-12, atol=1e-12)
        assert rel(op.solve(v), np.linalg.solve(b_mat, v)) < 1e-10


# ------------------------------------------------------------------ null space


def normal_constraints(normals: np.ndarray, weights: np.ndarray, body: np.ndarray,
                       scale: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Return [(u_c, w_c)] per body c from raw nodal arrays (bem.solver.null_space_constraints: from a mesh).

    u_c = scale * normals on c, w_c^T f = sum a_i n_i.f_i.

    normals (N, 3) unit nodal normals, weights (N,) nodal areas (a^2), body (N,) int body
    index per node, scale ~ mean |A_ii| (see `pbem.bem.petsc.mean_diagonal`). Both vectors are (3N,)
    and vanish off body c; w_c^T f approximates the integral of f.n over body c.
    """
    normals = np.asarray(normals, dtype=float)
    weights = np.asarray(weights, dtype=float)
    body = np.asarray(body)
    out = []
    for c in np.unique(body):
        on = (body == c)[:, None]
        u = np.where(on, normals * scale, 0.0).ravel()
        w = np.where(on, normals * weights[:, None], 0.0).ravel()
        out.append((u, w))
    return out

def test_null_space_augmentation():
    """A with left and right null vectors n_1, n_2 (two bodies); compatible b; B x = b."""
    fill = synthetic_fill_rows(synthetic_nodes(N, seed=3))
    m = dense(N, fill)
    rng = np.random.default_rng(5)
    normals = rng.standard_normal((N, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    body = (np.arange(N) >= N // 3).astype(int)
    areas = rng.uniform(0.5, 1.5, N)
    # projector removing both normal fields (disjoint supports, so they are orthogonal)
    p = np.eye(3 * N)
    for c in (0, 1):
        nc = np.where((body == c)[:, None], normals, 0.0).ravel()
        p -= np.outer(nc, nc) / (nc @ nc)
    a = p @ m @ p
    assert np.linalg.matrix_rank(a) == 3 * N - 2
    scale = np.mean(np.abs(np.diag(a)))
    cons = normal_constraints(normals, areas, body, scale)
    assert len(cons) == 2
    b = a @ rng.standard_normal(3 * N)  # in the range of A: zero flux through each body
    with WallOperator(N, lambda i0, i1, out: out.__setitem__(..., a[3 * i0:3 * i1]), cons) as op:
        op.factor()
        x = op.solve(b)
        cond = op.condition_estimate()
    assert np.linalg.norm(a @ x - b) < 1e-10 * np.linalg.norm(b)
    for _, w in cons:
        assert abs(w @ x) < 1e-10 * np.linalg.norm(x)  # the gauge: zero mean normal traction
    assert cond < 1e3 * np.linalg.cond(m, 1)


# ------------------------------------------------------------------ options

def test_options_reach_the_prefixed_solver(system, options):
    fill, a, *_ = system
    options["wall_ksp_type"] = "gmres"
    options["wall_pc_type"] = "none"
    options["wall_ksp_rtol"] = "1e-12"
    options["wall_ksp_gmres_restart"] = "200"
    rhs = synthetic_rhs(N, 0)
    with WallOperator(N, fill, prefix="wall_") as op, WallOperator(N, fill) as plain:
        x = op.solve(rhs)
        assert (op.ksp.getType(), op.ksp.getPC().getType()) == ("gmres", "none")
        assert op.ksp.getIterationNumber() > 0 and op.factorizations == 0
        assert rel(x, np.linalg.solve(a, rhs)) < 1e-9
        np.testing.assert_allclose(op.mult(rhs), a @ rhs, rtol=1e-12)  # not factored
        plain.factor()  # no prefix: untouched by -wall_* options
        assert plain.ksp.getType() == "preonly"


def test_options_without_prefix(system, options):
    fill, a, *_ = system
    options["ksp_type"] = "gmres"
    options["pc_type"] = "none"
    options["ksp_rtol"] = "1e-12"
    options["ksp_gmres_restart"] = "200"
    rhs = synthetic_rhs(N, 1)
    with WallOperator(N, fill) as op:
        x = op.solve(rhs)
        assert op.ksp.getType() == "gmres" and op.ksp.getIterationNumber() > 0
        assert rel(x, np.linalg.solve(a, rhs)) < 1e-9


def test_out_of_place_option(system, options):
    fill, a, *_ = system
    options["oop_pc_factor_in_place"] = "0"
    with WallOperator(N, fill, prefix="oop_") as op:
        op.factor()
        v = synthetic_rhs(N, 3)
        np.testing.assert_allclose(op.mult(v), a @ v, rtol=1e-12)
        assert rel(op.solve(v), np.linalg.solve(a, v)) < 1e-10
        assert op.factorizations == 1


# ------------------------------------------------------------------ conditioning

def test_condition_estimate(system):
    fill, a, u, w, b_mat = system
    with WallOperator(N, fill, [(u, w)]) as op:
        op.factor()
        t0 = op.timings["solve_s"]
        est = op.condition_estimate()
        exact = np.linalg.cond(b_mat, 1)
        assert exact / 3 <= est <= exact * 1.000001  # a lower bound, normally within 3
        assert np.isclose(op.norm1, np.abs(b_mat).sum(axis=0).max())
        assert op.factorizations == 1 and op.timings["solve_s"] > t0


# ------------------------------------------------------------------ errors and lifetime

def test_singular_matrix_raises_one_line_error(system):
    fill, *_ = system

    def singular(i0, i1, out):
        fill(i0, i1, out)
        out[:, 5] = 0.0  # a zero column: exact zero pivot

    with WallOperator(N, singular) as op:
        with pytest.raises(SolverError) as info:
            op.factor()
    msg = str(info.value)
    assert "\n" not in msg and "pivot" in msg.lower(), msg


def test_nonconvergence_raises(system, options):
    fill, *_ = system
    options["nc_ksp_type"] = "gmres"
    options["nc_pc_type"] = "none"
    options["nc_ksp_max_it"] = "2"
    options["nc_ksp_rtol"] = "1e-14"
    with WallOperator(N, fill, prefix="nc_") as op:
        with pytest.raises(SolverError, match="did not converge") as info:
            op.solve(synthetic_rhs(N, 0))
    assert "\n" not in str(info.value)


def test_bad_mat_type_raises(system, options):
    fill, *_ = system
    options["bad_mat_type"] = "nosuchtype"
    with WallOperator(N, fill, prefix="bad_") as op:
        with pytest.raises(SolverError, match="nosuchtype"):
            op.assemble()


def test_destroy_twice_is_harmless(system):
    fill, *_ = system
    op = WallOperator(N, fill)
    op.solve(synthetic_rhs(N, 0))
    op.destroy()
    op.destroy()
    assert op.mat is None and op.ksp is None
    with WallOperator(N, fill) as op2:
        pass
    op2.destroy()


def test_rhs_shape_checked(system):
    fill, *_ = system
    with WallOperator(N, fill) as op:
        with pytest.raises(ValueError):
            op.solve(np.ones(7))


# ------------------------------------------------------------------ MPI

@pytest.mark.mpi
def test_two_ranks_match_serial(tmp_path, system):
    mpiexec = shutil.which("mpiexec")
    if mpiexec is None:
        pytest.skip("mpiexec not found (apt-get install openmpi-bin)")
    n_nodes = 160
    out = tmp_path / "mpi.npz"
    cmd = [mpiexec, "--oversubscribe", "-n", "2", sys.executable,
           str(HERE / "mpi_operator_check.py"), str(out), str(n_nodes)]
    try:
        proc = subprocess.run(cmd, env=subprocess_env(), timeout=180,
                              capture_output=True, text=True)
    except subprocess.TimeoutExpired:
        pytest.fail("mpiexec -n 2 mpi_operator_check.py did not exit within 180 s (hang?)")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    res = np.load(out)
    assert int(res["ranks"]) == 2 and str(res["mat_type"]) == "scalapack"
    assert int(res["factorizations"]) == 1 and str(res["ksp_type"]) == "preonly"
    fill = synthetic_fill_rows(synthetic_nodes(n_nodes))
    with WallOperator(n_nodes, fill, [synthetic_constraint(n_nodes)]) as op:
        serial = np.array([op.solve(synthetic_rhs(n_nodes, k)) for k in range(3)])
    for k in range(3):
        assert rel(res["sols"][k], serial[k]) < 1e-8
    assert float(res["cond"]) > 1.0

"""The dense wall operator as a PETSc Mat, its LU factors, solves and a condition estimate.

petsc4py is imported lazily (inside functions) so that `init_petsc` can hand the command
line to PETSc before PETSc initialises itself with no options.

Layout. The 3N x 3N operator has row/column index 3*i + a for node i, component a. Rows are
split across MPI ranks by whole nodes (3 rows each, never split), columns are global.

Defaults (all overridable from the PETSc options database, with this object's prefix):

* 1 rank: MATSEQDENSE, KSPPREONLY + PCLU with PETSc's own dense LU (LAPACK getrf from the
  BLAS/LAPACK PETSc links, Debian's OpenBLAS), factored in place.
* >1 ranks: MATSCALAPACK filled with MatSetValues in row chunks (flush assemblies keep the
  stash small), PCLU with solver type 'scalapack' (pdgetrf), factored in place.
  Measured at n = 6000 on 2 ranks: peak 1.1-1.5x of the local operator share
  (depending on the chunk), versus 3.5x for assembling MPIDENSE and converting with
  MatConvert. (petsc4py 3.18's Mat.createDense segfaulted on 2 ranks here; Mat.create +
  setType('dense') works.)

Memory. The native in-place path factors the matrix with MatLUFactor itself *before*
handing it to PCLU: PETSc 3.18's PCLU calls MatGetFactor even for in-place factorisations,
which for MATSCALAPACK allocates a second full matrix (measured: +1x of the operator in
setFromOptions and +1x in setUp). Factoring first and configuring the KSP before
attaching the operator leaves one copy of the operator, so peak memory is the operator
plus one row chunk. The price: after `factor()` the unfactored operator is gone, so
`mult()` is unavailable unless `keep_operator=True` (or `-pc_factor_in_place 0`), which
costs a second copy.
"""

from __future__ import annotations

import os
import re
import sys
import time
from typing import Callable, Sequence

import numpy as np

# Bytes of operator rows handed to fill_rows per call: large enough that per-call overhead
# and a numba prange over rows stay efficient, small next to a 2.7 GB operator.
CHUNK_BYTES = 32 << 20

FillRows = Callable[[int, int, np.ndarray], None]


from pbem.errors import SolverError  # noqa: E402  (one line, exit status 1 at the CLI)


# --------------------------------------------------------------------------- options

# PETSc options that are flags (their value is optional); after one of these the next
# token is taken as its value only if it looks like a flag value or a viewer spec, so
# `pbem solve -log_view scene.toml` keeps scene.toml as a pbem argument.
_FLAG_NAMES = {"help", "version", "info", "options_left", "log_view", "log_summary",
               "log_trace", "log_all", "memory_view", "malloc_debug", "malloc_dump",
               "malloc_view", "pc_factor_in_place", "on_error_abort"}
_FLAG_SUFFIXES = ("_view", "_monitor", "_monitor_short", "_monitor_true_residual",
                  "_converged_reason")
_FLAG_VALUES = {"true", "false", "yes", "no", "on", "off", "0", "1"}
_VIEWER_WORDS = ("ascii", "binary", "draw", "hdf5", "vtk", "socket", "stdout", "stderr")
_NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def _is_petsc_option(tok: str) -> bool:
    """Return whether tok starts a PETSc option: one dash then a letter (not --x, not -1)."""
    return len(tok) > 1 and tok[0] == "-" and (tok[1].isalpha() or tok[1] == "_")


def _is_flag(name: str) -> bool:
    return name in _FLAG_NAMES or name.endswith(_FLAG_SUFFIXES)


def _looks_like_flag_value(tok: str) -> bool:
    low = tok.lower()
    return (low in _FLAG_VALUES or tok.startswith(":")
            or any(low == w or low.startswith(w + ":") for w in _VIEWER_WORDS))


def split_petsc_args(argv: Sequence[str]) -> tuple[list[tuple[str, str | None]], list[str]]:
    """Split argv into ([(petsc option name without dash, value or None)], other arguments).

    PETSc options are single-dash tokens (`-ksp_type gmres`, `-log_view`); pbem's own
    options are double-dash (`--out dir`) or positional. A PETSc option takes the next
    token as its value unless that token is another option; flag options (`-log_view`,
    `-ksp_monitor`, `-*_view`, ...) take it only if it is a flag value (true/false/0/1) or
    a viewer spec (`:file.txt`, `ascii:...`). Negative numbers are values, not options.
    """
    opts: list[tuple[str, str | None]] = []
    rest: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        if tok == "--":  # everything after a bare -- belongs to pbem
            rest.extend(argv[i + 1:])
            break
        if not _is_petsc_option(tok):
            rest.append(tok)
            i += 1
            continue
        name = tok[1:]
        nxt = argv[i + 1] if i + 1 < len(argv) else None
        takes = (nxt is not None and nxt != "--"
                 and (not nxt.startswith("-") or _NUMBER.match(nxt) is not None))
        if takes and _is_flag(name):
            takes = _looks_like_flag_value(nxt)
        opts.append((name, nxt if takes else None))
        i += 2 if takes else 1
    return opts, rest


def _tune_openblas() -> None:
    """Set OpenBLAS environment defaults before PETSc loads Debian's libopenblas.

    Debian 12's OpenBLAS 0.3.21 does not recognise recent Xeons (this machine: Emerald
    Rapids, family 6 model 207) and falls back to its Prescott SSE3 kernels: dense LU ran
    at 8 GF/s instead of 31 GF/s (scipy's bundled OpenBLAS 0.3.30 picks SkylakeX). Pick
    the kernel from the CPU flags unless OPENBLAS_CORETYPE is already set. Under mpiexec,
    one BLAS thread per rank unless OPENBLAS_NUM_THREADS is set (ranks already fill the
    cores; more threads only contend). Only effective before the first PETSc import.
    """
    if "OPENBLAS_CORETYPE" not in os.environ:
        try:
            with open("/proc/cpuinfo") as fh:
                flags = next((ln.split(":", 1)[1].split() for ln in fh if ln.startswith("flags")), [])
        except OSError:
            flags = []
        if {"avx512f", "avx512vl", "avx512bw", "avx512dq", "avx512cd"} <= set(flags):
            os.environ["OPENBLAS_CORETYPE"] = "SkylakeX"
        elif {"avx2", "fma"} <= set(flags):
            os.environ["OPENBLAS_CORETYPE"] = "Haswell"
    ranks_here = os.environ.get("OMPI_COMM_WORLD_LOCAL_SIZE") or os.environ.get("MPI_LOCALNRANKS")
    if ranks_here and int(ranks_here) > 1 and "OPENBLAS_NUM_THREADS" not in os.environ:
        os.environ["OPENBLAS_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // int(ranks_here)))


def init_petsc(argv: Sequence[str]) -> list[str]:
    """Initialise PETSc with the PETSc options in argv (no program name); return the rest.

    The first call initialises petsc4py with those options, so everything PETSc reads at
    PetscInitialize works (-log_view prints at PETSc finalize, i.e. at interpreter exit;
    -info, -malloc_debug, ...). A later call, or a call after something already imported
    petsc4py.PETSc, inserts the options into the global options database instead and
    starts logging if -log_view is among them; it never re-initialises.
    """
    _tune_openblas()
    import petsc4py

    opts, rest = split_petsc_args(list(argv))
    already = "petsc4py.PETSc" in sys.modules and sys.modules["petsc4py.PETSc"].Sys.isInitialized()
    if not already:
        flat = [sys.argv[0] if sys.argv and sys.argv[0] else "pbem"]
        for name, value in opts:
            flat.append("-" + name)
            if value is not None:
                flat.append(value)
        petsc4py.init(flat)
        return rest
    from petsc4py import PETSc

    db = PETSc.Options()
    for name, value in opts:
        db.setValue(name, "" if value is None else value)
    if any(name in ("log_view", "log_summary") for name, _ in opts) and not PETSc.Log.isActive():
        PETSc.Log.begin()
    return rest


def petsc_module():
    """Return the petsc4py.PETSc module (initialising PETSc without options if needed)."""
    if "petsc4py.PETSc" not in sys.modules:
        _tune_openblas()
    from petsc4py import PETSc

    return PETSc


# --------------------------------------------------------------------------- errors

_PETSC_ERRORS = {55: "out of memory", 56: "operation not supported", 60: "nonconforming sizes",
                 62: "invalid argument", 63: "argument out of range", 71: "zero pivot in LU",
                 73: "object in wrong state", 75: "inconsistent arguments",
                 76: "error in external library", 77: "PETSc or external library error",
                 86: "unknown type", 92: "no such factorisation for this matrix type"}


def _one_line(err: Exception) -> str:
    """Return a one-line description of a petsc4py.PETSc.Error (code name + PETSc's text)."""
    code = getattr(err, "ierr", None)
    if code is None and err.args and isinstance(err.args[0], int):
        code = err.args[0]
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    # petsc4py puts the PETSc traceback in the message; its last lines are the reason.
    detail = [re.sub(r"^\[\d+\]\s*", "", ln) for ln in lines[1:] if "()" not in ln]
    name = _PETSC_ERRORS.get(code, f"PETSc error {code}")
    return f"{name}: {detail[-1]}" if detail else name


# --------------------------------------------------------------------------- constraints

def any_rank(flag: bool, comm=None) -> bool:
    """Return True on every rank if flag is True on any rank (collective; no MPI call on one rank)."""
    PETSc = petsc_module()
    comm = PETSc.COMM_WORLD if comm is None else comm
    if comm.getSize() == 1:
        return bool(flag)
    # petsc4py has no allreduce without mpi4py: a one-entry-per-rank Vec's max norm is one
    v = PETSc.Vec().createMPI((1, None), comm=comm)
    try:
        v.getArray()[0] = 1.0 if flag else 0.0
        return v.norm(PETSc.NormType.NORM_INFINITY) > 0.5
    finally:
        v.destroy()


def mean_diagonal(n_nodes: int, fill_rows: FillRows, sample: int = 8) -> float:
    """Return mean |A_ii| over the rows of `sample` nodes spread over the mesh (cost sample/N of assembly)."""
    nodes = np.unique(np.linspace(0, n_nodes - 1, min(sample, n_nodes)).astype(int))
    out = np.zeros((3, 3 * n_nodes))
    diag = []
    for i in nodes:
        fill_rows(int(i), int(i) + 1, out)
        diag.extend(abs(out[a, 3 * i + a]) for a in range(3))
    return float(np.mean(diag))


def _nonzero_span(v: np.ndarray, lo: int, hi: int) -> tuple[int, int]:
    """Return [a, b), the smallest index range within [lo, hi) holding every nonzero of v there."""
    nz = np.flatnonzero(v[lo:hi])
    return (lo + int(nz[0]), lo + int(nz[-1]) + 1) if len(nz) else (lo, lo)


# --------------------------------------------------------------------------- operator

_DENSE_TYPES = ("dense", "seqdense", "mpidense")
_NATIVE_SOLVER = {"seqdense": "petsc", "scalapack": "scalapack"}


class WallOperator:
    """The collocation operator B = A + sum_c u_c w_c^T as a PETSc matrix with a reusable solver.

    Parameters
    ----------
    n_nodes : number of wall nodes N; the operator is 3N x 3N.
    fill_rows : fill_rows(i0, i1, out) writes the rows of nodes i0..i1-1 of A into out,
        shape (3*(i1-i0), 3N) float64 (row 3*(i-i0)+a, column 3*j+b). `out` may be a
        strided view: on the dense path it is a row slice of PETSc's own Fortran-ordered
        local array (no copy: columns contiguous, rows 8 bytes apart), on the ScaLAPACK
        path a C-ordered scratch block; the callback must write every entry and must not
        assume contiguity (numba kernels with 'A'-layout arrays or numpy assignment work).
        It is called with blocks of about CHUNK_BYTES, each node exactly once, only for
        the rows this rank owns.
    constraints : [(u_c, w_c)], each (3N,) float; added as the rank-one terms u_c w_c^T.
    comm : petsc4py communicator (default PETSc.COMM_WORLD).
    prefix : PETSc options prefix for this operator's Mat and KSP ("wall_" makes
        -wall_ksp_type reach exactly this solver; "" takes plain -ksp_type).
    keep_operator : factor out of place so `mult` keeps working (doubles memory).

    Why the rank-one augmentation. A uniform normal traction f = p n on a closed body
    makes no velocity, so the first-kind single-layer operator has the nodal normal field
    n_c of each body c in its null space; the range of A is, likewise, fields with zero
    flux through each body (w_c^T A f = 0: the velocity the walls induce is divergence
    free). If b is compatible (w_c^T b = 0, true for a uniform v_inf on closed surfaces),
    A x = b has solutions x0 + sum a_c n_c. Exactly one of them has w_c^T x = 0 for every
    c (solvable because w_c^T n_d = area_c delta_cd), and it satisfies
    B x = A x + sum u_c (w_c^T x) = b. B is nonsingular when u_c is outside range(A), e.g.
    u_c = n_c (its flux w_c^T n_c = area_c != 0), so solving B x = b returns that
    solution: the gauge is zero mean normal traction on each body, i.e. the arbitrary
    uniform pressure is fixed. Scaling u_c by ~ mean |A_ii| keeps B's condition number
    that of A on the complement of the null space. With a discretised A the null space
    and compatibility hold only to discretisation error; then A x - b = -sum u_c (w_c^T x)
    measures that error.
    """

    def __init__(self, n_nodes: int, fill_rows: FillRows,
                 constraints: Sequence[tuple[np.ndarray, np.ndarray]] = (),
                 comm=None, prefix: str = "", keep_operator: bool = False):
        PETSc = petsc_module()
        self.n_nodes = int(n_nodes)
        self.fill_rows = fill_rows
        self.comm = PETSc.COMM_WORLD if comm is None else comm
        self.prefix = prefix or ""
        self.keep_operator = keep_operator
        n3 = 3 * self.n_nodes
        self.constraints = []
        for u, w in constraints:
            u = np.ascontiguousarray(u, dtype=float)
            w = np.ascontiguousarray(w, dtype=float)
            if u.shape != (n3,) or w.shape != (n3,):
                raise ValueError(f"constraint vectors must have shape ({n3},), got {u.shape}, {w.shape}")
            self.constraints.append((u, w))
        rank, size = self.comm.getRank(), self.comm.getSize()
        counts = [self.n_nodes // size + (r < self.n_nodes % size) for r in range(size)]
        starts = np.concatenate([[0], np.cumsum(counts)]).astype(int)
        self._node_counts = counts
        self.node_range = (int(starts[rank]), int(starts[rank + 1]))
        self.timings = {"assemble_s": 0.0, "factor_s": 0.0, "solve_s": 0.0}
        self.factorizations = 0  # LU factorisations done (one per factor() on the direct path)
        self.norm1 = None  # ||B||_1, taken before an in-place factorisation destroys B
        self._A = self._ksp = self._b = self._x = self._scatter = self._xall = None
        self._factored_in_place = False
        self._transpose_ok = False

    # ---------------------------------------------------------------- properties
    @property
    def n(self) -> int:
        """Return the matrix dimension 3N."""
        return 3 * self.n_nodes

    @property
    def ranks(self) -> int:
        return self.comm.getSize()

    @property
    def mat_type(self) -> str:
        """Return the PETSc Mat type (after assemble), else the one assemble() will use."""
        return self._A.getType() if self._A is not None else self._requested_mat_type()

    @property
    def ksp(self):
        """Return the petsc4py KSP (None before factor())."""
        return self._ksp

    @property
    def mat(self):
        """Return the petsc4py Mat (None before assemble())."""
        return self._A

    def _options(self):
        return petsc_module().Options(self.prefix or None)

    def _requested_mat_type(self) -> str:
        db = self._options()
        if db.hasName("mat_type"):
            return db.getString("mat_type")
        return "seqdense" if self.ranks == 1 else "scalapack"

    # ---------------------------------------------------------------- assembly
    def _chunk_nodes(self) -> int:
        """Return nodes per fill_rows call: CHUNK_BYTES of rows, at most 1/16 of this rank's rows."""
        lo, hi = self.node_range
        row_bytes = 3 * self.n * 8  # one node's three rows
        budget = min(CHUNK_BYTES, (hi - lo) * row_bytes // 16)
        return max(1, budget // row_bytes)

    def _add_constraints(self, i0: int, i1: int, out: np.ndarray) -> None:
        for u, w in self.constraints:
            # out += u[rows] w^T restricted to the span where u and w are nonzero (one body's
            # rows and columns): a full-width update per chunk and body would cost more
            # memory traffic than the assembly itself (measured: 47 s vs 15 s, paper mesh)
            r0, r1 = _nonzero_span(u, 3 * i0, 3 * i1)
            c0, c1 = _nonzero_span(w, 0, len(w))
            if r0 < r1 and c0 < c1:
                out[r0 - 3 * i0:r1 - 3 * i0, c0:c1] += np.multiply.outer(u[r0:r1], w[c0:c1])

    def assemble(self) -> None:
        """Fill the operator rows this rank owns (calls fill_rows) and assemble the PETSc Mat."""
        PETSc = petsc_module()
        if self._A is not None:
            raise SolverError("assemble() called twice; create a new WallOperator")
        t0 = time.perf_counter()
        want = self._requested_mat_type()
        lo, hi = self.node_range
        nloc = 3 * (hi - lo)
        A = PETSc.Mat().create(comm=self.comm)
        A.setSizes(((nloc, self.n), (nloc, self.n)))
        A.setOptionsPrefix(self.prefix)
        try:
            if want == "scalapack":
                A.setType("scalapack")
                A.setFromOptions()  # block sizes etc.; -mat_type is the same
                A.setUp()
                self._fill_by_set_values(A)
            else:
                A.setType("dense")
                A.setUp()
                self._fill_dense(A)
                if want not in _DENSE_TYPES and want != A.getType():
                    # any other type (aij for MUMPS, elemental, ...): convert out of place
                    B = A.convert(want, PETSc.Mat())
                    A.destroy()
                    A = B
        except PETSc.Error as err:
            A.destroy()
            raise SolverError(f"assembling a {want} matrix failed: {_one_line(err)}") from None
        self._A = A
        self.comm.barrier()
        self.timings["assemble_s"] += time.perf_counter() - t0

    def _fill_dense(self, A) -> None:
        lo, hi = self.node_range
        arr = A.getDenseArray()  # (3 n_local, 3N), Fortran order, PETSc's own storage
        step = self._chunk_nodes()
        for i0 in range(lo, hi, step):
            i1 = min(i0 + step, hi)
            view = arr[3 * (i0 - lo):3 * (i1 - lo), :]
            self.fill_rows(i0, i1, view)
            self._add_constraints(i0, i1, view)
        del arr
        A.assemble()

    def _fill_by_set_values(self, A) -> None:
        PETSc = petsc_module()
        lo, hi = self.node_range
        step = self._chunk_nodes()
        cols = np.arange(self.n, dtype=PETSc.IntType)
        buf = np.empty((3 * min(step, max(hi - lo, 1)), self.n))
        # flush assemblies are collective: every rank does the same number
        n_chunks = max(-(-c // step) for c in self._node_counts)
        flush = PETSc.Mat.AssemblyType.FLUSH
        for k in range(n_chunks):
            i0, i1 = lo + k * step, min(lo + (k + 1) * step, hi)
            if i0 < i1:
                out = buf[:3 * (i1 - i0)]
                self.fill_rows(i0, i1, out)
                self._add_constraints(i0, i1, out)
                A.setValues(np.arange(3 * i0, 3 * i1, dtype=PETSc.IntType), cols, out)
            # ship off-rank entries now so the stash never holds more than one chunk
            A.assemblyBegin(flush)
            A.assemblyEnd(flush)
        del buf
        A.assemble()

    # ---------------------------------------------------------------- factorisation
    def factor(self) -> None:
        """Configure the KSP from options (prefix), factor the operator once, KSPSetUp."""
        PETSc = petsc_module()
        if self._A is None:
            self.assemble()
        if self._ksp is not None:
            raise SolverError("factor() called twice; the factors are reused by solve()")
        t0 = time.perf_counter()
        A = self._A
        ksp = PETSc.KSP().create(comm=self.comm)
        self._ksp = ksp
        ksp.setOptionsPrefix(self.prefix)
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("lu")
        mtype = A.getType()
        native = _NATIVE_SOLVER.get(mtype)
        if mtype == "scalapack":
            pc.setFactorSolverType("scalapack")
        db = self._options()
        try:
            # Options are read before the operator is attached: PCLU would otherwise call
            # MatGetFactor here, allocating a full second matrix for MATSCALAPACK.
            ksp.setFromOptions()
            ptype, ktype = pc.getType(), ksp.getType()
            direct = ptype == "lu"
            solver = pc.getFactorSolverType() if direct else None
            user_inplace = db.getBool("pc_factor_in_place") if db.hasName("pc_factor_in_place") else None
            in_place = (direct and ktype == "preonly" and native is not None
                        and solver in (None, native)
                        and (user_inplace if user_inplace is not None else not self.keep_operator))
            self.norm1 = A.norm(PETSc.NormType.NORM_1)
            if in_place:
                if user_inplace is None:
                    db.setValue("pc_factor_in_place", "1")
                    try:
                        pc.setFromOptions()
                    finally:
                        db.delValue("pc_factor_in_place")
                rows, cols = A.getOrdering("natural")
                try:
                    A.factorLU(rows, cols)  # LAPACK getrf / ScaLAPACK pdgetrf in place
                finally:
                    rows.destroy()
                    cols.destroy()
                self._factored_in_place = True
                self.factorizations += 1
            ksp.setOperators(A)
            ksp.setUp()
            if direct and not in_place:
                self.factorizations += 1
        except PETSc.Error as err:
            raise SolverError(f"factorisation of the {self.n}x{self.n} wall operator failed "
                              f"({mtype}, ksp {ksp.getType()}, pc {pc.getType()}): "
                              f"{_one_line(err)}") from None
        # PETSc 3.18's MatSolveTranspose for MATSCALAPACK silently solves the untransposed
        # system (checked against numpy), so transposed solves are only trusted elsewhere.
        self._transpose_ok = ksp.getType() == "preonly" and mtype != "scalapack"
        self.comm.barrier()
        self.timings["factor_s"] += time.perf_counter() - t0

    # ---------------------------------------------------------------- vectors
    def _vecs(self):
        if self._x is None:
            self._x, self._b = self._A.createVecs()
            self._scatter, self._xall = petsc_module().Scatter.toAll(self._x)
        return self._b, self._x

    def _load(self, vec, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=float)
        if values.shape != (self.n,):
            raise ValueError(f"expected a ({self.n},) vector, got shape {values.shape}")
        lo, hi = vec.getOwnershipRange()
        vec.getArray()[:] = values[lo:hi]

    def _gather(self, vec) -> np.ndarray:
        PETSc = petsc_module()
        self._scatter.scatter(vec, self._xall, addv=PETSc.InsertMode.INSERT,
                              mode=PETSc.ScatterMode.FORWARD)
        return self._xall.getArray().copy()

    # ---------------------------------------------------------------- solves
    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """Return x (3N,) with B x = rhs (3N,), rhs identical on every rank, x on every rank."""
        return self._solve(rhs, transpose=False)

    def solve_transpose(self, rhs: np.ndarray) -> np.ndarray:
        """Return x (3N,) with B^T x = rhs (3N,); not available on MATSCALAPACK (PETSc 3.18 bug)."""
        if not self._transpose_ok:
            raise SolverError(f"transposed solves are not reliable with {self.mat_type} / "
                              f"ksp {self._ksp.getType() if self._ksp else '?'}")
        return self._solve(rhs, transpose=True)

    def _solve(self, rhs: np.ndarray, transpose: bool) -> np.ndarray:
        PETSc = petsc_module()
        if self._ksp is None:
            self.factor()
        t0 = time.perf_counter()
        b, x = self._vecs()
        self._load(b, rhs)
        ksp = self._ksp
        try:
            (ksp.solveTranspose if transpose else ksp.solve)(b, x)
        except PETSc.Error as err:
            raise SolverError(f"solve failed ({self.mat_type}, ksp {ksp.getType()}): "
                              f"{_one_line(err)}") from None
        reason = ksp.getConvergedReason()
        if reason < 0:
            names = {v: k for k, v in vars(PETSc.KSP.ConvergedReason).items() if not k.startswith("_")}
            raise SolverError(f"ksp {ksp.getType()} (pc {ksp.getPC().getType()}) did not converge: "
                              f"{names.get(reason, reason)} after {ksp.getIterationNumber()} "
                              f"iterations, residual norm {ksp.getResidualNorm():.3e}")
        out = self._gather(x)
        self.timings["solve_s"] += time.perf_counter() - t0
        return out

    def mult(self, x: np.ndarray) -> np.ndarray:
        """Return B x (3N,) for x (3N,); needs the unfactored operator (see keep_operator)."""
        PETSc = petsc_module()
        if self._A is None:
            self.assemble()
        if self._factored_in_place:
            raise SolverError("the operator was factored in place to save memory; "
                              "use keep_operator=True (or -pc_factor_in_place 0) to keep mult()")
        b, y = self._vecs()
        self._load(b, x)
        try:
            self._A.mult(b, y)
        except PETSc.Error as err:
            raise SolverError(f"mult failed: {_one_line(err)}") from None
        return self._gather(y)

    # ---------------------------------------------------------------- conditioning
    def condition_estimate(self, max_iter: int = 5) -> float:
        """Return an estimate of the 1-norm condition number ||B||_1 ||B^-1||_1.

        ||B||_1 is exact (MatNorm before factoring). ||B^-1||_1 is estimated like LAPACK's
        gecon: Hager's method as refined by Higham (at most max_iter pairs of solves with
        B and B^T, plus one extra solve). Every iterate is ||B^-1 x||_1 for some
        ||x||_1 = 1, so the result is a lower bound, in practice almost always within a
        factor 3. Where transposed solves are not trustworthy (MATSCALAPACK, whose
        MatSolveTranspose is wrong in PETSc 3.18, and iterative KSPs) B^-1 stands in for
        B^-T when choosing the next probe: still a lower bound, exact in exact arithmetic
        for symmetric B, and the wall operator is close to symmetric.
        Cost: about 2 max_iter solves, O(n^2) each, against the O(n^3) factorisation.
        """
        if self._ksp is None:
            self.factor()
        return float(self.norm1 * self._hager_higham(max_iter, self._transpose_ok))

    def _hager_higham(self, max_iter: int, transpose: bool) -> float:
        """Return a lower-bound estimate of ||B^-1||_1 from solves with B and B^T (or B)."""
        n = self.n
        x = np.full(n, 1.0 / n)
        est, signs, j_prev = 0.0, None, -1
        for k in range(max_iter):
            y = self.solve(x)
            new_est = np.abs(y).sum()
            new_signs = np.where(y >= 0, 1.0, -1.0)
            # stop when the sign pattern repeats or the estimate stops growing
            if k > 0 and (new_est <= est or np.array_equal(new_signs, signs)):
                est = max(est, new_est)
                break
            est, signs = new_est, new_signs
            z = self.solve_transpose(signs) if transpose else self.solve(signs)
            j = int(np.argmax(np.abs(z)))
            if k > 0 and (j == j_prev or np.abs(z[j]) <= z @ x):
                break
            x = np.zeros(n)
            x[j] = 1.0
            j_prev = j
        # Higham's extra test vector catches matrices where the sequence above stalls
        alt = (-1.0) ** np.arange(n) * (1.0 + np.arange(n) / max(n - 1, 1))
        est_alt = 2.0 * np.abs(self.solve(alt)).sum() / (3.0 * n)
        return max(est, est_alt)

    # ---------------------------------------------------------------- lifetime
    def destroy(self) -> None:
        """Destroy the PETSc objects (collective); calling it again does nothing."""
        for name in ("_scatter", "_xall", "_x", "_b", "_ksp", "_A"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.destroy()
                setattr(self, name, None)

    def __enter__(self) -> "WallOperator":
        return self

    def __exit__(self, *exc) -> None:
        self.destroy()

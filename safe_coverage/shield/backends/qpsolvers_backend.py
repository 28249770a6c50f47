"""Per-QP backends through `qpsolvers.solve_problem`.

Each QP of the batch is solved in a Python loop (these solvers take one problem at a
time). `proxqp` is the exception to the qpsolvers route: it drives
`proxsuite.proxqp.dense.QP` itself, because qpsolvers cannot pass ProxQP's
`eps_primal_inf` (see `ProxQPBackend`). For every problem, its inactive rows (`mask == False`) are dropped, the data is converted to
`float64` NumPy on the CPU, and the answer is moved back to the problem's dtype and
device. A problem without active rows is solved directly (`x = -P^{-1} q` via a
Cholesky factor) instead of being handed to a solver.

Under a wall-clock budget (`QPBackend.solve(problem, time_limit_s=...)`) the loop checks
the clock before every problem; the problems it does not reach are `TIME_LIMIT`, and the
rest of the budget is passed to the solver's own time limit where it has one (OSQP and
Clarabel `time_limit`; ProxQP, PIQP and DAQP have none here, so one problem's work is
bounded by its iteration caps alone).

The default settings of each class were chosen so that every backend agrees with a
tight reference (DAQP at 1e-12 tolerances, and exact enumeration for `n = 2`) on the
shield's own projection problems; the measurements are in `docs/backends.md`.

Backends:
    - `daqp`: dual active-set (Arnström, Bemporad, Axehill, "A dual active-set solver
      for embedded quadratic programming using recursive LDL' updates", IEEE TAC 2022).
    - `proxqp`: proximal augmented Lagrangian (Bambade et al., "PROX-QP: Yet another
      quadratic programming solver for robotics and beyond", RSS 2022).
    - `piqp`: proximal interior point (Schwan, Jiang, Kuhn, Jones, "PIQP: A proximal
      interior-point quadratic programming solver", IEEE CDC 2023).
    - `osqp`: operator splitting / ADMM (Stellato et al., "OSQP: an operator splitting
      solver for quadratic programs", Math. Prog. Comp. 2020).
    - `clarabel`: homogeneous-embedding interior point (Goulart, Chen, "Clarabel: An
      interior-point solver for conic programs with quadratic objectives", 2024).
"""

from __future__ import annotations

import contextlib
import importlib
import math
import os
import sys
import time
import warnings
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np
import torch

from safe_coverage.shield.backends.base import QPBackend, RawSolution
from safe_coverage.shield.qp import QPProblem, QPStatus

__all__ = [
    "QPSolversBackend",
    "DAQPBackend",
    "ProxQPBackend",
    "PIQPBackend",
    "OSQPBackend",
    "ClarabelBackend",
]


#: Problems with at least this many variables (joint mode from 32 agents) go to the solvers
#: that take sparse input as `scipy.sparse.csc_matrix` (`QPSolversBackend.sparse_min_vars`);
#: smaller ones as dense arrays, as before (the paper's teams: the same numbers).
SPARSE_MIN_VARS = 64


class QPSolversBackend(QPBackend):
    """Loop over the batch, one `qpsolvers.solve_problem` call per QP.

    Subclasses set `solver` (the qpsolvers name), `native_module` (the
    module whose import decides availability) and `default_settings` (forwarded
    to the solver as keyword arguments).

    Args:
        **settings: native solver settings overriding `default_settings`.
    """

    solver: ClassVar[str] = ""
    native_module: ClassVar[str] = ""
    batched: ClassVar[bool] = False
    #: The native solver's time-limit setting (seconds), given the rest of the budget.
    native_time_limit: ClassVar[str | None] = None
    #: The solver takes `scipy.sparse.csc_matrix` data (qpsolvers' `sparse_solvers`).
    sparse_input: ClassVar[bool] = False
    #: From this many variables a problem goes in sparse (`sparse_input` backends only);
    #: an instance may set its own (`math.inf`: always dense, `0`: always sparse).
    sparse_min_vars: float = SPARSE_MIN_VARS
    #: Exceptions from a solver that mean "this problem failed", not "the code is wrong".
    _problem_errors: ClassVar[tuple[type[BaseException], ...]] = (
        ArithmeticError,
        ValueError,
        RuntimeError,
        np.linalg.LinAlgError,
    )

    @classmethod
    def check_available(cls) -> None:
        importlib.import_module(cls.native_module)
        import qpsolvers

        if cls.solver not in qpsolvers.available_solvers:
            raise ImportError(
                f"qpsolvers {qpsolvers.__version__} does not list {cls.solver!r} among "
                f"its available solvers {qpsolvers.available_solvers}"
            )

    @classmethod
    def native_settings(cls) -> frozenset[str]:
        """The native solver's own setting names (introspected where possible)."""
        return frozenset()

    @classmethod
    def valid_settings(cls) -> frozenset[str]:
        try:
            native = cls.native_settings()
        except ImportError:
            native = frozenset()
        return frozenset(cls.default_settings) | native

    def solver_kwargs(self) -> dict[str, Any]:
        """Keyword arguments forwarded to `qpsolvers.solve_problem`."""
        return dict(self.settings)

    def goes_sparse(self, n_vars: int) -> bool:
        """Whether a problem of `n_vars` variables is handed over as sparse matrices."""
        return self.sparse_input and n_vars >= self.sparse_min_vars

    def sparse_kwargs(self) -> dict[str, Any]:
        """`solver_kwargs` for sparse input (default: the same)."""
        return self.solver_kwargs()

    def _status(self, solution: Any) -> QPStatus:
        """Map a `qpsolvers.Solution` to a `QPStatus`."""
        if solution.found:
            return QPStatus.SOLVED
        return _status_from_text(_native_status_text(solution))

    def _solve_one(
        self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, time_left: float
    ) -> tuple[np.ndarray | None, np.ndarray | None, QPStatus, float]:
        """Solve one QP (active rows only, `G` has at least one row).

        Args:
            P, q, G, h: the problem (float64, dense; from `sparse_min_vars` variables a
                `sparse_input` solver gets `P` and `G` as `scipy.sparse.csc_matrix`).
            time_left: seconds left of the call's budget (`inf`: none).

        Returns:
            `(x or None, z or None, status, native solve seconds)`.
        """
        from qpsolvers import Problem, solve_problem

        sparse = self.goes_sparse(q.shape[0])
        kwargs = self.sparse_kwargs() if sparse else self.solver_kwargs()
        if sparse:
            P, G = _csc(P), _csc(G)
        key = self.native_time_limit
        if key is not None and math.isfinite(time_left):
            own = kwargs.get(key) or math.inf  # OSQP: 0 disables its limit
            kwargs[key] = min(own, max(time_left, 1e-6))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # OSQP/Clarabel warn on every failure
            sol = solve_problem(Problem(P, q, G, h), solver=self.solver, **kwargs)
        return sol.x, sol.z, self._status(sol), float(sol.solve_time or 0.0)

    def _solve(self, problem: QPProblem) -> RawSolution:
        from qpsolvers.exceptions import QPError

        B, n, m = problem.batch_size, problem.n_vars, problem.n_constraints
        P, q, G, h, mask = problem.numpy64()
        x = np.zeros((B, n))
        z = np.zeros((B, m))
        status = np.full(B, int(QPStatus.ERROR), dtype=np.int64)
        native_time = 0.0
        errors: list[str] = []
        catch = (QPError, *self._problem_errors)
        for b in range(B):
            rows = mask[b]
            if not rows.any():
                x_free = _unconstrained(P[b], q[b])
                if x_free is not None:
                    x[b], status[b] = x_free, int(QPStatus.SOLVED)
                continue
            left = self.time_left()
            if left <= 0:  # the budget is spent: the rest is not attempted
                x[b], status[b] = _best_effort(P[b], q[b], n), int(QPStatus.TIME_LIMIT)
                continue
            try:
                xb, zb, st, t = self._solve_one(P[b], q[b], G[b][rows], h[b][rows], left)
            except catch as exc:
                errors.append(f"problem {b}: {type(exc).__name__}: {exc}")
                x[b] = _best_effort(P[b], q[b], n)
                continue
            native_time += t
            status[b] = int(st)
            xb = None if xb is None else np.asarray(xb, dtype=np.float64)
            if xb is not None and xb.shape == (n,) and np.isfinite(xb).all():
                x[b] = xb
            else:  # no usable iterate: the unconstrained optimum, flagged not solved
                x[b] = _best_effort(P[b], q[b], n)
                if status[b] == int(QPStatus.SOLVED):
                    status[b] = int(QPStatus.ERROR)
            if zb is not None and np.size(zb) == rows.sum():
                z[b, rows] = np.asarray(zb, dtype=np.float64)
        info = {"native_solve_time": native_time, "solver": self.solver, "timed_out": _count(status, QPStatus.TIME_LIMIT)}
        if errors:
            info["errors"] = errors
        dev = problem.device
        return RawSolution(
            x=torch.from_numpy(x).to(dev, problem.dtype),
            status=torch.from_numpy(status).to(dev),
            z=torch.from_numpy(z).to(dev, problem.dtype),
            info=info,
        )


def _csc(A: np.ndarray) -> Any:
    """`A` as a `scipy.sparse.csc_matrix` (its zeros dropped)."""
    import scipy.sparse

    return scipy.sparse.csc_matrix(A)


def _count(status: np.ndarray, code: QPStatus) -> int:
    return int((status == int(code)).sum())


def _unconstrained(P: np.ndarray, q: np.ndarray) -> np.ndarray | None:
    """`argmin 0.5 x'Px + q'x` without constraints, or `None` if `P` is not PD."""
    try:
        L = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return None
    y = np.linalg.solve(L, -q)
    return np.linalg.solve(L.T, y)


def _best_effort(P: np.ndarray, q: np.ndarray, n: int) -> np.ndarray:
    """Finite stand-in when a solver returns nothing: unconstrained optimum, else 0."""
    x = _unconstrained(P, q)
    return x if x is not None and np.isfinite(x).all() else np.zeros(n)


@contextlib.contextmanager
def _stdout_fd_silenced() -> Iterator[None]:
    """Point file descriptor 1 at `/dev/null` (silences C `printf`); no-op if unusable."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):
        yield
        return
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _public_attrs(obj: Any) -> frozenset[str]:
    return frozenset(k for k in dir(obj) if not k.startswith("_"))


def _native_status_text(solution: Any) -> str:
    extras = getattr(solution, "extras", None) or {}
    info = extras.get("info")
    for value in (extras.get("status"), getattr(info, "status", None)):
        if value is not None:
            return str(value)
    return ""


def _status_from_text(text: str) -> QPStatus:
    """Classify a native status string (`"PROXQP_PRIMAL_INFEASIBLE"`, `"MaxIterations"`,
    `"run time limit reached"`, `"MaxTime"`)."""
    t = text.lower()
    if "infeas" in t:
        return QPStatus.INFEASIBLE
    if "time" in t:
        return QPStatus.TIME_LIMIT
    if "iter" in t:
        return QPStatus.MAX_ITER
    if not t:
        # The solver reported no solution and qpsolvers did not pass its status on
        # (DAQP): an active-set method stops early only on infeasibility in practice.
        return QPStatus.INFEASIBLE
    return QPStatus.ERROR


class DAQPBackend(QPSolversBackend):
    """DAQP, a dual active-set method with recursive LDL' updates (Arnström et al. 2022).

    Exact up to round-off on small dense QPs, which makes it the reference here (at
    1e-12 tolerances). The defaults tighten DAQP's primal tolerance from 1e-6 to 1e-10:
    DAQP accepts a point once no row is violated by more than `primal_tol`, so this
    bounds the violation the shield can inherit. At its defaults DAQP already agreed
    with the reference to ~1e-14 on every shield shape measured.

    Examples:
        >>> from safe_coverage.shield.backends import get_backend
        >>> get_backend("daqp").settings["primal_tol"]
        1e-10
    """

    name = "daqp"
    solver = "daqp"
    native_module = "daqp"
    default_settings: ClassVar[dict[str, Any]] = {
        "primal_tol": 1e-10,
        "dual_tol": 1e-12,
        "iter_limit": 1000,
    }
    iteration_caps: ClassVar[dict[str, bool]] = {"iter_limit": False}

    @classmethod
    def native_settings(cls) -> frozenset[str]:
        # daqp.solve is compiled (no signature); these are the keywords it accepts.
        return frozenset(
            "iter_limit primal_tol dual_tol zero_tol pivot_tol progress_tol cycle_tol "
            "eps_prox eta_prox rho_soft rel_subopt abs_subopt sing_tol refactor_tol "
            "time_limit fval_bound eq_reduction presolve".split()
        )

    def _status(self, solution: Any) -> QPStatus:
        return QPStatus.SOLVED if solution.found else QPStatus.INFEASIBLE


#: ProxQP settings that make it agree with the reference on shield QPs (see docs/backends.md).
PROXQP_SETTINGS: dict[str, Any] = {
    "eps_abs": 1e-9,
    "eps_rel": 0.0,
    "eps_primal_inf": 1e-12,
    "eps_dual_inf": 1e-12,
    "check_duality_gap": True,
    "eps_duality_gap_abs": 1e-9,
    "eps_duality_gap_rel": 0.0,
    "max_iter": 1_000,
    "max_iter_in": 20,
    "initial_guess": "NO_INITIAL_GUESS",
}
#: ProxQP's iteration caps: outer iterations and inner (semi-smooth Newton) ones per outer
#: iteration, so at most their product in all (ProxQP's own `max_iter_in` is 1500).
PROXQP_CAPS: dict[str, bool] = {"max_iter": False, "max_iter_in": False}


def proxqp_dense_qp(
    P: np.ndarray,
    q: np.ndarray,
    G: np.ndarray,
    h: np.ndarray,
    settings: dict[str, Any],
    qp: Any = None,
) -> Any:
    """Build (or fill `qp`, e.g. a slot of a `BatchQP`) a `proxqp.dense.QP` for `G x <= h`.

    Args:
        P, q, G, h: one QP's data (float64, active rows only).
        settings: `proxqp.dense.QP.settings` attributes to set.
        qp: an existing, correctly sized QP object to fill instead of a new one.

    Returns:
        The initialised QP object (call `.solve()` on it).
    """
    import proxsuite

    if qp is None:
        qp = proxsuite.proxqp.dense.QP(q.shape[0], 0, G.shape[0])
    for key, value in settings.items():
        if key == "initial_guess" and isinstance(value, str):
            value = getattr(proxsuite.proxqp.InitialGuess, value)
        setattr(qp.settings, key, value)
    qp.init(P, q, None, None, G, np.full(h.shape, -np.inf), h)
    return qp


def proxqp_sparse_qp(
    P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, settings: dict[str, Any]
) -> Any:
    """`proxqp_dense_qp` on ProxQP's sparse solver (`proxqp.sparse.QP`), `P` and `G` as
    `scipy.sparse.csc_matrix`: the same settings, the same problem."""
    import proxsuite

    qp = proxsuite.proxqp.sparse.QP(q.shape[0], 0, G.shape[0])
    for key, value in settings.items():
        if key == "initial_guess" and isinstance(value, str):
            value = getattr(proxsuite.proxqp.InitialGuess, value)
        setattr(qp.settings, key, value)
    qp.init(_csc(P), q, None, None, _csc(G), np.full(h.shape, -np.inf), h)
    return qp


def proxqp_status(results: Any) -> QPStatus:
    """Map `proxqp` results to a `QPStatus`."""
    import proxsuite

    st = results.info.status
    if st == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
        return QPStatus.SOLVED
    return _status_from_text(str(st))


class ProxQPBackend(QPSolversBackend):
    """ProxQP (dense), a primal-dual proximal augmented Lagrangian (Bambade et al. 2022).

    Unlike the other loop backends this one drives `proxsuite.proxqp.dense.QP`
    directly instead of `qpsolvers.solve_problem`: qpsolvers calls
    `proxqp.dense.solve(...)`, which does not accept `eps_primal_inf`, and
    ProxQP's default `eps_primal_inf = 1e-4` declares ~1% of feasible shield QPs
    primal infeasible (1e-12 removes most of that). The defaults also tighten
    `eps_abs` (1e-5 -> 1e-9), turn on the duality-gap check (without it "solved"
    answers were up to ~1.7 off), and start from no initial guess: with the default
    equality-constrained guess a few feasible QPs in 10^4 were still declared
    infeasible at `x ~ 0`. `initial_guess` may be given as a
    `proxsuite.proxqp.InitialGuess` member or its name.

    Examples:
        >>> from safe_coverage.shield.backends import get_backend
        >>> get_backend("proxqp").settings["eps_primal_inf"]
        1e-12
    """

    name = "proxqp"
    solver = "proxqp"
    native_module = "proxsuite"
    sparse_input = True
    default_settings: ClassVar[dict[str, Any]] = dict(PROXQP_SETTINGS)
    iteration_caps: ClassVar[dict[str, bool]] = PROXQP_CAPS

    @classmethod
    def native_settings(cls) -> frozenset[str]:
        import proxsuite

        return _public_attrs(proxsuite.proxqp.dense.QP(1, 0, 1).settings)

    def _solve_one(
        self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, time_left: float
    ) -> tuple[np.ndarray | None, np.ndarray | None, QPStatus, float]:
        if self.goes_sparse(q.shape[0]):
            qp = proxqp_sparse_qp(P, q, G, h, self.settings)
        else:
            qp = proxqp_dense_qp(P, q, G, h, self.settings)
        t0 = time.perf_counter()
        qp.solve()
        elapsed = time.perf_counter() - t0
        return np.array(qp.results.x), np.array(qp.results.z), proxqp_status(qp.results), elapsed


class PIQPBackend(QPSolversBackend):
    """PIQP (dense), a proximal interior-point method (Schwan et al. 2023).

    At its defaults (`eps_abs = 1e-8`, `eps_rel = 1e-9`, duality gap 1e-8) PIQP
    is ~2e-5 off on shield QPs; 1e-12 on the residuals and the gap brings it to ~1e-9
    at no measurable cost (interior point: a few more iterations).

    Examples:
        >>> from safe_coverage.shield.backends import get_backend
        >>> get_backend("piqp").settings["eps_abs"]
        1e-12
    """

    name = "piqp"
    solver = "piqp"
    native_module = "piqp"
    sparse_input = True
    default_settings: ClassVar[dict[str, Any]] = {
        "eps_abs": 1e-12,
        "eps_rel": 0.0,
        "eps_duality_gap_abs": 1e-12,
        "eps_duality_gap_rel": 0.0,
        "max_iter": 250,
        "backend": "dense",
    }
    iteration_caps: ClassVar[dict[str, bool]] = {"max_iter": False}

    def sparse_kwargs(self) -> dict[str, Any]:
        """Sparse input runs PIQP's sparse backend (the dense one refuses csc matrices)."""
        kwargs = self.solver_kwargs()
        if kwargs.get("backend", "dense") == "dense":
            kwargs["backend"] = "sparse"
        return kwargs

    @classmethod
    def native_settings(cls) -> frozenset[str]:
        import piqp

        return _public_attrs(piqp.DenseSolver().settings) | {"backend"}


class OSQPBackend(QPSolversBackend):
    """OSQP, ADMM operator splitting with solution polishing (Stellato et al. 2020).

    At its defaults (`eps_abs = eps_rel = 1e-3`, no polish) OSQP is ~3e-2 off on
    shield QPs. The defaults here tighten the tolerances to 1e-9, turn polishing on
    (which recovers the active set's exact solution), adapt `rho` every 25
    iterations instead of 50 (with 50, ~0.1% of shield QPs stalled at the iteration
    cap; with 25 they solve in ~300 iterations) and allow 100000 iterations (with
    20000, 1 in 2048 joint-shield QPs of 16 variables still hit the cap).

    OSQP's C library prints "Polishing not needed" on stdout even when not verbose,
    so the batch loop runs with file descriptor 1 pointed at `/dev/null`.

    Examples:
        >>> from safe_coverage.shield.backends import get_backend
        >>> get_backend("osqp").settings["polishing"]
        True
    """

    name = "osqp"
    solver = "osqp"
    native_module = "osqp"
    sparse_input = True
    default_settings: ClassVar[dict[str, Any]] = {
        "eps_abs": 1e-9,
        "eps_rel": 1e-9,
        "max_iter": 100_000,
        "polishing": True,
        "polish_refine_iter": 10,
        "adaptive_rho_interval": 25,
    }
    iteration_caps: ClassVar[dict[str, bool]] = {"max_iter": False}
    native_time_limit = "time_limit"

    def _solve(self, problem: QPProblem) -> RawSolution:
        with _stdout_fd_silenced():
            return super()._solve(problem)

    @classmethod
    def native_settings(cls) -> frozenset[str]:
        import osqp

        return _public_attrs(osqp.OSQP().ext.OSQPSettings())


class ClarabelBackend(QPSolversBackend):
    """Clarabel, an interior-point method on a homogeneous embedding (Goulart & Chen 2024).

    Clarabel's defaults (1e-8) are ~2e-7 off on shield QPs; 1e-11 on the feasibility
    and gap tolerances gives ~4e-8. Tighter (1e-12) made ~1% of them stop early
    (not `Solved`), so 1e-11 it is.

    Examples:
        >>> from safe_coverage.shield.backends import get_backend
        >>> get_backend("clarabel").settings["tol_gap_abs"]
        1e-11
    """

    name = "clarabel"
    solver = "clarabel"
    native_module = "clarabel"
    sparse_input = True
    default_settings: ClassVar[dict[str, Any]] = {
        "tol_feas": 1e-11,
        "tol_gap_abs": 1e-11,
        "tol_gap_rel": 1e-11,
        "max_iter": 200,
    }
    iteration_caps: ClassVar[dict[str, bool]] = {"max_iter": False}
    native_time_limit = "time_limit"

    @classmethod
    def native_settings(cls) -> frozenset[str]:
        import clarabel

        settings = clarabel.DefaultSettings()
        return frozenset(k for k in _public_attrs(settings) if not callable(getattr(settings, k)))

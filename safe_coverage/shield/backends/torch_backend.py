"""`torch`: a torch-native batched QP solver (no Python loop per QP; CPU and CUDA).

Its methods, one module each in `backends/kernels/`, are vectorised over the batch and
keep the problem's device; each solves the projection form of the QP
(`kernels.projection.projection_form`: $y = L^\\top x$ with $P = L L^\\top$, skipped when
$P = I$) on unit-norm rows:

- `kernels.enumeration` -- active-set enumeration, exact for `n <= 2` (the
  decentralized shield QP; `method="auto"` up to `enumerate_max_rows` rows);
- `kernels.planar` -- the planar working-set method in fixed-shape steps, `n <= 2`
  (`method="planar"`; the decentralized shield runs it through
  `torch_strategies.PlanarStrategy`);
- `kernels.active_set` -- the dual active set of Goldfarb and Idnani, any `n` (the joint
  shield QP; `method="auto"` above two variables, `"active-set"`);
- `kernels.interior_point` -- a primal-dual interior point with an active-set polish
  (`method="ipm"`).

Inactive rows arrive neutralised (`0 u <= 1`, see `QPBackend`).

`compile=True` wraps the hot kernels (one enumeration chunk, one planar or active-set
step, one IPM iteration) in `torch.compile` lazily on first use, cached per process; if
compilation fails the backend warns once and stays eager.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

import torch

from safe_coverage.shield._compile import CompileCache
from safe_coverage.shield.backends.base import QPBackend, RawSolution
from safe_coverage.shield.backends.kernels.active_set import das_init, das_step, dual_active_set
from safe_coverage.shield.backends.kernels.enumeration import enumerate_projection
from safe_coverage.shield.backends.kernels.interior_point import _ipm_iteration, interior_point
from safe_coverage.shield.backends.kernels.planar import planar_projection, planar_run, planar_step
from safe_coverage.shield.backends.kernels.projection import from_projection, projection_form
from safe_coverage.shield.qp import QPProblem, QPStatus

if TYPE_CHECKING:
    from safe_coverage.shield.solve import SolveStrategy

__all__ = [
    "TorchBackend",
    "enumerate_projection",
    "planar_projection",
    "planar_run",
    "dual_active_set",
    "das_init",
    "das_step",
    "interior_point",
    "projection_form",
    "from_projection",
]

_SOLVED, _INFEASIBLE, _MAX_ITER, _ERROR = (
    int(s) for s in (QPStatus.SOLVED, QPStatus.INFEASIBLE, QPStatus.MAX_ITER, QPStatus.ERROR)
)


#: The backend's compiled kernels, shared by every instance of the process.
_KERNELS = CompileCache(
    "torch.compile of the torch QP backend's {key} kernel failed; running eager ({error})",
    dynamic=True,
)


class TorchBackend(QPBackend):
    """Torch-native batched QP backend (exact enumeration for `n <= 2`, dual active set otherwise).

    Args:
        method: `"auto"` (enumeration if `n <= 2` and `m <= enumerate_max_rows`,
            else the dual active set), `"enumerate"` (requires `n <= 2`),
            `"planar"` (`planar_projection`, requires `n <= 2`; the shield's
            decentralized step runs it inside its own graph, see `CBFShield`),
            `"active-set"` (`dual_active_set`) or `"ipm"`
            (`interior_point`).
        enumerate_max_rows: above this many rows `"auto"` uses the active set for
            `n <= 2` too. Enumeration costs `O(m^2)` per QP (its dual pass), an
            active-set step `O(m n + n^2)`.
        feas_tol: feasibility tolerance of enumeration and active set (`None`: 1e-9
            float64, 1e-5 float32), relative to the problem's scale, on unit-norm rows.
        eps: IPM convergence tolerance (`None`: 1e-10 float64, 1e-6 float32).
        max_iter: IPM iteration cap / active-set and planar step cap (`None`: 50 for
            the IPM, `4 (n + 8)` steps for the active set, `2 m + 4` for planar).
        polish: after the IPM, re-solve on its active set and keep the result where
            it passes the KKT check (makes the IPM exact up to round-off).
        ipm_dtype: working dtype of the general-`n` methods (IPM and active set):
            `"float64"` (float32 problems are solved in float64 and the result cast
            back; in float32 the IPM's normal equations lose definiteness near the
            solution, see `docs/backends.md`) or
            `"input"` (the problem's dtype).
        chunk_elements: enumeration memory cap (elements per candidate chunk).
        compile: wrap the kernels in `torch.compile` (lazily, cached).

    Examples:
        >>> import torch
        >>> from safe_coverage.shield.qp import QPProblem
        >>> G = torch.tensor([[[1.0, 1.0]]])
        >>> h = torch.tensor([[1.0]])
        >>> sol = TorchBackend().solve(QPProblem.projection(torch.tensor([[1.0, 1.0]]), G, h))
        >>> sol.x, sol.status
        (tensor([[0.5000, 0.5000]]), tensor([0]))
    """

    name = "torch"
    batched = True
    compile_setting = "compile"
    default_settings: ClassVar[dict[str, Any]] = {
        "method": "auto",
        "enumerate_max_rows": 64,
        "feas_tol": None,
        "eps": None,
        "max_iter": None,
        "polish": True,
        "ipm_dtype": "float64",
        "chunk_elements": 1 << 22,
        "compile": False,
    }
    iteration_caps: ClassVar[dict[str, bool]] = {"max_iter": True}
    _methods = ("auto", "enumerate", "planar", "active-set", "ipm")
    _ipm_dtypes = ("float64", "input")

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        for key, allowed in (("method", self._methods), ("ipm_dtype", self._ipm_dtypes)):
            if self.settings[key] not in allowed:
                raise ValueError(
                    f"TorchBackend {key} must be one of {allowed}, got {self.settings[key]!r}"
                )

    def solve_strategy(self, mode: str, *, n_agents: int, compile: bool) -> SolveStrategy | None:
        """Decentralized (`method` `"auto"` or `"planar"`): the planar working-set steps in
        the shield (`PlanarStrategy`); joint with `compile` (`"auto"` or `"active-set"`,
        float64): the first active-set steps in its build graph (`ActiveSetInGraph`);
        otherwise the shield's constraint generation over `solve`."""
        from safe_coverage.shield.backends.torch_strategies import (
            ActiveSetInGraph,
            PlanarStrategy,
        )

        method = self.settings["method"]
        if mode == "decentralized" and method in ("auto", "planar"):
            return PlanarStrategy(self, compile=compile)
        if (
            mode == "joint"
            and compile
            and method in ("auto", "active-set")
            and self.settings["ipm_dtype"] == "float64"
        ):
            return ActiveSetInGraph(self)
        return None

    def _kernel(self, key: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        return _KERNELS.get(key, fn) if self.settings["compile"] else fn

    def _solve(self, problem: QPProblem) -> RawSolution:
        B, n, m = problem.batch_size, problem.n_vars, problem.n_constraints
        method = self.settings["method"]
        if method == "auto":
            small = n <= 2 and m <= self.settings["enumerate_max_rows"]
            method = "enumerate" if small else "active-set"
        if method in ("enumerate", "planar") and n > 2:
            raise ValueError(f"TorchBackend(method={method!r}) needs n <= 2 variables, got n={n}")
        in_dtype = problem.P.dtype
        if method not in ("enumerate", "planar") and self.settings["ipm_dtype"] == "float64":
            problem = problem.to(dtype=torch.float64)
        P, q, G, h = problem.P, problem.q, problem.G, problem.h
        if method == "ipm" and m > 0:
            x, z, status, iters, polished = interior_point(
                P,
                q,
                G,
                h,
                max_iter=self.settings["max_iter"] or 50,
                eps=self.settings["eps"],
                polish=self.settings["polish"],
                step_fn=self._kernel("ipm", _ipm_iteration),
            )
            info = {"method": "ipm", "iterations": iters, "polished": polished}
            return RawSolution(x.to(in_dtype), status, z.to(in_dtype), info)
        y0, A, L, chol_ok = projection_form(P, q, G)
        extra: dict[str, Any] = {}
        if m == 0:
            y, z = y0, torch.zeros(B, 0, dtype=P.dtype, device=P.device)
            status = torch.full((B,), _SOLVED, device=P.device)
            method = "unconstrained"
        elif method == "planar":
            y, z, status, steps = planar_projection(
                y0,
                A,
                h,
                feas_tol=self.settings["feas_tol"],
                max_steps=self.settings["max_iter"],
                step_fn=self._kernel("planar", planar_step),
            )
            extra["iterations"] = steps
        elif method == "enumerate":
            y, z, feasible = enumerate_projection(
                y0,
                A,
                h,
                feas_tol=self.settings["feas_tol"],
                chunk_elements=self.settings["chunk_elements"],
                kernel=self._kernel,
            )
            status = torch.where(
                feasible,
                torch.full((B,), _SOLVED, device=P.device),
                torch.full((B,), _INFEASIBLE, device=P.device),
            )
        else:
            y, z, status, steps = dual_active_set(
                y0,
                A,
                h,
                max_iter=self.settings["max_iter"],
                feas_tol=self.settings["feas_tol"],
                step_fn=self._kernel("active-set", das_step),
            )
            extra["iterations"] = steps
        x = from_projection(y, L)
        status = torch.where(chol_ok, status, torch.full_like(status, _ERROR))
        return RawSolution(x.to(in_dtype), status, z.to(in_dtype), {"method": method, **extra})

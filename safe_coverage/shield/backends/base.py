"""The one base class every QP backend derives from.

A backend turns a batched `QPProblem` into a
`QPSolution`. `QPBackend.solve` is the only
entry point; it validates the problem, screens out problems with non-finite data,
times the call, calls the backend's `QPBackend._solve`, and then guarantees the
contract every caller relies on:

- `x` is finite everywhere (a non-finite entry is replaced and the problem marked
  `ERROR`),
- `status` is a `[B]` `int64` tensor of `QPStatus` codes,
- `primal_residual` is filled with `QPProblem.primal_residual`,
- a numerically bad or infeasible problem never raises; only programmer errors
  (wrong dtype, mixed devices, unknown settings) do.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import Tensor

from safe_coverage.shield.qp import QPProblem, QPSolution, QPStatus

if TYPE_CHECKING:
    from safe_coverage.shield.solve import SolveStrategy

__all__ = ["QPBackend", "RawSolution"]


@dataclass
class RawSolution:
    """What `QPBackend._solve` returns; `QPBackend.solve` finishes it.

    Attributes:
        x: `[B, n]` primal iterate (may contain non-finite entries; they are fixed).
        status: `[B]` integer `QPStatus` codes.
        z: `[B, m]` inequality multipliers (zero on inactive rows), or `None`.
        info: backend-specific extras (iterations, native status strings, ...).
    """

    x: Tensor
    status: Tensor
    z: Tensor | None = None
    info: dict | None = None


class QPBackend(abc.ABC):
    """Base class of a batched QP backend.

    Subclasses set `name` (the registry name), `default_settings` (the
    settings and their defaults) and implement `_solve`.

    Args:
        **settings: overrides of `default_settings`. Names outside
            `valid_settings` raise `ValueError` listing the valid ones.

    Examples:
        >>> from safe_coverage.shield.backends import get_backend
        >>> backend = get_backend("torch")
        >>> backend.settings["feas_tol"] is None
        True
    """

    name: ClassVar[str] = ""
    #: Every setting this backend accepts, with its default value.
    default_settings: ClassVar[Mapping[str, Any]] = {}
    #: Whether the backend solves the batch natively (no Python loop per QP).
    batched: ClassVar[bool] = False
    #: The setting that compiles the backend's own kernels (`None`: it has none);
    #: `CBFShield(compile=True)` turns it on unless the shield's `backend_settings` set it.
    compile_setting: ClassVar[str | None] = None

    def __init__(self, **settings: Any) -> None:
        accepted = self.valid_settings()
        unknown = sorted(set(settings) - accepted)
        if unknown:
            valid = ", ".join(sorted(accepted)) or "(none)"
            raise ValueError(
                f"QP backend {self.name!r} got unknown setting(s) {unknown}; "
                f"valid settings are: {valid}"
            )
        self.settings: dict[str, Any] = {**self.default_settings, **settings}

    def __repr__(self) -> str:
        changed = {k: v for k, v in self.settings.items() if self.default_settings.get(k) != v}
        args = ", ".join(f"{k}={v!r}" for k, v in changed.items())
        return f"{type(self).__name__}({args})"

    @classmethod
    def valid_settings(cls) -> frozenset[str]:
        """Every setting name this backend accepts (default: `default_settings`).

        Backends that forward settings to a native solver extend this with the
        solver's own setting names, so any native knob can be passed but a typo cannot.
        """
        return frozenset(cls.default_settings)

    def solve_strategy(self, mode: str, *, n_agents: int, compile: bool) -> SolveStrategy | None:
        """The strategy by which the CBF shield solves its QPs with this backend.

        The shield asks once, at construction. A backend whose own method can do better
        than a call of `solve` per batch (solve in place on the shield's compact rows,
        run its first steps inside the shield's compiled build graph) returns a
        `safe_coverage.shield.solve.SolveStrategy`; it may also raise `ValueError` for
        a shield it cannot serve.

        Args:
            mode: `"joint"` or `"decentralized"`.
            n_agents: the shield's `N` (a joint problem has `2 N` inputs).
            compile: the shield compiles its pure stages.

        Returns:
            The strategy, or `None` (default): the shield then solves by constraint
            generation over `solve` (`safe_coverage.shield.solve.ConstraintGeneration`).
        """
        return None

    @classmethod
    def check_available(cls) -> None:
        """Raise `ImportError` (with the reason) if the backend cannot run here.

        The registry calls this once; the default accepts. Backends wrapping an
        optional native solver import it here.
        """
        return None

    @abc.abstractmethod
    def _solve(self, problem: QPProblem) -> RawSolution:
        """Solve a validated batch whose data is finite (inactive rows arbitrary).

        Args:
            problem: the batch, with `mask` set.

        Returns:
            The raw solution; `solve` makes `x` finite and adds residuals.
        """

    def solve(self, problem: QPProblem) -> QPSolution:
        """Solve every QP of the batch.

        Args:
            problem: a batch of `B` QPs with `n` variables and `m` rows.

        Returns:
            A `QPSolution` on the problem's dtype and device. `x` is always
            finite; only problems with `status == SOLVED` are trustworthy.

        Raises:
            TypeError: if the problem's tensors are not floating point or do not
                share one dtype and device (a programmer error, not a numerical one).

        Examples:
            >>> import torch
            >>> from safe_coverage.shield.qp import QPProblem
            >>> from safe_coverage.shield.backends import get_backend
            >>> G = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)
            >>> h = torch.tensor([[0.5]], dtype=torch.float64)
            >>> u = torch.tensor([[2.0, 1.0]], dtype=torch.float64)
            >>> get_backend("torch").solve(QPProblem.projection(u, G, h)).x
            tensor([[0.5000, 1.0000]], dtype=torch.float64)
        """
        _validate(problem)
        t0 = time.perf_counter()
        clean, bad = _screen_nonfinite(problem)
        raw = self._solve(clean)
        B, n, m = problem.batch_size, problem.n_vars, problem.n_constraints
        x = raw.x.to(dtype=problem.dtype, device=problem.device).reshape(B, n)
        status = raw.status.to(dtype=torch.int64, device=problem.device).reshape(B)
        finite = torch.isfinite(x).all(-1)
        x = torch.where(torch.isfinite(x), x, torch.zeros_like(x))
        error = torch.full_like(status, int(QPStatus.ERROR))
        status = torch.where(finite & ~bad, status, error)
        z = raw.z
        if z is not None:
            z = z.to(dtype=problem.dtype, device=problem.device).reshape(B, m)
            z = torch.where(problem.mask & torch.isfinite(z), z, torch.zeros_like(z))
        residual = problem.primal_residual(x)
        residual = torch.where(
            torch.isfinite(residual), residual, torch.full_like(residual, torch.inf)
        )
        if problem.device.type == "cuda":
            torch.cuda.synchronize(problem.device)
        elapsed = time.perf_counter() - t0
        return QPSolution(
            x=x,
            status=status,
            z=z,
            primal_residual=residual,
            solve_time=elapsed,
            backend=self.name,
            info=dict(raw.info or {}),
        )


def _validate(problem: QPProblem) -> None:
    tensors = {"P": problem.P, "q": problem.q, "G": problem.G, "h": problem.h}
    dtype, device = problem.P.dtype, problem.P.device
    if not dtype.is_floating_point:
        raise TypeError(f"QPProblem tensors must be floating point, got P.dtype={dtype}")
    for key, t in tensors.items():
        if t.dtype != dtype:
            raise TypeError(f"QPProblem.{key} has dtype {t.dtype}, expected {dtype} like P")
        if t.device != device:
            raise TypeError(f"QPProblem.{key} is on {t.device}, expected {device} like P")
    if problem.mask.device != device:
        raise TypeError(f"QPProblem.mask is on {problem.mask.device}, expected {device} like P")


def _screen_nonfinite(problem: QPProblem) -> tuple[QPProblem, Tensor]:
    """Neutralise inactive rows and replace problems with non-finite data.

    Inactive rows become `0 u <= 1`; a problem with a non-finite `P`, `q` or
    active row becomes `min 0.5 |u|^2` without rows (it is reported as `ERROR`).
    No host synchronisation happens here, so this is cheap on CUDA.

    Returns:
        `(clean_problem, bad)` where `bad` is `[B]` bool.
    """
    B, n = problem.batch_size, problem.n_vars
    G = problem.G
    if G.shape[-1] == 2:  # unrolled: a reduction over a last dim of 2 is slow on CPU
        row_ok = torch.isfinite(G[..., 0]) & torch.isfinite(G[..., 1])
    else:
        row_ok = torch.isfinite(G).all(-1)
    row_ok = row_ok & torch.isfinite(problem.h)
    bad = ~(
        torch.isfinite(problem.P).flatten(1).all(-1)
        & torch.isfinite(problem.q).all(-1)
        & (row_ok | ~problem.mask).all(-1)
    )
    mask = problem.mask & ~bad.unsqueeze(-1)
    keep = mask & row_ok
    G = torch.where(keep.unsqueeze(-1), problem.G, torch.zeros_like(problem.G))
    h = torch.where(keep, problem.h, torch.ones_like(problem.h))
    eye = torch.eye(n, dtype=problem.dtype, device=problem.device).expand(B, n, n)
    P = torch.where(bad.view(B, 1, 1), eye, problem.P)
    q = torch.where(bad.view(B, 1), torch.zeros_like(problem.q), problem.q)
    return QPProblem(P, q, G, h, mask), bad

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

Every backend's work per call is bounded twice: by its iteration caps
(`QPBackend.iteration_caps`, validated at construction: never unbounded) and, where
the caller gives one, by a wall-clock budget (`solve(problem, time_limit_s=...)`):
a backend's own loop over problems checks `QPBackend.time_left` between problems and
hands the rest of the budget to a native solver that has a time limit; the problems the
budget leaves unsolved come back as `QPStatus.TIME_LIMIT`.
"""

from __future__ import annotations

import abc
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import Tensor

from safe_coverage.shield._checks import check_positive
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
    #: The settings that cap the backend's iterations per problem, each mapped to whether
    #: `None` is accepted (it then means the backend's own finite default). A cap is an
    #: integer `>= 1`; `None` elsewhere, `0`, a float or `inf` (unbounded work) is refused.
    iteration_caps: ClassVar[Mapping[str, bool]] = {}
    #: `time.perf_counter()` at which the current `solve` call's budget ends.
    _deadline: float = math.inf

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
        for key, none_ok in self.iteration_caps.items():
            value = self.settings.get(key)
            if value is None and (none_ok or key not in self.settings):
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                default = "; None: the backend's finite default" if none_ok else ""
                raise ValueError(
                    f"QP backend {self.name!r}: setting {key}={value!r} must be an integer >= 1 "
                    f"(an iteration cap per problem; unbounded work is refused{default})"
                )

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

    def time_left(self) -> float:
        """Seconds left of the current `solve` call's budget (`inf` without one).

        A backend's `_solve` that loops over problems checks it between problems
        (and may pass it to a native solver's own time limit).
        """
        return self._deadline - time.perf_counter()

    def solve(self, problem: QPProblem, *, time_limit_s: float | None = None) -> QPSolution:
        """Solve every QP of the batch.

        Args:
            problem: a batch of `B` QPs with `n` variables and `m` rows.

        Keyword Args:
            time_limit_s: the call's wall-clock budget in seconds (`None`: none). The
                problems it leaves unsolved get `QPStatus.TIME_LIMIT` (and a finite
                `x`); `0` solves nothing. A backend's loop over problems checks it between
                problems and passes the rest to a native solver's time limit where there is
                one, so a call can overrun it by one problem's iteration-capped work; a
                batched kernel (`torch`, `native`) runs its capped steps to the end.

        Returns:
            A `QPSolution` on the problem's dtype and device. `x` is always
            finite; only problems with `status == SOLVED` are trustworthy.

        Raises:
            TypeError: if the problem's tensors are not floating point or do not
                share one dtype and device (a programmer error, not a numerical one).
            ValueError: if `time_limit_s` is not `None` or a finite number `>= 0`.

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
        if time_limit_s is not None:
            check_positive(f"{type(self).__name__}.solve", "time_limit_s", time_limit_s,
                           allow_zero=True)
        t0 = time.perf_counter()
        clean, bad = _screen_nonfinite(problem)
        B, n, m = problem.batch_size, problem.n_vars, problem.n_constraints
        if time_limit_s is not None and time_limit_s <= 0:
            raw = _timed_out(clean)
        else:
            self._deadline = math.inf if time_limit_s is None else t0 + float(time_limit_s)
            try:
                raw = self._solve(clean)
            finally:
                self._deadline = math.inf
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


def _timed_out(problem: QPProblem) -> RawSolution:
    """Every problem unsolved for want of time (`x = 0`, status `TIME_LIMIT`)."""
    B, n = problem.batch_size, problem.n_vars
    x = problem.q.new_zeros(B, n)
    status = torch.full((B,), int(QPStatus.TIME_LIMIT), dtype=torch.int64, device=x.device)
    return RawSolution(x=x, status=status, info={"timed_out": B})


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

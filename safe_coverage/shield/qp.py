"""Batched quadratic programs: the problem and solution types every QP backend shares.

A `QPProblem` is a batch of `B` independent, equally sized QPs

$$
\\min_{u \\in \\mathbb{R}^n} \\; \\tfrac12 u^\\top P u + q^\\top u
\\quad \\text{s.t.} \\quad G u \\le h ,
$$

where only the rows with `mask == True` are active (a batch has a fixed number of
rows `m`; a problem with fewer constraints marks the rest inactive). Building a QP is
pure (see `safe_coverage.shield.constraints`); solving it is a backend's job
(`safe_coverage.shield.backends`), and any backend's answer can be checked the same
way with `QPProblem.primal_residual` and `QPProblem.objective`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["QPStatus", "QPProblem", "QPSolution", "NoSolutionFound", "rowdot", "rownorm", "true_first"]


def rowdot(G: Tensor, x: Tensor) -> Tensor:
    """`G x` per problem, `[B, m]` from `G [B, m, n]` and `x [B, n]`.

    For `n <= 2` (the shield's per-agent QPs) elementwise products: on CPU they
    cost a fraction of a batched matmul with such a tiny inner dimension, and a sum
    over a last dimension of size 2 is slower still. Larger `n`: a batched matmul.
    """
    if G.shape[-1] <= 2:
        out = G[..., 0] * x[:, None, 0]
        return out + G[..., 1] * x[:, None, 1] if G.shape[-1] == 2 else out
    return (G @ x.unsqueeze(-1)).squeeze(-1)


def rownorm(G: Tensor) -> Tensor:
    """`||G_r||` per row, `[B, m]` from `G [B, m, n]` (unrolled for `n <= 2`,
    where a reduction over the last dimension costs several times more)."""
    if G.shape[-1] <= 2:
        sq = G[..., 0] * G[..., 0]
        if G.shape[-1] == 2:
            sq = sq + G[..., 1] * G[..., 1]
        return sq.sqrt()
    return torch.linalg.vector_norm(G, dim=-1)


def true_first(mask: Tensor) -> Tensor:
    """Stable permutation `[B, m]` that moves each row's `True` entries to the front.

    `mask.gather(1, true_first(mask))` is `True` then `False`, both in their
    original order (what a stable sort of `~mask` gives), from one cumulative sum and
    one scatter.
    """
    m = mask.shape[-1]
    c = mask.to(torch.long).cumsum(-1)
    ar = torch.arange(m, device=mask.device).expand_as(c)
    target = torch.where(mask, c - 1, c[..., -1:] + ar - c)
    return torch.empty_like(c).scatter_(-1, target, ar)


class QPStatus(enum.IntEnum):
    """Per-problem outcome reported by a backend.

    `MAX_ITER`: the iteration cap stopped the solver; `TIME_LIMIT`: the call's wall-clock
    budget ran out before (or while) the problem was solved (`QPBackend.solve`'s
    `time_limit_s`). Only `SOLVED` answers are trusted.
    """

    SOLVED = 0
    INFEASIBLE = 1
    MAX_ITER = 2
    ERROR = 3
    TIME_LIMIT = 4


@dataclass
class QPProblem:
    """A batch of QPs `min 0.5 u'Pu + q'u  s.t.  G u <= h` (rows where `mask`).

    Args:
        P: `[B, n, n]` symmetric positive definite Hessians.
        q: `[B, n]` linear terms.
        G: `[B, m, n]` inequality matrices (`m` may be 0).
        h: `[B, m]` inequality bounds.
        mask: `[B, m]` bool, `True` where the row is active. `None` means all rows.

    All tensors share one dtype and device. Inactive rows are ignored by every backend
    and by the residuals; their values may be anything finite.
    """

    P: Tensor
    q: Tensor
    G: Tensor
    h: Tensor
    mask: Tensor | None = None

    def __post_init__(self) -> None:
        if self.P.dim() != 3 or self.P.shape[-1] != self.P.shape[-2]:
            raise ValueError(f"QPProblem.P must have shape [B, n, n], got {tuple(self.P.shape)}")
        B, n = self.P.shape[0], self.P.shape[-1]
        if self.q.shape != (B, n):
            raise ValueError(f"QPProblem.q must have shape [{B}, {n}], got {tuple(self.q.shape)}")
        if self.G.dim() != 3 or self.G.shape[0] != B or self.G.shape[-1] != n:
            raise ValueError(f"QPProblem.G must have shape [{B}, m, {n}], got {tuple(self.G.shape)}")
        m = self.G.shape[1]
        if self.h.shape != (B, m):
            raise ValueError(f"QPProblem.h must have shape [{B}, {m}], got {tuple(self.h.shape)}")
        if self.mask is None:
            self.mask = torch.ones(B, m, dtype=torch.bool, device=self.G.device)
        elif self.mask.shape != (B, m) or self.mask.dtype != torch.bool:
            raise ValueError(
                f"QPProblem.mask must be a bool tensor of shape [{B}, {m}], "
                f"got {self.mask.dtype} {tuple(self.mask.shape)}"
            )

    @classmethod
    def projection(
        cls, u_nominal: Tensor, G: Tensor, h: Tensor, mask: Tensor | None = None
    ) -> QPProblem:
        """The shield's QP: `min ||u - u_nominal||^2` (i.e. `P = I`, `q = -u_nominal`)."""
        B, n = u_nominal.shape
        P = torch.eye(n, dtype=u_nominal.dtype, device=u_nominal.device).expand(B, n, n)
        return cls(P=P, q=-u_nominal, G=G, h=h, mask=mask)

    @property
    def batch_size(self) -> int:
        return self.P.shape[0]

    @property
    def n_vars(self) -> int:
        return self.P.shape[-1]

    @property
    def n_constraints(self) -> int:
        return self.G.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self.P.dtype

    @property
    def device(self) -> torch.device:
        return self.P.device

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> QPProblem:
        def cv(t: Tensor) -> Tensor:
            return t.to(device=device, dtype=dtype if t.is_floating_point() else t.dtype)

        return QPProblem(cv(self.P), cv(self.q), cv(self.G), cv(self.h), cv(self.mask))

    def numpy64(self):
        """`(P, q, G, h, mask)` as float64 (bool for the mask) CPU NumPy arrays.

        The one conversion every native (NumPy-based) backend starts from.
        """
        f = lambda t: t.detach().to("cpu", torch.float64).numpy()  # noqa: E731
        return f(self.P), f(self.q), f(self.G), f(self.h), self.mask.detach().cpu().numpy()

    def objective(self, x: Tensor) -> Tensor:
        """`0.5 x'Px + q'x` per problem, `[B]`."""
        return 0.5 * torch.einsum("bi,bij,bj->b", x, self.P, x) + (self.q * x).sum(-1)

    def constraint_violation(self, x: Tensor) -> Tensor:
        """`max(G x - h, 0)` on active rows, `[B, m]` (zero on inactive rows)."""
        viol = (rowdot(self.G, x) - self.h).clamp_min(0.0)
        return torch.where(self.mask, viol, torch.zeros_like(viol))

    def primal_residual(self, x: Tensor) -> Tensor:
        """Largest violation of an active inequality per problem, `[B]` (0 if none)."""
        if self.n_constraints == 0:
            return torch.zeros(self.batch_size, dtype=x.dtype, device=x.device)
        return self.constraint_violation(x).amax(-1)

    def dual_residual(self, x: Tensor, z: Tensor) -> Tensor:
        """Stationarity residual `||P x + q + G' z||_inf` per problem, `[B]`."""
        z = torch.where(self.mask, z, torch.zeros_like(z))
        r = torch.einsum("bij,bj->bi", self.P, x) + self.q + torch.einsum("bmn,bm->bn", self.G, z)
        return r.abs().amax(-1)

    def __getitem__(self, index) -> QPProblem:
        """Sub-batch (`index` is anything that indexes dim 0)."""
        return QPProblem(self.P[index], self.q[index], self.G[index], self.h[index], self.mask[index])


@dataclass
class QPSolution:
    """What a backend returns for a `QPProblem`.

    Attributes:
        x: `[B, n]` primal solutions (finite everywhere; where `status` is not
            `SOLVED` the value is the backend's best effort and must not be trusted).
        status: `[B]` `int64` `QPStatus` codes.
        z: `[B, m]` multipliers of the inequalities (zeros if the backend has none).
        primal_residual: `[B]` largest active-row violation of `x`.
        solve_time: wall-clock seconds for the whole batch.
        backend: the backend's registry name.
    """

    x: Tensor
    status: Tensor
    z: Tensor | None = None
    primal_residual: Tensor | None = None
    solve_time: float = 0.0
    backend: str = ""
    info: dict = field(default_factory=dict)

    @property
    def solved(self) -> Tensor:
        """`[B]` bool, `True` where the backend reports an optimal solution."""
        return self.status == int(QPStatus.SOLVED)


class NoSolutionFound(RuntimeError):
    """Raised by strict callers when a QP could not be solved; carries the problem."""

    def __init__(self, problem: QPProblem, solution: QPSolution | None = None, message: str = ""):
        self.problem = problem
        self.solution = solution
        super().__init__(message or "QP solver found no solution")

r"""Stage 2 of the shield, **solve**: the projection QPs, by a strategy the backend owns.

The build stage hands over `Problems`: per problem

$$
\min_d \|d - \tilde d\|^2 \quad \text{s.t.} \quad g_r \cdot (d_{a_r} + s_r d_{b_r}) \le s_r^{slack},
\qquad d = u - u_{stop},
$$

`d = 0` (the stop action) feasible. *How* they are solved is a `SolveStrategy`, part of
the backend contract: `QPBackend.solve_strategy(mode, ...)` returns the backend's own
(the torch backend's planar working-set steps and its dual active set inside the
compiled build graph, the native backend's C kernel on the compact rows), or `None`,
and then the shield uses `ConstraintGeneration` over the backend's `solve`, which
serves every backend.

A strategy has two parts. `SolveStrategy.start` is pure and keeps every shape fixed:
with `CBFShield(compile=True)` it runs inside the build stage's compiled graph (its
first steps on every problem, no host sync). `SolveStrategy.solve` runs eagerly on
what `start` returned and finishes the problems still running. A strategy whose
`start` already answers most problems can let the certificate run inside the graph too
(`certifies_in_graph`); the step is certified again, eagerly, only where a problem was
continued outside the graph or an agent failed its check.
"""

from __future__ import annotations

import abc
import inspect
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from safe_coverage.shield.build import (
    INACTIVE,
    Problems,
    dense_rows,
    row_values,
    row_values_compact,
)
from safe_coverage.shield.qp import QPProblem, QPStatus, true_first

__all__ = [
    "SolveReport",
    "Solved",
    "SolveStrategy",
    "ConstraintGeneration",
    "slack_tolerance",
    "Warn",
]

#: `warn(kind, message)`: a warning, issued once per shield and kind.
Warn = Callable[[str, str], None]


@dataclass
class SolveReport:
    """What the solve stage reports (the `qp_*` entries of `ShieldOutput.info`).

    Attributes:
        n_qp: problems that needed a solve.
        qp_solves: problems passed to a solver, summed over the calls.
        qp_calls: solver calls (constraint generation makes several).
        qp_rows: the most rows one call saw.
        qp_unsolved: problems without a trusted answer.
        qp_timed_out: problems the time budget left unsolved (they get the stop action).
        solve_time: seconds inside the solver.
        qp_continued: in-graph strategies: problems solved further outside the graph
            (`None`: not an in-graph strategy).
    """

    n_qp: int = 0
    qp_solves: int = 0
    qp_calls: int = 0
    qp_rows: int = 0
    qp_unsolved: int = 0
    qp_timed_out: int = 0
    solve_time: float = 0.0
    qp_continued: int | None = None

    @classmethod
    def in_graph(cls, problems_need: Tensor, m: int, solved: Tensor, continued: int, t0: float):
        """The report of an in-graph strategy: every problem in one call of `m` rows."""
        n_qp = int(problems_need.sum())
        return cls(
            n_qp=n_qp,
            qp_solves=n_qp,
            qp_calls=1,
            qp_rows=m,
            qp_unsolved=int((~solved).sum()),
            solve_time=time.perf_counter() - t0,
            qp_continued=continued,
        )

    def as_info(self) -> dict[str, Any]:
        info = asdict(self)
        if self.qp_continued is None:
            del info["qp_continued"]
        return info


@dataclass
class Solved:
    """The solve stage's output over the `Q` problems.

    Attributes:
        action: `[Q, n, 2]` the answer (the nominal where no solve was needed).
        solved: `[Q]` bool, the answer is trusted (solved, or no solve was needed).
        report: the counts and times.
    """

    action: Tensor
    solved: Tensor
    report: SolveReport


def slack_tolerance(s: Tensor, feas_tol: float) -> Tensor:
    """`[Q]` feasibility tolerance of a strategy on unit rows with slack `s`.

    It scales with the feasible set around the stop action, `feas_tol (1 + max s)` over
    the active rows, not with the nominal (a nominal 1e6 away must not loosen it to 1e-3).
    """
    scale = s.new_ones(s.shape[0])
    if s.shape[-1]:
        scale = scale + torch.where(s < 0.5 * INACTIVE, s, 0.0).amax(-1)
    return feas_tol * scale


class SolveStrategy(abc.ABC):
    """How the solve stage solves the build stage's `Problems` (see the module docstring).

    Subclasses implement `solve`; an in-graph strategy also overrides `start` (and,
    with `certifies_in_graph`, `answer`).
    """

    #: The certificate may run inside the compiled build graph on `answer(start)`.
    certifies_in_graph: ClassVar[bool] = False

    def applies(self, n_problems: int) -> bool:
        """Whether this strategy serves a step of `n_problems` problems (else the shield's
        generic `ConstraintGeneration` does). Default: always."""
        return True

    def start(self, problems: Problems, *, in_graph: bool) -> Any:
        """The pure, fixed-shape part (`in_graph`: inside the compiled build graph).

        Returns what `solve` takes. Default: the problems themselves.
        """
        return problems

    def answer(self, start: Any) -> tuple[Tensor, Tensor]:
        """`(action [Q, n, 2], solved [Q])` of `start` (for the in-graph certificate)."""
        raise NotImplementedError(f"{type(self).__name__} does not certify in the graph")

    @abc.abstractmethod
    def solve(self, start: Any, warn: Warn) -> Solved:
        """Finish the solves (eager). Never raises on numerical trouble: a problem
        without an answer gets the stop action and `solved = False`."""


class ConstraintGeneration(SolveStrategy):
    """Any backend's `solve` on the rows that matter (exact for the QP).

    First only the kept rows the nominal violates, then every kept row the answer
    violates, re-solving those problems; after `rounds` rounds the rest get every kept
    row. A sub-problem's optimum that satisfies all rows is the full problem's optimum
    (its feasible set is larger). Rows are compacted per call (active rows first).

    Args:
        backend: an object with `.solve(QPProblem) -> QPSolution`.
        name: the backend's name, for warnings.

    Keyword Args:
        rounds: rounds of constraint generation (`0`: every kept row at once).
        tightening: the rows' tightening; an answer's miss below it is left to the
            certificate.
        time_limit_s: the wall-clock budget of one `solve` (all its rounds), `None`:
            none. Each backend call gets what is left of it (`QPBackend.solve`'s
            `time_limit_s`, where the backend's `solve` takes that keyword; else the
            budget is checked between calls); a problem left unsolved for want of time
            (`QPStatus.TIME_LIMIT`, or not reached) gets the stop action and is not
            trusted, so the certificate flags it.
    """

    def __init__(
        self,
        backend: Any,
        name: str,
        *,
        rounds: int,
        tightening: float,
        time_limit_s: float | None = None,
    ) -> None:
        self.backend = backend
        self.name = name
        self.rounds = rounds
        self.tightening = tightening
        self.time_limit_s = time_limit_s
        self._takes_budget = _takes_keyword(backend.solve, "time_limit_s")

    def solve(self, problems: Problems, warn: Warn) -> Solved:
        p = problems
        ia, ib, sb = p.ia, p.ib, p.sb
        Q = p.nominal.shape[0]
        u_qp = p.nominal.clone()
        solved = torch.ones(Q, dtype=torch.bool, device=u_qp.device)
        idx = p.need.nonzero().squeeze(-1)
        n_qp = int(idx.numel())
        if n_qp == 0:
            return Solved(u_qp, solved, SolveReport())
        g, s, keep, work, un, us = (
            t.index_select(0, idx) for t in (p.g, p.s, p.keep, p.work, p.nominal, p.stop)
        )
        n_calls, n_solved, t_solve, m_seen = 0, 0, 0.0, 0
        deadline = math.inf if self.time_limit_s is None else time.perf_counter() + self.time_limit_s
        timed_out = torch.zeros(Q, dtype=torch.bool, device=u_qp.device)
        for round_ in range(self.rounds + 1):
            last = round_ == self.rounds
            x, status, dt_solve, m_used = self._solve_subset(
                un, us, g, s, ia, ib, sb, keep if last else work, warn, deadline
            )
            n_calls += 1
            n_solved += int(idx.numel())
            t_solve += dt_solve
            m_seen = max(m_seen, m_used)
            late = status == int(QPStatus.TIME_LIMIT)
            good = torch.isfinite(x.reshape(x.shape[0], -1).sum(-1)) & ~late
            x = torch.where(good.view(-1, 1, 1), x, us)
            ok = (status == int(QPStatus.SOLVED)) & good
            timed_out.index_copy_(0, idx, late)
            u_qp.index_copy_(0, idx, x)
            solved.index_copy_(0, idx, ok)
            if last:
                break
            # rows the answer violates (against the untightened slack: tolerance-level
            # misses are left to the certificate)
            vals = row_values(g, ia, ib, sb, x - us)
            missed = keep & ~work & (vals > s + self.tightening)
            sel = (ok & missed.any(-1)).nonzero().squeeze(-1)
            if sel.numel() == 0:
                break
            work = work | missed
            idx, g, s, keep, work, un, us = (
                t.index_select(0, sel) for t in (idx, g, s, keep, work, un, us)
            )
        report = SolveReport(
            n_qp=n_qp,
            qp_solves=n_solved,
            qp_calls=n_calls,
            qp_rows=m_seen,
            qp_unsolved=int((~solved).sum()),
            qp_timed_out=int(timed_out.sum()),
            solve_time=t_solve,
        )
        if report.qp_timed_out:
            warn(
                "time_limit",
                f"CBFShield: the QP stage ran out of its time budget (time_limit_s="
                f"{self.time_limit_s}) with backend {self.name!r}; {report.qp_timed_out} of "
                f"{n_qp} problems took the stop action (flagged shield_fallback). Raise "
                "time_limit_s, or pass None for no budget (warned once per shield)",
            )
        return Solved(u_qp, solved, report)

    def _solve_subset(self, u_nom, u_stop, g, s, ia, ib, sb, rows, warn: Warn, deadline: float):
        """Solve the problems `u_nom [q, n, 2]` with the row mask `rows [q, m]` (compacted),
        within what is left before `deadline` (`time.perf_counter()`).

        Returns `(x [q, n, 2], status [q], seconds, rows used)`.
        """
        q, n_agents = u_nom.shape[:2]
        m = rows.shape[1]
        m_max = max(int(rows.sum(-1).max()), 1) if m else 1
        if m == 0:
            gs, ss, ks = g.new_zeros(q, 1, 2), s.new_ones(q, 1), rows.new_zeros(q, 1)
            ia_s = ib_s = ia.new_zeros(q, 1)
            sb_s = sb.new_zeros(q, 1)
        else:
            # the active rows first (their order within a problem is irrelevant)
            order = true_first(rows)[:, :m_max]
            ks = rows.gather(1, order)
            gs = g.gather(1, order.unsqueeze(-1).expand(-1, -1, 2))
            ss = s.gather(1, order)
            if n_agents == 1:  # per-agent problems: the layout is trivial
                ia_s = ib_s = sb_s = order
            else:
                ia_s, ib_s, sb_s = ia[order], ib[order], sb[order]
        h = ss + row_values_compact(gs, ia_s, ib_s, sb_s, u_stop)
        h = torch.where(ks, h, torch.ones_like(h))
        G = dense_rows(gs, ia_s, ib_s, sb_s, n_agents)
        problem = QPProblem.projection(u_nom.reshape(q, 2 * n_agents), G, h, ks)
        t0 = time.perf_counter()
        left = deadline - t0
        if left <= 0:  # nothing left of the budget: not attempted
            status = torch.full((q,), int(QPStatus.TIME_LIMIT), dtype=torch.long, device=u_nom.device)
            return u_stop.clone(), status, 0.0, m_max
        budget = {"time_limit_s": left} if self._takes_budget and math.isfinite(left) else {}
        try:
            sol = self.backend.solve(problem, **budget)
            x = sol.x.to(dtype=u_nom.dtype, device=u_nom.device).reshape(q, n_agents, 2)
            status = sol.status.to(u_nom.device).reshape(-1)
        except Exception as err:  # never raise mid-rollout: fall back to the stop action
            warn(
                "backend",
                f"CBFShield: QP backend {self.name!r} raised {type(err).__name__}: {err}; "
                "using the stop action for these steps (warned once per shield)",
            )
            x = u_stop.clone()
            status = torch.full((q,), int(QPStatus.ERROR), dtype=torch.long, device=u_nom.device)
        return x, status, time.perf_counter() - t0, m_max


def _takes_keyword(fn: Callable[..., Any], name: str) -> bool:
    """Whether `fn` accepts the keyword argument `name` (by name or `**kwargs`)."""
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(
        (p.name == name and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD))
        or p.kind == p.VAR_KEYWORD
        for p in params
    )

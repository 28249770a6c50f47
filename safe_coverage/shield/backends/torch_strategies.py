"""The torch backend's solve strategies for the CBF shield (`TorchBackend.solve_strategy`).

- `PlanarStrategy` (decentralized, `method` `"auto"` or `"planar"`): the planar
  working-set method (`kernels.planar`) on the per-agent problems. Compiled, its first
  steps run inside the build graph and the certificate follows there; the few
  problems still running continue outside it (eager: every step outside).
- `ActiveSetInGraph` (joint, `compile=True`, `method` `"auto"` or `"active-set"`,
  float64): the first steps of the dual active set (`kernels.active_set`) on every
  problem inside the build graph, at fixed shapes; a problem they leave running is
  solved again, eagerly, from the start.

Both solve the problems in stop-action form, $\\min |d - d_{nom}|^2$ s.t. $G d \\le s$,
with unit rows and $s \\ge 0$ (inactive rows at $+10^{300}$, never the most violated),
so $d = 0$ is feasible and the methods apply as they are.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from safe_coverage.shield.backends.kernels.active_set import das_init, das_step, dual_active_set
from safe_coverage.shield.backends.kernels.planar import (
    PlanarState,
    planar_init,
    planar_run,
    planar_step,
)
from safe_coverage.shield.build import INACTIVE, Problems
from safe_coverage.shield.qp import QPStatus
from safe_coverage.shield.solve import Solved, SolveReport, SolveStrategy, Warn, slack_tolerance

__all__ = ["PlanarStrategy", "PlanarStart", "ActiveSetInGraph", "ActiveSetStart"]


def _feas_tol(backend: Any) -> float:
    ft = backend.settings["feas_tol"]
    return 1e-9 if ft is None else float(ft)


@dataclass
class PlanarStart:
    """What `PlanarStrategy.start` hands on (`Q` problems, `m` rows)."""

    nominal: Tensor  #: `[Q, 1, 2]`
    stop: Tensor  #: `[Q, 1, 2]`
    g: Tensor  #: `[Q, m, 2]` unit rows
    s: Tensor  #: `[Q, m]` slack
    need: Tensor  #: `[Q]` problems to solve
    y0: Tensor  #: `[Q, 2]` the nominal in stop-action form
    tol: Tensor  #: `[Q]` feasibility tolerance
    steps: PlanarState  #: the working-set state after the steps taken
    taken: int  #: steps taken so far
    running: Tensor  #: `[Q]` still running
    action: Tensor  #: `[Q, 1, 2]` the current answer (the nominal where no solve was needed)
    solved: Tensor  #: `[Q]`


class PlanarStrategy(SolveStrategy):
    """The planar working-set method on the decentralized shield's per-agent problems.

    Args:
        backend: the `TorchBackend` (its `method`, `feas_tol`, `max_iter`).
        compile: the shield compiles its build stage (then the first `graph_steps`
            steps and the certificate run in that graph).
    """

    certifies_in_graph = True

    #: Working-set steps inside the compiled graph (the shield's problems end after a
    #: handful; the rest continue outside it).
    graph_steps = 5
    #: Eager, `method="auto"` runs the planar steps from this many problems on; below,
    #: the backend's enumeration (through constraint generation) is faster.
    eager_min = 1024

    def __init__(self, backend: Any, *, compile: bool) -> None:
        self.backend = backend
        self.compile = compile
        self.feas_tol = _feas_tol(backend)

    def applies(self, n_problems: int) -> bool:
        forced = self.backend.settings["method"] == "planar"
        return forced or self.compile or n_problems >= self.eager_min

    def _cap(self, s: Tensor) -> int:
        return self.backend.settings["max_iter"] or 2 * s.shape[-1] + 4

    def start(self, problems: Problems, *, in_graph: bool) -> PlanarStart:
        p = problems
        g, s = p.g, p.s
        y0 = (p.nominal - p.stop)[:, 0]
        tol = slack_tolerance(s, self.feas_tol)
        st = planar_init(y0)
        taken = min(self.graph_steps, self._cap(s)) if in_graph and s.shape[-1] else 0
        for k in range(taken):
            st = planar_step(y0, g, s, tol, st, k == 0)
        running, action, solved = self._answer(p.nominal, p.stop, p.need, s, st)
        return PlanarStart(
            p.nominal, p.stop, g, s, p.need, y0, tol, st, taken, running, action, solved
        )

    @staticmethod
    def _answer(nominal, stop, need, s, st: PlanarState) -> tuple[Tensor, Tensor, Tensor]:
        """`(running, action, solved)` of a planar state."""
        done = st[5] | (s.shape[-1] == 0)
        ok = done & ~st[6]
        action = torch.where(need.view(-1, 1, 1), stop + st[0].unsqueeze(1), nominal)
        return need & ~done & ~st[6], action, ok | ~need

    def answer(self, start: PlanarStart) -> tuple[Tensor, Tensor]:
        return start.action, start.solved

    def solve(self, start: PlanarStart, warn: Warn) -> Solved:
        """Continue the solves still running (eager, on those problems only)."""
        t0 = time.perf_counter()
        action, solved = start.action, start.solved
        idx = start.running.nonzero().squeeze(-1)
        n_cont = int(idx.numel())
        cap = self._cap(start.s)
        if n_cont and cap > start.taken:
            st = start.steps
            sub = tuple(t.index_select(0, idx) for t in st)
            args = tuple(t.index_select(0, idx) for t in (start.y0, start.g, start.s, start.tol))
            # eager steps: the continued batch changes size every call, and a compiled
            # kernel would recompile for small sizes (seconds each)
            sub, _ = planar_run(*args, sub, cap - start.taken, first=start.taken == 0)
            st = tuple(t.index_copy(0, idx, u) for t, u in zip(st, sub))
            _, action, solved = self._answer(start.nominal, start.stop, start.need, start.s, st)
        report = SolveReport.in_graph(start.need, int(start.s.shape[-1]), solved, n_cont, t0)
        return Solved(action, solved, report)


@dataclass
class ActiveSetStart:
    """What `ActiveSetInGraph.start` hands on (`Q` problems over `n = 2N` inputs)."""

    nominal: Tensor  #: `[Q, N, 2]`
    stop: Tensor  #: `[Q, N, 2]`
    s: Tensor  #: `[Q, m]` slack
    need: Tensor  #: `[Q]`
    A: Tensor  #: `[Q, m, n]` the dense unit rows
    y0: Tensor  #: `[Q, n]` the nominal in stop-action form
    y: Tensor  #: `[Q, n]` the current point
    code: Tensor  #: `[Q]` `QPStatus` codes (`MAX_ITER`: still running)


class ActiveSetInGraph(SolveStrategy):
    """The first dual active-set steps of the joint QPs inside the compiled build graph.

    Args:
        backend: the `TorchBackend` (its `feas_tol`, `max_iter`).
    """

    certifies_in_graph = False

    #: Steps inside the graph for batches up to 256 problems, and above (a problem left
    #: over is solved again outside the graph).
    graph_steps = (16, 12)

    def __init__(self, backend: Any) -> None:
        self.backend = backend
        self.feas_tol = _feas_tol(backend)

    def start(self, problems: Problems, *, in_graph: bool) -> ActiveSetStart:
        p = problems
        s = p.s
        Q, m = s.shape
        n = 2 * p.nominal.shape[1]
        A = p.dense()
        y0 = (p.nominal - p.stop).reshape(Q, n)
        tol = slack_tolerance(s, self.feas_tol)
        y, S, M, used, slot_row, u, active, pp, up, code = das_init(y0, s.new_zeros(Q, m).bool())
        running = p.need
        steps = self.graph_steps[0 if Q <= 256 else 1] if m and in_graph else 0
        for _ in range(steps):
            y, S, M, used, slot_row, u, active, pp, up, code, running = das_step(
                A, s, tol, y, S, M, used, slot_row, u, active, pp, up, code, running, 1e-10
            )
        return ActiveSetStart(p.nominal, p.stop, s, p.need, A, y0, y, code)

    def solve(self, start: ActiveSetStart, warn: Warn) -> Solved:
        """Solve the problems the graph's steps left running (eager, from the start)."""
        t0 = time.perf_counter()
        need, y, code = start.need, start.y, start.code
        m = start.s.shape[-1]
        if m == 0:
            code = torch.full_like(code, int(QPStatus.SOLVED))
        idx = (need & (code == int(QPStatus.MAX_ITER))).nonzero().squeeze(-1)
        n_cont = int(idx.numel())
        if n_cont:
            s = start.s.index_select(0, idx)
            act = s < 0.5 * INACTIVE
            A = torch.where(act.unsqueeze(-1), start.A.index_select(0, idx), 0.0)
            b = torch.where(act, s, 1.0)
            # eager steps: the batch changes size every call (a compiled kernel would
            # recompile for small sizes)
            ys, _, status, _ = dual_active_set(
                start.y0.index_select(0, idx),
                A,
                b,
                max_iter=self.backend.settings["max_iter"],
                feas_tol=self.backend.settings["feas_tol"],
            )
            y = y.index_copy(0, idx, ys)
            code = code.index_copy(0, idx, status)
        action = torch.where(need.view(-1, 1, 1), start.stop + y.view_as(start.stop), start.nominal)
        solved = (code == int(QPStatus.SOLVED)) | ~need
        return Solved(action, solved, SolveReport.in_graph(need, m, solved, n_cont, t0))

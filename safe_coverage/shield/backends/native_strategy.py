"""The native backend's solve strategy for the joint CBF shield (`NativeBackend.solve_strategy`).

The C kernel (`native_compact`) solves the joint QPs on the shield's compact rows,
$g_r \\cdot (d_{a_r} + s_r d_{b_r}) \\le s_r$ over $d = u - u_{stop}$, which are never
made dense, and runs each problem to its own end (no lock-step batch).
"""

from __future__ import annotations

import time
from typing import Any

import torch

from safe_coverage.shield.backends import native
from safe_coverage.shield.build import Problems
from safe_coverage.shield.qp import QPStatus
from safe_coverage.shield.solve import Solved, SolveReport, SolveStrategy, Warn, slack_tolerance

__all__ = ["NativeCompact"]


class NativeCompact(SolveStrategy):
    """The joint QPs that need a solve, by the native kernel on the compact rows.

    Args:
        backend: the `NativeBackend` (its `feas_tol`, `max_iter`, `threads`).
        n_agents: the shield's `N`; the kernel takes `2 N <= native.NMAX` inputs.

    Raises:
        ValueError: if `2 * n_agents` exceeds the kernel's limit.
    """

    def __init__(self, backend: Any, *, n_agents: int) -> None:
        if 2 * n_agents > native.NMAX:
            raise ValueError(
                f"CBFShield: backend='native' solves the joint QP over 2 * n_agents inputs, at "
                f"most {native.NMAX} (n_agents <= {native.NMAX // 2}); got n_agents={n_agents}"
            )
        self.backend = backend
        ft = backend.settings["feas_tol"]
        self.feas_tol = 1e-9 if ft is None else float(ft)

    def solve(self, problems: Problems, warn: Warn) -> Solved:
        t0 = time.perf_counter()
        p = problems
        Q, N = p.nominal.shape[:2]
        idx = p.need.nonzero().squeeze(-1)
        action = p.nominal.clone()
        solved = torch.ones(Q, dtype=torch.bool, device=action.device)
        if idx.numel():
            si = p.s.index_select(0, idx)
            us = p.stop.index_select(0, idx)
            try:
                d, status, _ = native.native_compact(
                    (p.nominal.index_select(0, idx) - us).reshape(-1, 2 * N),
                    p.g.index_select(0, idx),
                    si,
                    p.ia,
                    p.ib,
                    p.sb,
                    slack_tolerance(si, self.feas_tol),
                    max_iter=self.backend.settings["max_iter"],
                    threads=self.backend.settings["threads"],
                )
                ok = status == int(QPStatus.SOLVED)
                x = us + d.view(-1, N, 2)
            except Exception as err:  # never raise mid-rollout: the stop action, flagged
                warn(
                    "backend",
                    f"CBFShield: the native kernel raised {type(err).__name__}: {err}; using the "
                    "stop action for these steps (warned once per shield)",
                )
                x, ok = us, torch.zeros_like(idx, dtype=torch.bool)
            action.index_copy_(0, idx, x)
            solved.index_copy_(0, idx, ok)
        return Solved(
            action, solved, SolveReport.in_graph(p.need, int(p.s.shape[-1]), solved, 0, t0)
        )

"""`proxqp-batch`: ProxQP's native parallel batch, `proxqp.dense.solve_in_parallel`.

Same method as the `proxqp` backend (Bambade et al., "PROX-QP: Yet another quadratic
programming solver for robotics and beyond", RSS 2022), but the batch is handed to
proxsuite at once: the QPs are set up in a `proxsuite.proxqp.dense.BatchQP`
(one `init` per QP, inactive rows dropped) and solved by proxsuite's OpenMP loop,
which releases the GIL. Only the setup and the read-back are Python loops.

Under a wall-clock budget (`QPBackend.solve(problem, time_limit_s=...)`) the batch is set
up and solved in chunks of `CHUNK_PER_THREAD` problems per native thread, with the clock
checked before each chunk (ProxQP has no time limit of its own): the chunks not reached
are `TIME_LIMIT`, and a call overruns the budget by at most one chunk's iteration-capped
work. Without a budget the batch is one native call.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import torch

from safe_coverage.shield.backends.base import QPBackend, RawSolution
from safe_coverage.shield.backends.qpsolvers_backend import (
    PROXQP_CAPS,
    PROXQP_SETTINGS,
    ProxQPBackend,
    _best_effort,
    _count,
    _unconstrained,
    proxqp_dense_qp,
    proxqp_status,
)
from safe_coverage.shield.qp import QPProblem, QPStatus

__all__ = ["ProxQPBatchBackend", "CHUNK_PER_THREAD"]

#: Problems per native thread in one `solve_in_parallel` call under a time budget.
CHUNK_PER_THREAD = 4


class ProxQPBatchBackend(QPBackend):
    """ProxQP (dense) solving the whole batch in parallel native threads.

    Args:
        **settings: the `proxqp` backend's settings (`eps_abs`, `eps_rel`,
            `eps_primal_inf`, `eps_dual_inf`, `check_duality_gap`,
            `eps_duality_gap_abs`, `eps_duality_gap_rel`, `max_iter`,
            `initial_guess`, with the same defaults and reasons, and any other
            `proxqp.dense.QP.settings` attribute) plus `num_threads` (native threads;
            `None`: `torch.get_num_threads()`).

    Examples:
        >>> from safe_coverage.shield.backends import get_backend
        >>> get_backend("proxqp-batch", num_threads=1).settings["eps_primal_inf"]
        1e-12
    """

    name = "proxqp-batch"
    batched = True
    default_settings: ClassVar[dict[str, Any]] = {**PROXQP_SETTINGS, "num_threads": None}
    iteration_caps: ClassVar[dict[str, bool]] = PROXQP_CAPS

    @classmethod
    def valid_settings(cls) -> frozenset[str]:
        return frozenset(cls.default_settings) | ProxQPBackend.native_settings()

    @classmethod
    def check_available(cls) -> None:
        import proxsuite

        dense = proxsuite.proxqp.dense
        for attr in ("BatchQP", "solve_in_parallel"):
            if not hasattr(dense, attr):
                raise ImportError(f"proxsuite.proxqp.dense has no {attr} (proxsuite too old?)")

    def _solve(self, problem: QPProblem) -> RawSolution:
        B, n, m = problem.batch_size, problem.n_vars, problem.n_constraints
        P, q, G, h, mask = problem.numpy64()
        x = np.zeros((B, n))
        z = np.zeros((B, m))
        status = np.full(B, int(QPStatus.ERROR), dtype=np.int64)
        todo: list[int] = []
        for b in range(B):
            if mask[b].any():
                todo.append(b)
                continue
            xb = _unconstrained(P[b], q[b])
            if xb is not None:
                x[b], status[b] = xb, int(QPStatus.SOLVED)
        threads = int(self.settings["num_threads"] or torch.get_num_threads())
        budget = math.isfinite(self.time_left())
        chunk = CHUNK_PER_THREAD * threads if budget else max(len(todo), 1)
        for start in range(0, len(todo), chunk):
            part = todo[start : start + chunk]
            if budget and self.time_left() <= 0:  # the budget is spent: the rest is not attempted
                for b in todo[start:]:
                    x[b], status[b] = _best_effort(P[b], q[b], n), int(QPStatus.TIME_LIMIT)
                break
            self._solve_chunk(part, P, q, G, h, mask, threads, x, z, status)
        dev = problem.device
        return RawSolution(
            x=torch.from_numpy(x).to(dev, problem.dtype),
            status=torch.from_numpy(status).to(dev),
            z=torch.from_numpy(z).to(dev, problem.dtype),
            info={"native_batch": True, "timed_out": _count(status, QPStatus.TIME_LIMIT)},
        )

    def _solve_chunk(self, part, P, q, G, h, mask, threads, x, z, status) -> None:
        """Set up the problems `part` in one `BatchQP`, solve them in parallel, read back."""
        import proxsuite

        proxqp = proxsuite.proxqp
        n = P.shape[-1]
        settings = {k: v for k, v in self.settings.items() if k != "num_threads"}
        batch = proxqp.dense.BatchQP(len(part))
        for b in part:
            rows = mask[b]
            Gb, hb = G[b][rows], h[b][rows]
            proxqp_dense_qp(
                P[b], q[b], Gb, hb, settings, qp=batch.init_qp_in_place(n, 0, Gb.shape[0])
            )
        proxqp.dense.solve_in_parallel(batch, num_threads=threads)
        for k, b in enumerate(part):
            rows = mask[b]
            res = batch.get(k).results
            st = proxqp_status(res)
            status[b] = int(st)
            xb = np.asarray(res.x, dtype=np.float64)
            if xb.shape == (n,) and np.isfinite(xb).all():
                x[b] = xb
            else:
                x[b] = _best_effort(P[b], q[b], n)
                if st == QPStatus.SOLVED:
                    status[b] = int(QPStatus.ERROR)
            zb = np.asarray(res.z, dtype=np.float64)
            if zb.shape == (rows.sum(),):
                z[b, rows] = zb

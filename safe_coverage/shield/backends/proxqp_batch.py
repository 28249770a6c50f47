"""`proxqp-batch`: ProxQP's native parallel batch, `proxqp.dense.solve_in_parallel`.

Same method as the `proxqp` backend (Bambade et al., "PROX-QP: Yet another quadratic
programming solver for robotics and beyond", RSS 2022), but the batch is handed to
proxsuite at once: the QPs are set up in a `proxsuite.proxqp.dense.BatchQP`
(one `init` per QP, inactive rows dropped) and solved by proxsuite's OpenMP loop,
which releases the GIL. Only the setup and the read-back are Python loops.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch

from safe_coverage.shield.backends.base import QPBackend, RawSolution
from safe_coverage.shield.backends.qpsolvers_backend import (
    PROXQP_SETTINGS,
    ProxQPBackend,
    _best_effort,
    _unconstrained,
    proxqp_dense_qp,
    proxqp_status,
)
from safe_coverage.shield.qp import QPProblem, QPStatus

__all__ = ["ProxQPBatchBackend"]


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
        import proxsuite

        proxqp = proxsuite.proxqp
        B, n, m = problem.batch_size, problem.n_vars, problem.n_constraints
        P, q, G, h, mask = problem.numpy64()
        x = np.zeros((B, n))
        z = np.zeros((B, m))
        status = np.full(B, int(QPStatus.ERROR), dtype=np.int64)

        batch = proxqp.dense.BatchQP(B)
        slots: list[tuple[int, np.ndarray]] = []  # (problem index, its active rows)
        for b in range(B):
            rows = mask[b]
            if not rows.any():
                xb = _unconstrained(P[b], q[b])
                if xb is not None:
                    x[b], status[b] = xb, int(QPStatus.SOLVED)
                continue
            Gb, hb = G[b][rows], h[b][rows]
            settings = {k: v for k, v in self.settings.items() if k != "num_threads"}
            proxqp_dense_qp(
                P[b], q[b], Gb, hb, settings, qp=batch.init_qp_in_place(n, 0, Gb.shape[0])
            )
            slots.append((b, rows))
        if slots:
            threads = self.settings["num_threads"] or torch.get_num_threads()
            proxqp.dense.solve_in_parallel(batch, num_threads=int(threads))
        for k, (b, rows) in enumerate(slots):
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
        dev = problem.device
        return RawSolution(
            x=torch.from_numpy(x).to(dev, problem.dtype),
            status=torch.from_numpy(status).to(dev),
            z=torch.from_numpy(z).to(dev, problem.dtype),
            info={"native_batch": True},
        )

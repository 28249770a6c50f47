"""The dual active-set method (Goldfarb-Idnani) for batched projections, any `n`.

The torch backend's `method="active-set"` (and `"auto"` above two variables), and what
the joint shield runs in its compiled build graph (`das_init`, `das_step`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from safe_coverage.shield.backends.kernels.projection import default_tol, unit_rows
from safe_coverage.shield.qp import QPStatus, rowdot

__all__ = ["das_init", "das_step", "dual_active_set"]

_SOLVED, _INFEASIBLE, _MAX_ITER, _ERROR = (
    int(s) for s in (QPStatus.SOLVED, QPStatus.INFEASIBLE, QPStatus.MAX_ITER, QPStatus.ERROR)
)


def das_init(y0: Tensor, blocked: Tensor) -> tuple[Tensor, ...]:
    """The start of `dual_active_set` for `y0 [L, n]` (nothing active).

    `blocked [L, m]`: rows never to pick (zero rows). Returns
    `(y, S, M, used, slot_row, u, active, p, up, code)`, the state `das_step` steps.
    """
    L, n = y0.shape
    dtype, dev = y0.dtype, y0.device
    S = torch.zeros(L, n, n, dtype=dtype, device=dev)  # active rows, one per slot
    M = torch.eye(n, dtype=dtype, device=dev).expand(L, n, n) + 0.0  # (S S' + I_free)^-1
    used = torch.zeros(L, n, dtype=torch.bool, device=dev)
    slot_row = torch.zeros(L, n, dtype=torch.long, device=dev)
    u = torch.zeros(L, n, dtype=dtype, device=dev)
    active = blocked.clone()  # rows not to pick: zero rows and the active ones
    p = torch.full((L,), -1, dtype=torch.long, device=dev)  # row being added (-1: none)
    up = torch.zeros(L, dtype=dtype, device=dev)
    code = torch.full((L,), _MAX_ITER, dtype=torch.long, device=dev)
    return y0.clone(), S, M, used, slot_row, u, active, p, up, code


def das_step(
    Aw: Tensor,
    bw: Tensor,
    tw: Tensor,
    y: Tensor,
    S: Tensor,
    M: Tensor,
    used: Tensor,
    slot_row: Tensor,
    u: Tensor,
    active: Tensor,
    p: Tensor,
    up: Tensor,
    code: Tensor,
    running: Tensor,
    lin_tol: float,
) -> tuple[Tensor, ...]:
    """One step of `dual_active_set` for every problem (`running` ones move).

    Returns the updated `(y, S, M, used, slot_row, u, active, p, up, code, running)`.
    """
    L, m, n = Aw.shape
    dtype, dev = y.dtype, y.device
    slots = torch.arange(n, device=dev)
    row_ids = torch.arange(m, device=dev)
    # pick the most violated row where no row is being added
    r = torch.where(active, -math.inf, rowdot(Aw, y) - bw)
    vmax, pnew = r.max(-1)
    pick = p < 0
    converged = running & pick & (vmax <= tw)
    p = torch.where(pick, pnew, p)
    up = torch.where(pick, 0.0, up)
    a = Aw.gather(1, p.view(L, 1, 1).expand(L, 1, n)).squeeze(1)  # [L, n]
    # r = K^-1 S a with K = S S' + I_free (M = K^-1 is kept up to date), z = a - S' r
    rs = torch.where(used, rowdot(M, rowdot(S, a)), 0.0)
    z = a - (rs.unsqueeze(1) @ S).squeeze(1)
    zz = rowdot(z.unsqueeze(1), a).squeeze(1)
    indep = zz > lin_tol
    viol_p = rowdot(a.unsqueeze(1), y).squeeze(1) - bw.gather(1, p.unsqueeze(-1)).squeeze(-1)
    t1 = torch.where(indep, viol_p.clamp_min(0.0) / torch.where(indep, zz, 1.0), math.inf)
    shrink = used & (rs > lin_tol)
    ratio = torch.where(shrink, u / torch.where(shrink, rs, 1.0), math.inf)
    t2, k = ratio.min(-1)
    add = indep & (t1 <= t2) & (~used).any(-1)
    t = torch.where(add, t1, t2)
    live = running & ~converged
    infeasible = live & ~add & torch.isinf(t2)  # a_p: a non-positive combination of S
    error = live & torch.isnan(t)  # broken data
    move = live & ~infeasible & ~error
    add = add & move
    drop = move & ~add
    t = torch.where(move, t, 0.0)
    y = y - t.unsqueeze(-1) * z
    u = u - t.unsqueeze(-1) * rs
    up = up + t
    # add p to the first free slot; drop slot k
    put = (slots == (~used).to(torch.uint8).argmax(-1, keepdim=True)) & add.unsqueeze(-1)
    out = (slots == k.unsqueeze(-1)) & drop.unsqueeze(-1)
    # M: bordering on add (w = r - e_free, scaled 1/|z|^2), Schur complement on drop
    # (w = column k of M, scaled -1/M_kk): M += c w w' + diag(e_out - e_put)
    e_put, e_out = put.to(dtype), out.to(dtype)
    col = M.gather(2, k.view(L, 1, 1).expand(L, n, 1)).squeeze(-1)  # column k of M
    w = torch.where(add.unsqueeze(-1), rs - e_put, col)
    mkk = col.gather(1, k.unsqueeze(-1)).squeeze(-1)
    c = torch.where(add, 1.0 / torch.where(add, zz, 1.0), -1.0 / torch.where(drop, mkk, 1.0))
    c = torch.where(add | drop, c, 0.0).view(L, 1, 1)
    M = M + c * (w.unsqueeze(-1) * w.unsqueeze(-2)) + torch.diag_embed(e_out - e_put)
    S = torch.where(put.unsqueeze(-1), a.unsqueeze(1), torch.where(out.unsqueeze(-1), 0.0, S))
    u = torch.where(put, up.unsqueeze(-1), torch.where(out, 0.0, u))
    row_k = slot_row.gather(1, k.unsqueeze(-1)).squeeze(-1)
    used = (used | put) & ~out
    slot_row = torch.where(put, p.unsqueeze(-1), slot_row)
    rows_in = (row_ids == p.unsqueeze(-1)) & add.unsqueeze(-1)
    rows_out = (row_ids == row_k.unsqueeze(-1)) & drop.unsqueeze(-1)
    active = (active | rows_in) & ~rows_out
    p = torch.where(add, -1, p)
    up = torch.where(add, 0.0, up)
    code = torch.where(converged, _SOLVED, code)
    code = torch.where(infeasible, _INFEASIBLE, torch.where(error, _ERROR, code))
    return y, S, M, used, slot_row, u, active, p, up, code, move


def dual_active_set(
    y0: Tensor,
    A: Tensor,
    b: Tensor,
    *,
    max_iter: int | None = None,
    feas_tol: float | None = None,
    step_fn: Callable[..., tuple[Tensor, ...]] | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Batched exact projection `argmin_y |y - y0|^2 s.t. A y <= b` for any `n`.

    The dual active-set method of Goldfarb and Idnani (1983) for `P = I`: it starts
    at the unconstrained optimum `y0` (dual feasible, no active row) and repeatedly
    takes the most violated row `p` and raises its multiplier, moving
    `y <- y - t z` along `z`, the part of `a_p` orthogonal to the active rows,
    while the active multipliers change as `u <- u - t r` with
    `(S S') r = S a_p` (`S`: the active rows). The step is the smaller of the one
    that satisfies row `p` (then `p` joins the active set) and the one that drives
    an active multiplier to zero (that row leaves, and the step continues). Every step
    keeps `y` the exact projection onto the active rows with `u >= 0` and raises
    the dual objective, so the method ends, after about twice as many steps as rows
    are active at the optimum, exactly (up to round-off) at the KKT point; a row
    `p` that is a non-positive combination of the active rows proves the problem
    infeasible. At most `n` rows are active (they stay linearly independent), so
    each step solves one `n x n` system.

    The batch runs in lock-step; problems that finish are written out and dropped
    from the working set (a host sync per step).

    Args:
        y0: `[B, n]` point to project.
        A: `[B, m, n]` rows (zero rows are neutral when `b >= 0`).
        b: `[B, m]` bounds.
        max_iter: step cap (`None`: `4 * (n + 8)`); problems still running after
            it are returned with status `MAX_ITER` at their current, dual-feasible
            point (exact on its active rows, possibly violating others).
        feas_tol: feasibility tolerance on unit-norm rows, relative to
            `1 + |y0| + max|b|`; `None` picks 1e-9 (float64) or 1e-5 (float32).
        step_fn: replacement for the step kernel `das_step` (e.g. a compiled one).

    Returns:
        `(y, mu, status, steps)`: `[B, n]`, `[B, m]` multipliers of `A y <= b`,
        `[B]` `QPStatus` codes and `[B]` step counts.

    Examples:
        >>> import torch
        >>> y0 = torch.tensor([[2.0, 2.0, 0.0]], dtype=torch.float64)
        >>> A = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]], dtype=torch.float64)
        >>> y, mu, status, steps = dual_active_set(y0, A, torch.ones(1, 2, dtype=torch.float64))
        >>> y.tolist(), mu.tolist(), status.tolist(), steps.tolist()
        ([[1.0, 1.0, 0.0]], [[1.0, 1.0]], [0], [2])
    """
    B, m, n = A.shape
    dtype, dev = y0.dtype, y0.device
    if m == 0:
        return (
            y0.clone(),
            A.new_zeros(B, 0),
            torch.full((B,), _SOLVED, dtype=torch.long, device=dev),
            torch.zeros(B, dtype=torch.long, device=dev),
        )
    tol_rel = feas_tol if feas_tol is not None else default_tol(dtype, 1e-9, 1e-5)
    lin_tol = default_tol(dtype, 1e-10, 1e-5)  # |z|^2 below this: a_p depends on S
    cap = max_iter if max_iter is not None else 4 * (n + 8)

    An, bn, inv, nonzero, const_infeasible, tol = unit_rows(y0, A, b, tol_rel)

    y_out = y0.clone()
    mu_out = torch.zeros(B, m, dtype=dtype, device=dev)
    status_out = torch.full((B,), _INFEASIBLE, dtype=torch.long, device=dev)
    steps_out = torch.zeros(B, dtype=torch.long, device=dev)
    step_fn = step_fn or das_step

    # the working set: problems still running (compacted as they finish)
    ids = (~const_infeasible).nonzero().squeeze(-1)
    L = ids.numel()
    y, Aw, bw, tw = y0[ids], An[ids], bn[ids], tol[ids]
    y, S, M, used, slot_row, u, active, p, up, code = das_init(y, ~nonzero[ids])
    steps = torch.zeros(L, dtype=torch.long, device=dev)
    running = torch.ones(L, dtype=torch.bool, device=dev)

    def write(sel: Tensor) -> None:
        g = ids.index_select(0, sel)
        y_out.index_copy_(0, g, y.index_select(0, sel))
        mu = torch.zeros(g.numel(), m, dtype=dtype, device=dev)
        mu.scatter_add_(
            1, slot_row.index_select(0, sel), torch.where(used, u, 0.0).index_select(0, sel)
        )
        # a row on its way in (step cap mid-drop) carries its multiplier too
        pending = (p >= 0) & (code == _MAX_ITER)
        mu.scatter_add_(
            1,
            p.clamp_min(0).index_select(0, sel).unsqueeze(-1),
            torch.where(pending, up, 0.0).index_select(0, sel).unsqueeze(-1),
        )
        mu_out.index_copy_(0, g, mu * inv.index_select(0, g))
        status_out.index_copy_(0, g, code.index_select(0, sel))
        steps_out.index_copy_(0, g, steps.index_select(0, sel))

    for it in range(cap):
        n_run = int(running.sum())
        if n_run == 0:
            break
        if 4 * (L - n_run) >= L:  # compact: write out the finished, keep the rest
            write((~running).nonzero().squeeze(-1))
            keep = running.nonzero().squeeze(-1)
            ids, y, Aw, bw, tw, S, M, used, slot_row, u, active, p, up, code, steps = (
                t.index_select(0, keep)
                for t in (ids, y, Aw, bw, tw, S, M, used, slot_row, u, active, p, up, code, steps)
            )
            L = n_run
            running = torch.ones(L, dtype=torch.bool, device=dev)
        y, S, M, used, slot_row, u, active, p, up, code, moved = step_fn(
            Aw, bw, tw, y, S, M, used, slot_row, u, active, p, up, code, running, lin_tol
        )
        steps = torch.where(running, it, steps)
        running = moved
    steps = torch.where(running, cap, steps)
    write(torch.arange(L, device=dev))  # the rest (step cap: current dual-feasible point)
    return y_out, mu_out.clamp_min(0.0), status_out, steps_out

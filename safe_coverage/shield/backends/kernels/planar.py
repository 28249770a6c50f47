"""Exact projection onto a polygon in fixed-shape steps (`n = 2`, the decentralized shield QP).

`argmin_y |y - y0|^2  s.t.  a_r . y <= b_r` for unit-norm rows `a_r` in the plane,
solved by a primal working-set method that never changes a tensor's shape, so a fixed
number of steps compiles into one graph with no host sync (the compiled decentralized
`CBFShield` runs its build, these steps and its certificate
as one graph):

1. start at `y = y0` with an empty working set `W`;
2. take the most violated row `p`; if no row is violated (beyond `tol`), `y` is
   the optimum and the problem is done;
3. otherwise solve the sub-problem over the rows `W + {p}` (at most three) exactly.
   `p` is active at its optimum (else that optimum would be the one over `W`,
   which is `y` and violates `p`), so the candidates are `y0` projected onto
   `p`'s line and the vertices of `p` with each row of `W`; the feasible one
   closest to `y0` wins (any feasible point is at least as far from `y0` as the
   optimum, so no multiplier test is needed). `y` becomes it and `W` the (at most
   two) rows that define it; go to 2.

The sub-problem's feasible set shrinks at every step and the old `y` violates the
new row, so the distance `|y - y0|` strictly increases: no working set repeats and
the method ends after finitely many steps (in the plane the optimum has at most two
active rows). A sub-problem with no feasible candidate proves the whole problem
infeasible. The shield's problems end after a handful of steps; a problem that is not
done after the steps run is reported, never returned as solved.

Every step costs one pass over the rows (the most violated one) plus a constant
amount of work on three rows, so `O(m)` per step against enumeration's `O(m^2)`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from safe_coverage.shield.backends.kernels.projection import default_tol, unit_rows
from safe_coverage.shield.qp import QPStatus

_SOLVED, _INFEASIBLE, _MAX_ITER = (
    int(s) for s in (QPStatus.SOLVED, QPStatus.INFEASIBLE, QPStatus.MAX_ITER)
)


__all__ = [
    "PlanarState",
    "planar_init",
    "planar_step",
    "planar_multipliers",
    "most_violated",
    "planar_run",
    "planar_projection",
]

PlanarState = tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]


def planar_init(y0: Tensor) -> PlanarState:
    """The start: `(y, i1, i2, k1, k2, done, infeasible)` for `y0 [Q, 2]`.

    `i1, i2 [Q]` are the working set's row indices, valid where `k1, k2 [Q]`.
    """
    Q = y0.shape[0]
    idx = torch.zeros(Q, dtype=torch.long, device=y0.device)
    false = torch.zeros(Q, dtype=torch.bool, device=y0.device)
    return y0.clone(), idx, idx.clone(), false, false.clone(), false.clone(), false.clone()


#: Compiled, up to this many rows the most violated one is found by an unrolled running
#: maximum (one elementwise kernel, cheaper than a reduction over a short last dim).
UNROLL_ROWS = 64


def most_violated(ax: Tensor, ay: Tensor, b: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """`(max_r a_r . y - b_r, argmax)` over the rows, `[Q]` each (`ax, ay, b [Q, m]`)."""
    m = b.shape[1]
    yx, yy = y[:, 0], y[:, 1]
    if m > UNROLL_ROWS or not torch.compiler.is_compiling():  # eager: one reduction op
        return (ax * yx.unsqueeze(1) + ay * yy.unsqueeze(1) - b).max(-1)
    best = ax[:, 0] * yx + ay[:, 0] * yy - b[:, 0]
    idx = torch.zeros_like(yx, dtype=torch.long)
    for j in range(1, m):
        v = ax[:, j] * yx + ay[:, j] * yy - b[:, j]
        take = v > best
        best = torch.where(take, v, best)
        idx = torch.where(take, j, idx)
    return best, idx


def _pick(t: Tensor, i: Tensor) -> Tensor:
    return t.gather(1, i.unsqueeze(1)).squeeze(1)


def planar_step(
    y0: Tensor,
    A: Tensor,
    b: Tensor,
    tol: Tensor,
    state: PlanarState,
    first: bool = False,
    *,
    det_tol: float = 1e-12,
) -> PlanarState:
    """One step of the working-set method (pure, fixed shapes; see the module docstring).

    Written on `[Q]` scalars per component (no small matrices), so that a compiled
    step is one pass over the rows plus one elementwise kernel.

    Args:
        y0: `[Q, 2]` point to project.
        A: `[Q, m, 2]` unit-norm rows (a row with a huge `b` is never violated:
            that is how a padded or inactive row is written).
        b: `[Q, m]` bounds.
        tol: `[Q]` feasibility tolerance.
        state: from `planar_init` or the previous step.
        first: the state is `planar_init`'s (the working set is empty: the step
            only projects onto the most violated row).
        det_tol: two rows with `|a_1 x a_2| <= det_tol` (nearly parallel) have no vertex.

    Returns:
        The next state; problems that are done or infeasible do not move.
    """
    y, i1, i2, k1, k2, done, infeasible = state
    ax, ay = A[..., 0], A[..., 1]
    viol, p = most_violated(ax, ay, b, y)
    done = done | (viol <= tol)
    move = ~done & ~infeasible
    x0, z0 = y0[:, 0], y0[:, 1]
    px, py, pb = _pick(ax, p), _pick(ay, p), _pick(b, p)
    # candidate 0: y0 projected onto row p's line
    res = px * x0 + py * z0 - pb
    cx, cy = x0 - res * px, z0 - res * py
    if first:  # empty working set: that is the answer
        y = torch.where(move.unsqueeze(-1), torch.stack((cx, cy), -1), y)
        return y, torch.where(move, p, i1), i2, k1 | move, k2, done, infeasible
    w = [(_pick(ax, i), _pick(ay, i), _pick(b, i), k) for i, k in ((i1, k1), (i2, k2))]

    def holds(r, qx, qy):
        wx, wy, wb, on = r
        return (wx * qx + wy * qy - wb <= tol) | ~on

    # candidate 0, then the vertex of p with each working row: the closest one that is
    # feasible for the sub-problem wins. A candidate whose multipliers are negative
    # (not a KKT point) pays a rounding-level penalty: on ties (several rows through
    # the vertex) the KKT one then defines the working set, which keeps "y is the
    # optimum over W" true for the next step. Elsewhere the penalty changes nothing.
    inf = torch.full_like(x0, float("inf"))

    def score(feas, dist, dual):
        return torch.where(feas, dist + torch.where(dual, 0.0, 1e-12 * (1.0 + dist)), inf)

    best = score(
        holds(w[0], cx, cy) & holds(w[1], cx, cy), (cx - x0) ** 2 + (cy - z0) ** 2, res >= -tol
    )
    best_c, best_x, best_y = torch.zeros_like(p), cx, cy
    for c, (r, other) in ((1, (w[0], w[1])), (2, (w[1], w[0]))):  # the vertex of p and w_c
        wx, wy, wb, on = r
        det = px * wy - py * wx
        ok = on & (det.abs() > det_tol)
        inv = 1.0 / torch.where(ok, det, torch.ones_like(det))
        vx = (pb * wy - wb * py) * inv
        vy = (px * wb - wx * pb) * inv
        rx, ry = x0 - vx, z0 - vy  # = lam_p a_p + lam_w a_w
        dual = ((rx * wy - ry * wx) * inv >= -tol) & ((px * ry - py * rx) * inv >= -tol)
        d = score(ok & holds(other, vx, vy), rx * rx + ry * ry, dual)
        take = d < best
        best = torch.where(take, d, best)
        best_c = torch.where(take, c, best_c)
        best_x = torch.where(take, vx, best_x)
        best_y = torch.where(take, vy, best_y)
    step = move & ~torch.isinf(best)
    # the new working set: p and the row the winning vertex shares with it
    y = torch.where(step.unsqueeze(-1), torch.stack((best_x, best_y), -1), y)
    i2 = torch.where(step, torch.where(best_c == 2, i2, i1), i2)
    i1 = torch.where(step, p, i1)
    k2 = torch.where(step, best_c > 0, k2)
    infeasible = infeasible | (move & torch.isinf(best))
    return y, i1, i2, k1 | step, k2, done, infeasible


def planar_multipliers(y0: Tensor, A: Tensor, state: PlanarState, m: int) -> Tensor:
    """Multipliers `[Q, m]` of the working set at `y`: `y0 - y = sum_r mu_r a_r`."""
    y, i1, i2, k1, k2, _, _ = state
    a1 = A.gather(1, i1.view(-1, 1, 1).expand(-1, 1, 2)).squeeze(1)
    a2 = A.gather(1, i2.view(-1, 1, 1).expand(-1, 1, 2)).squeeze(1)
    r = y0 - y
    det = a1[:, 0] * a2[:, 1] - a1[:, 1] * a2[:, 0]
    two = k2 & (det.abs() > 1e-12)
    sdet = torch.where(two, det, torch.ones_like(det))
    m1 = torch.where(two, (r[:, 0] * a2[:, 1] - r[:, 1] * a2[:, 0]) / sdet, (r * a1).sum(-1))
    m2 = torch.where(two, (a1[:, 0] * r[:, 1] - a1[:, 1] * r[:, 0]) / sdet, torch.zeros_like(m1))
    m1 = torch.where(k1, m1, torch.zeros_like(m1))
    mu = y0.new_zeros(y0.shape[0], m)
    if m:
        mu.scatter_add_(1, i1.view(-1, 1), m1.view(-1, 1))
        mu.scatter_add_(1, i2.view(-1, 1), m2.view(-1, 1))
    return mu.clamp_min(0.0)


def planar_run(
    y0: Tensor,
    A: Tensor,
    b: Tensor,
    tol: Tensor,
    state: PlanarState,
    steps: int,
    *,
    first: bool = True,
    step_fn: Callable[..., PlanarState] | None = None,
    compact_below: float = 0.5,
) -> tuple[PlanarState, Tensor]:
    """Run up to `steps` working-set steps from `state` (unit-norm rows `A`, `[Q]` `tol`).

    Stops when no problem runs; once fewer than `compact_below` of the problems still
    run, only those are stepped (a host sync per step). `first`: `state` is
    `planar_init`'s. Returns the final
    state and `[Q]` how many steps each problem moved.
    """
    step = step_fn or planar_step
    out = [t.clone() for t in state]
    moved = torch.zeros(y0.shape[0], dtype=torch.long, device=y0.device)
    ids = torch.arange(y0.shape[0], device=y0.device)
    cur, args = tuple(state), (y0, A, b, tol)
    for k in range(steps):  # each call checks, then moves the problems not done
        cur = step(*args, cur, first and k == 0)
        running = ~cur[5] & ~cur[6]
        moved.index_add_(0, ids, running.long())
        n_run = int(running.sum())
        if n_run == 0:
            break
        if n_run < compact_below * ids.numel():
            for t_out, t_cur in zip(out, cur):
                t_out.index_copy_(0, ids, t_cur)
            keep = running.nonzero().squeeze(-1)
            ids = ids.index_select(0, keep)
            cur = tuple(t.index_select(0, keep) for t in cur)
            args = tuple(t.index_select(0, keep) for t in args)
    for t_out, t_cur in zip(out, cur):
        t_out.index_copy_(0, ids, t_cur)
    return tuple(out), moved


def planar_projection(
    y0: Tensor,
    A: Tensor,
    b: Tensor,
    *,
    feas_tol: float | None = None,
    max_steps: int | None = None,
    step_fn: Callable[..., PlanarState] | None = None,
    compact_below: float = 0.5,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Exact batched projection `argmin_y |y - y0|^2 s.t. A y <= b` for `n <= 2`.

    The working-set method of this module: each step adds the most violated row and
    solves the (at most three-row) sub-problem exactly, `O(m)` per step; the shield's
    problems end after a few steps. The batch runs in
    lock-step; once fewer than `compact_below` of the problems still run, the finished
    ones are written out and dropped (a host sync per step).

    Args:
        y0: `[B, n]` point to project (`n <= 2`).
        A: `[B, m, n]` rows (zero rows are neutral when `b >= 0`).
        b: `[B, m]` bounds.
        feas_tol: feasibility tolerance on unit-norm rows, relative to
            `1 + |y0| + max|b|`; `None` picks 1e-9 (float64) or 1e-5 (float32).
        max_steps: step cap (`None`: `2 m + 4`); problems still running after it
            get status `MAX_ITER` at their current point (exact on its working set).
        step_fn: replacement for `planar_step`
            (e.g. a compiled one).

    Returns:
        `(y, mu, status, steps)`: `[B, n]`, `[B, m]` multipliers of `A y <= b`,
        `[B]` `QPStatus` codes and `[B]` step counts.

    Examples:
        >>> import torch
        >>> y0 = torch.tensor([[2.0, 2.0]], dtype=torch.float64)
        >>> A = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]], dtype=torch.float64)
        >>> y, mu, status, steps = planar_projection(y0, A, torch.ones(1, 2, dtype=torch.float64))
        >>> y.tolist(), mu.tolist(), status.tolist(), steps.tolist()
        ([[1.0, 1.0]], [[1.0, 1.0]], [0], [2])
    """
    B, m, n = A.shape
    if n > 2:
        raise ValueError(f"planar_projection is exact only for n <= 2 variables, got n={n}")
    dtype, dev = y0.dtype, y0.device
    if n < 2:  # a line: embed in the plane (the second coordinate stays free, at 0)
        y, mu, status, steps = planar_projection(
            torch.cat([y0, y0.new_zeros(B, 2 - n)], 1),
            torch.cat([A, A.new_zeros(B, m, 2 - n)], 2),
            b,
            feas_tol=feas_tol,
            max_steps=max_steps,
            step_fn=step_fn,
        )
        return y[:, :n], mu, status, steps
    if m == 0:
        zero = torch.zeros(B, dtype=torch.long, device=dev)
        return y0.clone(), A.new_zeros(B, 0), zero + _SOLVED, zero
    tol_rel = feas_tol if feas_tol is not None else default_tol(dtype, 1e-9, 1e-5)
    cap = max_steps if max_steps is not None else 2 * m + 4
    An, bn, inv, nonzero, const_infeasible, tol = unit_rows(y0, A, b, tol_rel)
    state, steps_out = planar_run(
        y0, An, bn, tol, planar_init(y0), cap, step_fn=step_fn, compact_below=compact_below
    )
    y, done, infeasible = state[0], state[5], state[6] | const_infeasible
    mu = planar_multipliers(y0, An, state, m) * inv
    status = torch.where(
        infeasible,
        torch.full_like(steps_out, _INFEASIBLE),
        torch.where(
            done, torch.full_like(steps_out, _SOLVED), torch.full_like(steps_out, _MAX_ITER)
        ),
    )
    return y, mu, status, steps_out

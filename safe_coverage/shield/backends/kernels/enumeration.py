"""Active-set enumeration: the exact batched projection for `n <= 2` variables.

The torch backend's `method="enumerate"` (and `"auto"` up to `enumerate_max_rows`
rows). For `n <= 2` the optimum has at most two linearly independent active rows, so
it is one of: the unconstrained optimum, the projection onto one row's hyperplane, or
the vertex of two rows. Among the candidates whose multipliers are non-negative (dual
feasible) the optimum is the one with the largest objective (weak duality), which needs
no row checks; the winner is then checked for primal feasibility, and only problems
that fail (infeasible ones, round-off) go through the full check of every candidate
against every row. Candidates are processed in chunks so memory stays bounded.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from safe_coverage.shield.backends.kernels.projection import default_tol, unit_rows
from safe_coverage.shield.qp import rowdot, rownorm, true_first

__all__ = ["enumerate_projection"]


def _enum_chunk(
    y0: Tensor,
    Ap: Tensor,
    b: Tensor,
    r0: Tensor,
    valid: Tensor,
    tol: Tensor,
    rows_i: Tensor,
    rows_j: Tensor,
    best: tuple[Tensor, ...],
    det_tol: float,
) -> tuple[Tensor, ...]:
    """Score the candidates `(rows_i[k], rows_j[k])` and fold them into the running best.

    Rows are unit-norm. Index `m` is a padding row (`a = 0`, `r0_m = 0`), so the
    pair `(i, m)` is the projection onto row `i`'s hyperplane alone and `(i, j)`
    with `j < m` the vertex of rows `i` and `j`.

    Args:
        y0: `[B, n]` point to project.
        Ap: `[B, m+1, n]` unit-norm rows plus the zero pad row.
        b: `[B, m]` bounds of the unit-norm rows.
        r0: `[B, m+1]` residual `A y0 - b` (0 on the pad).
        valid: `[B, m+1]` rows that may be active (non-zero; pad is valid).
        tol: `[B, 1]` feasibility tolerance.
        rows_i, rows_j: `[K]` candidate row pairs, `rows_i < rows_j`.
        best: running `(obj, li, lj, i, j, viol_min, vli, vlj, vi, vj)`.
        det_tol: pairs with `1 - (a_i . a_j)^2 <= det_tol` (near parallel) are skipped.

    Returns:
        The updated `best` tuple.
    """
    m = b.shape[1]
    ai, aj = Ap.index_select(1, rows_i), Ap.index_select(1, rows_j)  # [B, K, n]
    ri, rj = r0.index_select(1, rows_i), r0.index_select(1, rows_j)
    cij = (ai * aj).sum(-1)
    det = 1.0 - cij * cij
    ok = valid.index_select(1, rows_i) & valid.index_select(1, rows_j) & (det > det_tol)
    sdet = torch.where(ok, det, torch.ones_like(det))
    li = (ri - cij * rj) / sdet
    lj = (rj - cij * ri) / sdet
    step = ai * li.unsqueeze(-1) + aj * lj.unsqueeze(-1)  # y0 - y
    y = y0.unsqueeze(1) - step
    resid = torch.baddbmm(-b.unsqueeze(1), y, Ap[:, :m].transpose(1, 2))  # [B, K, m]
    viol = resid.amax(-1)
    inf = torch.full_like(li, math.inf)
    feas = ok & (viol <= tol)
    obj = torch.where(feas, (step * step).sum(-1), inf)
    vsc = torch.where(ok, viol, inf)

    b_obj, b_li, b_lj, b_i, b_j, b_v, v_li, v_lj, v_i, v_j = best
    k = obj.argmin(-1, keepdim=True)
    c_obj = obj.gather(-1, k).squeeze(-1)
    take = c_obj < b_obj
    b_obj = torch.where(take, c_obj, b_obj)
    b_li = torch.where(take, li.gather(-1, k).squeeze(-1), b_li)
    b_lj = torch.where(take, lj.gather(-1, k).squeeze(-1), b_lj)
    b_i = torch.where(take, rows_i[k.squeeze(-1)], b_i)
    b_j = torch.where(take, rows_j[k.squeeze(-1)], b_j)
    k = vsc.argmin(-1, keepdim=True)
    c_v = vsc.gather(-1, k).squeeze(-1)
    take = c_v < b_v
    b_v = torch.where(take, c_v, b_v)
    v_li = torch.where(take, li.gather(-1, k).squeeze(-1), v_li)
    v_lj = torch.where(take, lj.gather(-1, k).squeeze(-1), v_lj)
    v_i = torch.where(take, rows_i[k.squeeze(-1)], v_i)
    v_j = torch.where(take, rows_j[k.squeeze(-1)], v_j)
    return b_obj, b_li, b_lj, b_i, b_j, b_v, v_li, v_lj, v_i, v_j


def _dual_chunk(
    Cf: Tensor,
    r0: Tensor,
    flat: Tensor,
    rows_i: Tensor,
    rows_j: Tensor,
    best: tuple[Tensor, Tensor, Tensor, Tensor, Tensor],
    det_tol: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Fold the dual-feasible candidates `(rows_i[k], rows_j[k])` into the running best.

    A candidate whose multipliers are `>= 0` is dual feasible, and its dual value
    equals its objective `l_i r_i + l_j r_j` (twice `1/2 |y - y0|^2`). By weak
    duality no dual-feasible value exceeds the optimum, and the optimal active set
    attains it, so the optimum is the dual-feasible candidate with the *largest*
    value; no row has to be checked. Zero rows (inactive or degenerate) have
    `r0 < 0` and no coupling, so their multiplier is negative and they drop out.

    Args:
        Cf: `[B, (m+1)^2]` flattened Gram matrix of the unit-norm rows plus the zero
            pad row.
        r0: `[B, m+1]` residual `A y0 - b` (0 on the pad).
        flat: `[K]` `rows_i * (m + 1) + rows_j`.
        rows_i, rows_j: `[K]` candidate row pairs, `rows_i < rows_j`.
        best: running `(value, li, lj, i, j)`.
        det_tol: pairs with `1 - (a_i . a_j)^2 <= det_tol` (near parallel) are skipped.

    Returns:
        The updated `best` tuple.
    """
    # index_select: advanced indexing (aten::index) is several times slower on CPU
    cij = Cf.index_select(1, flat)
    ri, rj = r0.index_select(1, rows_i), r0.index_select(1, rows_j)
    det = 1.0 - cij * cij
    ok = det > det_tol
    sdet = torch.where(ok, det, torch.ones_like(det))
    li = (ri - cij * rj) / sdet
    lj = (rj - cij * ri) / sdet
    value = torch.where(ok & (li >= 0) & (lj >= 0), li * ri + lj * rj, -math.inf)
    c_val, k = value.max(-1, keepdim=True)
    c_val = c_val.squeeze(-1)
    take = c_val > best[0]
    kk = k.squeeze(-1)
    return (
        torch.where(take, c_val, best[0]),
        torch.where(take, li.gather(-1, k).squeeze(-1), best[1]),
        torch.where(take, lj.gather(-1, k).squeeze(-1), best[2]),
        torch.where(take, rows_i[kk], best[3]),
        torch.where(take, rows_j[kk], best[4]),
    )


_PAIRS: dict[tuple[int, str], tuple[Tensor, Tensor]] = {}


def _pairs(k: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """`triu_indices(k, k, 1)` as two index vectors, cached per `(k, device)`."""
    key = (k, str(device))
    if key not in _PAIRS:
        rows_i, rows_j = torch.triu_indices(k, k, offset=1, device=device)
        _PAIRS[key] = (rows_i, rows_j)
    return _PAIRS[key]


#: Per-call overhead of one bucket in candidate-pair units (a bucket costs about
#: `overhead + problems * pairs`; a call is a few dozen small ops).
_BUCKET_OVERHEAD = 40_000


def _bucket_edges(hist: list[int]) -> list[int]:
    """Row-count bucket edges minimising `sum(overhead + n_b * w_b (w_b + 1) / 2)`.

    `hist[c]` problems have `c` non-zero rows; a bucket `(lo, w]` is solved
    with `w` rows. Exact dynamic programme over the edges (`m` is small).
    """
    m = len(hist) - 1
    cum = [0]
    for h in hist:
        cum.append(cum[-1] + h)

    def n_in(lo: int, hi: int) -> int:  # problems with lo < c <= hi
        return cum[hi + 1] - cum[lo + 1]

    best = [0.0] + [math.inf] * m  # best[w]: cost of covering counts 1..w
    prev = [0] * (m + 1)
    for w in range(1, m + 1):
        for lo in range(w):
            n = n_in(lo, w)
            cost = best[lo] + ((_BUCKET_OVERHEAD + n * w * (w + 1) // 2) if n else 0)
            if cost < best[w]:
                best[w], prev[w] = cost, lo
    edges, w = [], m
    while w > 0:
        if n_in(prev[w], w):
            edges.append(w)
        w = prev[w]
    return edges[::-1]


def enumerate_projection(
    y0: Tensor,
    A: Tensor,
    b: Tensor,
    *,
    feas_tol: float | None = None,
    chunk_elements: int = 1 << 22,
    kernel: Callable[[str, Callable[..., Any]], Callable[..., Any]] | None = None,
    bucket: bool = True,
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact batched projection `argmin_y |y - y0|^2 s.t. A y <= b` for `n <= 2`.

    Rows with `A_i = 0` are neutral when `b_i >= 0`; an all-zero row with
    `b_i < 0` makes the problem infeasible.

    With `bucket=True` (default) the problems are grouped by their number of
    non-zero rows `c`, the non-zero rows are moved to the front, and each bucket is
    solved with only as many rows as its largest problem has; the buckets minimise
    an estimated cost (per-call overhead plus candidate pairs). A batch padded to its
    largest problem (the shield's: most problems have a handful of rows, a few have
    20) then costs about `O(sum_q c_q^2)` instead of `O(B m^2)`. The answer is the
    same: zero rows are neutral. Choosing the buckets costs one host sync.

    Two passes over the candidates (`y0`; each row's line; each pair's vertex):

    1. *dual pass*, `O(m^2)` per QP: the dual-feasible candidate with the largest
       value (see `_dual_chunk`), then one `O(m)` primal feasibility check;
    2. *primal pass*, `O(m^3)` per QP, only for the problems whose dual-pass answer
       is not primal feasible (infeasible problems, or round-off on nearly parallel
       rows): every candidate is checked against every row and the feasible one
       closest to `y0` wins (the least-violating one if none is feasible).

    Args:
        y0: `[B, n]` point to project (`n <= 2`).
        A: `[B, m, n]` constraint rows.
        b: `[B, m]` bounds.
        feas_tol: feasibility tolerance on unit-norm rows, relative to
            `1 + |y0| + max|b|`; `None` picks 1e-9 (float64) or 1e-5 (float32).
        chunk_elements: cap on the elements of one candidate chunk (`B * K * m` in
            the primal pass, `B * K` in the dual pass).
        kernel: `kernel(name, fn)` returns the function to run for kernel `name`
            (`"enumerate"`, `"enumerate-dual"`), e.g. a compiled one.

    Returns:
        `(y, mu, feasible)`: `[B, n]` the projection (least-violating candidate if
        infeasible), `[B, m]` multipliers of `A y <= b`, `[B]` bool.

    Examples:
        >>> import torch
        >>> y0 = torch.tensor([[2.0, 2.0]], dtype=torch.float64)
        >>> A = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]], dtype=torch.float64)
        >>> b = torch.ones(1, 2, dtype=torch.float64)
        >>> y, mu, ok = enumerate_projection(y0, A, b)
        >>> y.tolist(), mu.tolist(), ok.tolist()
        ([[1.0, 1.0]], [[1.0, 1.0]], [True])
    """
    B, m, n = A.shape
    if n > 2:
        raise ValueError(f"enumerate_projection is exact only for n <= 2 variables, got n={n}")
    if bucket and m > 2 and B * m * (m + 1) // 2 > 2 * _BUCKET_OVERHEAD:
        return _bucketed(y0, A, b, feas_tol, chunk_elements, kernel)
    return _enumerate(y0, A, b, feas_tol, chunk_elements, kernel)


def _bucketed(
    y0: Tensor,
    A: Tensor,
    b: Tensor,
    feas_tol: float | None,
    chunk_elements: int,
    kernel: Callable[[str, Callable[..., Any]], Callable[..., Any]] | None,
) -> tuple[Tensor, Tensor, Tensor]:
    """`enumerate_projection` per row-count bucket (see its `bucket` argument)."""
    B, m, n = A.shape
    tiny = torch.finfo(A.dtype).tiny ** 0.5
    nonzero = rownorm(A) > tiny
    const_infeasible = (~nonzero & (b < 0)).any(-1)  # a zero row that can never hold
    count = nonzero.sum(-1)
    edges = _bucket_edges(torch.bincount(count, minlength=m + 1).tolist())
    if edges == [m]:  # one bucket: nothing to gain from reordering
        return _enumerate(y0, A, b, feas_tol, chunk_elements, kernel)
    # non-zero rows first (stable: a problem's own row order is kept)
    order = true_first(nonzero)
    As = A.gather(1, order.unsqueeze(-1).expand(B, m, n))
    bs = b.gather(1, order)
    y = y0.clone()
    mu = torch.zeros(B, m, dtype=A.dtype, device=A.device)
    feasible = torch.ones(B, dtype=torch.bool, device=A.device)
    lo = 0
    for edge in edges:
        idx = ((count > lo) & (count <= edge)).nonzero().squeeze(-1)
        lo = edge
        yb, mub, fb = _enumerate(
            y0[idx], As[idx, :edge], bs[idx, :edge], feas_tol, chunk_elements, kernel
        )
        y.index_copy_(0, idx, yb)
        feasible.index_copy_(0, idx, fb)
        rows = torch.zeros(idx.numel(), m, dtype=A.dtype, device=A.device)
        rows[:, :edge] = mub
        mu.index_copy_(0, idx, torch.zeros_like(rows).scatter(1, order[idx], rows))
    return y, mu, feasible & ~const_infeasible


def _enumerate(
    y0: Tensor,
    A: Tensor,
    b: Tensor,
    feas_tol: float | None,
    chunk_elements: int,
    kernel: Callable[[str, Callable[..., Any]], Callable[..., Any]] | None,
) -> tuple[Tensor, Tensor, Tensor]:
    """`enumerate_projection` on one padded batch."""
    B, m, n = A.shape
    dtype, dev = y0.dtype, y0.device
    tol_rel = feas_tol if feas_tol is not None else default_tol(dtype, 1e-9, 1e-5)
    det_tol = default_tol(dtype, 1e-10, 1e-5)
    kernel = kernel or (lambda name, fn: fn)

    An, bn, inv, nonzero, const_infeasible, tol = unit_rows(y0, A, b, tol_rel)
    tol = tol.unsqueeze(-1)
    r0 = rowdot(An, y0) - bn

    # Pad with row m: a = 0, r0_m = 0, so the pair (i, m) is "row i alone".
    Ap = torch.cat([An, torch.zeros(B, 1, n, dtype=dtype, device=dev)], 1)
    r0p = torch.cat([r0, torch.zeros(B, 1, dtype=dtype, device=dev)], 1)
    valid = torch.cat([nonzero, torch.ones(B, 1, dtype=torch.bool, device=dev)], 1)
    zero = torch.zeros(B, dtype=dtype, device=dev)
    pad = torch.full((B,), m, dtype=torch.long, device=dev)
    ar = torch.arange(B, device=dev)

    def point(li: Tensor, lj: Tensor, i: Tensor, j: Tensor) -> Tensor:
        return y0 - Ap[ar, i] * li.unsqueeze(-1) - Ap[ar, j] * lj.unsqueeze(-1)

    if m == 0:
        li, lj, i, j = zero, zero, pad, pad
        feasible = ~const_infeasible
    else:
        rows_i, rows_j = _pairs(m + 1, dev)
        K = rows_i.numel()
        # 1. dual pass: y0 (value 0) and every dual-feasible line / vertex. Chunks
        #    are kept cache-sized: this pass is a dozen elementwise ops per pair.
        Cf = sum(Ap[:, :, None, k] * Ap[:, None, :, k] for k in range(n)).reshape(B, -1)
        flat = rows_i * (m + 1) + rows_j
        dual = (zero, zero, zero, pad, pad)
        step = max(1, min(K, min(chunk_elements, 1 << 16) // max(1, B)))
        dual_fn = kernel("enumerate-dual", _dual_chunk)
        for start in range(0, K, step):
            sl = slice(start, start + step)
            dual = dual_fn(Cf, r0p, flat[sl], rows_i[sl], rows_j[sl], dual, det_tol)
        _, li, lj, i, j = dual
        viol = (rowdot(An, point(li, lj, i, j)) - bn).amax(-1)
        feasible = (viol <= tol.squeeze(-1)) & ~const_infeasible
        # 2. primal pass for the rest (a host sync; rare on feasible problems).
        rest = torch.nonzero(~feasible).squeeze(-1)
        if rest.numel() > 0:
            sub = _primal_pass(
                y0[rest],
                Ap[rest],
                bn[rest],
                r0p[rest],
                valid[rest],
                tol[rest],
                rows_i,
                rows_j,
                det_tol,
                chunk_elements,
                kernel("enumerate", _enum_chunk),
            )
            li, lj = li.index_copy(0, rest, sub[0]), lj.index_copy(0, rest, sub[1])
            i, j = i.index_copy(0, rest, sub[2]), j.index_copy(0, rest, sub[3])
            feasible = feasible.index_copy(0, rest, sub[4] & ~const_infeasible[rest])
    y = point(li, lj, i, j)
    mu = torch.zeros(B, m + 1, dtype=dtype, device=dev)
    mu[ar, i] += li
    mu[ar, j] += lj
    mu = (mu[:, :m] * inv).clamp_min(0.0)  # back to the unnormalised rows
    return y, mu, feasible


def _primal_pass(
    y0: Tensor,
    Ap: Tensor,
    bn: Tensor,
    r0p: Tensor,
    valid: Tensor,
    tol: Tensor,
    rows_i: Tensor,
    rows_j: Tensor,
    det_tol: float,
    chunk_elements: int,
    chunk_fn: Callable[..., tuple[Tensor, ...]],
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Check every candidate against every row (see `_enum_chunk`).

    Returns:
        `(li, lj, i, j, feasible)` of the chosen candidate per problem.
    """
    B, m = bn.shape
    dtype, dev = y0.dtype, y0.device
    zero = torch.zeros(B, dtype=dtype, device=dev)
    pad = torch.full((B,), m, dtype=torch.long, device=dev)
    viol0 = r0p[:, :m].amax(-1)
    feas0 = viol0 <= tol.squeeze(-1)
    best = (
        torch.where(feas0, zero, torch.full_like(zero, math.inf)),
        zero,
        zero,
        pad,
        pad,
        viol0,
        zero,
        zero,
        pad,
        pad,
    )
    K = rows_i.numel()
    step = max(1, min(K, chunk_elements // max(1, B * m)))
    for start in range(0, K, step):
        sl = slice(start, start + step)
        best = chunk_fn(y0, Ap, bn, r0p, valid, tol, rows_i[sl], rows_j[sl], best, det_tol)
    b_obj, b_li, b_lj, b_i, b_j, _, v_li, v_lj, v_i, v_j = best
    feasible = torch.isfinite(b_obj)
    return (
        torch.where(feasible, b_li, v_li),
        torch.where(feasible, b_lj, v_lj),
        torch.where(feasible, b_i, v_i),
        torch.where(feasible, b_j, v_j),
        feasible,
    )

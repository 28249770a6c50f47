"""``torch``: a torch-native batched QP solver (no Python loop per QP; CPU and CUDA).

Three methods, all vectorised over the batch and kept on the problem's device:

- **Active-set enumeration** (``n <= 2``, the decentralized shield QP; used by
  ``method="auto"`` up to ``enumerate_max_rows`` rows). The QP is first turned into a
  Euclidean projection, ``y = L' x`` with ``P = L L'`` (skipped when ``P = I``), and
  the rows are normalised. For ``n <= 2`` the optimum has at most two linearly
  independent active rows, so it is one of: the unconstrained optimum, the projection
  onto one row's hyperplane, or the vertex of two rows. Among the candidates whose
  multipliers are non-negative (dual feasible) the optimum is the one with the
  largest objective (weak duality), which needs no row checks; the winner is then
  checked for primal feasibility, and only problems that fail (infeasible ones,
  round-off) go through the full check of every candidate against every row.
  Candidates are processed in chunks so memory stays bounded (``chunk_elements``).
- **Dual active set** (general ``n``, the joint shield QP; ``method="auto"`` above
  two variables): Goldfarb-Idnani on the projection form, see :func:`dual_active_set`.
  It starts at the unconstrained optimum, adds the most violated row at each step and
  drops rows whose multipliers would turn negative; each step is a rank-one update of
  the inverse Gram matrix of at most ``n`` active rows (no factorisation), and the
  answer is exact up to round-off. The shield's projections need a handful of steps
  (the active set at the optimum is small), far fewer than an interior point.
- **Primal-dual interior point** (general ``n``, ``method="ipm"``): Mehrotra
  predictor-corrector on ``G x + s = h, s, z >= 0`` with the normal equations
  ``(P + G' diag(z/s) G) dx = r`` solved by a batched Cholesky factorisation, a fixed
  iteration cap, per-problem convergence and infeasibility detection (a problem that
  has converged is frozen while the rest continue), then an active-set *polish*: the
  equality-constrained QP on the IPM's active set is solved exactly and kept where it
  passes the KKT check, which brings the answer from ~1e-7 to round-off. The IPM
  works in float64 by default (float32 problems are upcast and cast back).

Inactive rows arrive neutralised (``0 u <= 1``, see :class:`QPBackend`).

``compile=True`` wraps the hot kernels (one enumeration chunk, one IPM iteration) in
:func:`torch.compile` lazily on first use, cached per process; if compilation fails
the backend warns once and stays eager.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any, ClassVar

import torch
from torch import Tensor

from safe_coverage.shield.backends.base import QPBackend, RawSolution
from safe_coverage.shield.backends.planar import (
    PlanarState,
    planar_init,
    planar_multipliers,
    planar_step,
)
from safe_coverage.shield.qp import QPProblem, QPStatus, rowdot, rownorm, true_first

__all__ = [
    "TorchBackend",
    "enumerate_projection",
    "planar_projection",
    "planar_run",
    "dual_active_set",
    "das_init",
    "das_step",
    "interior_point",
]

_SOLVED, _INFEASIBLE, _MAX_ITER, _ERROR = (int(s) for s in QPStatus)


def _default_tol(dtype: torch.dtype, f64: float, f32: float) -> float:
    return f64 if dtype == torch.float64 else f32


# --------------------------------------------------------------------------------------
# Active-set enumeration (n <= 2)
# --------------------------------------------------------------------------------------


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
    """Score the candidates ``(rows_i[k], rows_j[k])`` and fold them into the running best.

    Rows are unit-norm. Index ``m`` is a padding row (``a = 0``, ``r0_m = 0``), so the
    pair ``(i, m)`` is the projection onto row ``i``'s hyperplane alone and ``(i, j)``
    with ``j < m`` the vertex of rows ``i`` and ``j``.

    Args:
        y0: ``[B, n]`` point to project.
        Ap: ``[B, m+1, n]`` unit-norm rows plus the zero pad row.
        b: ``[B, m]`` bounds of the unit-norm rows.
        r0: ``[B, m+1]`` residual ``A y0 - b`` (0 on the pad).
        valid: ``[B, m+1]`` rows that may be active (non-zero; pad is valid).
        tol: ``[B, 1]`` feasibility tolerance.
        rows_i, rows_j: ``[K]`` candidate row pairs, ``rows_i < rows_j``.
        best: running ``(obj, li, lj, i, j, viol_min, vli, vlj, vi, vj)``.
        det_tol: pairs with ``1 - (a_i . a_j)^2 <= det_tol`` (near parallel) are skipped.

    Returns:
        The updated ``best`` tuple.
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
    """Fold the dual-feasible candidates ``(rows_i[k], rows_j[k])`` into the running best.

    A candidate whose multipliers are ``>= 0`` is dual feasible, and its dual value
    equals its objective ``l_i r_i + l_j r_j`` (twice ``1/2 |y - y0|^2``). By weak
    duality no dual-feasible value exceeds the optimum, and the optimal active set
    attains it, so the optimum is the dual-feasible candidate with the *largest*
    value; no row has to be checked. Zero rows (inactive or degenerate) have
    ``r0 < 0`` and no coupling, so their multiplier is negative and they drop out.

    Args:
        Cf: ``[B, (m+1)^2]`` flattened Gram matrix of the unit-norm rows plus the zero
            pad row.
        r0: ``[B, m+1]`` residual ``A y0 - b`` (0 on the pad).
        flat: ``[K]`` ``rows_i * (m + 1) + rows_j``.
        rows_i, rows_j: ``[K]`` candidate row pairs, ``rows_i < rows_j``.
        best: running ``(value, li, lj, i, j)``.
        det_tol: pairs with ``1 - (a_i . a_j)^2 <= det_tol`` (near parallel) are skipped.

    Returns:
        The updated ``best`` tuple.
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
    """``triu_indices(k, k, 1)`` as two index vectors, cached per ``(k, device)``."""
    key = (k, str(device))
    if key not in _PAIRS:
        rows_i, rows_j = torch.triu_indices(k, k, offset=1, device=device)
        _PAIRS[key] = (rows_i, rows_j)
    return _PAIRS[key]


def _unit_rows(
    y0: Tensor, A: Tensor, b: Tensor, tol_rel: float
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Unit-norm rows of a projection problem and its scaled feasibility tolerance.

    Returns ``(An, bn, inv, nonzero, const_infeasible, tol)``: zero rows become the
    neutral ``0 y <= 1`` (``inv = 0``); ``const_infeasible [B]`` marks a zero row with
    ``b < 0``; ``tol [B]`` is ``tol_rel (1 + |y0| + max |bn|)`` over the non-zero rows.
    """
    norm = rownorm(A)
    nonzero = norm > torch.finfo(A.dtype).tiny ** 0.5
    inv = torch.where(nonzero, 1.0 / torch.where(nonzero, norm, torch.ones_like(norm)), 0.0)
    An = A * inv.unsqueeze(-1)
    bn = torch.where(nonzero, b * inv, torch.ones_like(b))
    const_infeasible = (~nonzero & (b < 0)).any(-1)
    scale = 1.0 + y0.abs().amax(-1)
    if A.shape[1] > 0:
        scale = scale + torch.where(nonzero, bn.abs(), 0.0).amax(-1)
    return An, bn, inv, nonzero, const_infeasible, tol_rel * scale


#: Per-call overhead of one bucket in candidate-pair units (a bucket costs about
#: ``overhead + problems * pairs``; measured on CPU, a call is ~40 small ops).
_BUCKET_OVERHEAD = 40_000


def _bucket_edges(hist: list[int]) -> list[int]:
    """Row-count bucket edges minimising ``sum(overhead + n_b * w_b (w_b + 1) / 2)``.

    ``hist[c]`` problems have ``c`` non-zero rows; a bucket ``(lo, w]`` is solved
    with ``w`` rows. Exact dynamic programme over the edges (``m`` is small).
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
    """Exact batched projection ``argmin_y |y - y0|^2 s.t. A y <= b`` for ``n <= 2``.

    Rows with ``A_i = 0`` are neutral when ``b_i >= 0``; an all-zero row with
    ``b_i < 0`` makes the problem infeasible.

    With ``bucket=True`` (default) the problems are grouped by their number of
    non-zero rows ``c``, the non-zero rows are moved to the front, and each bucket is
    solved with only as many rows as its largest problem has; the buckets minimise
    an estimated cost (per-call overhead plus candidate pairs). A batch padded to its
    largest problem (the shield's: most problems have a handful of rows, a few have
    20) then costs about ``O(sum_q c_q^2)`` instead of ``O(B m^2)``. The answer is the
    same: zero rows are neutral. Choosing the buckets costs one host sync.

    Two passes over the candidates (``y0``; each row's line; each pair's vertex):

    1. *dual pass*, ``O(m^2)`` per QP: the dual-feasible candidate with the largest
       value (see :func:`_dual_chunk`), then one ``O(m)`` primal feasibility check;
    2. *primal pass*, ``O(m^3)`` per QP, only for the problems whose dual-pass answer
       is not primal feasible (infeasible problems, or round-off on nearly parallel
       rows): every candidate is checked against every row and the feasible one
       closest to ``y0`` wins (the least-violating one if none is feasible).

    Args:
        y0: ``[B, n]`` point to project (``n <= 2``).
        A: ``[B, m, n]`` constraint rows.
        b: ``[B, m]`` bounds.
        feas_tol: feasibility tolerance on unit-norm rows, relative to
            ``1 + |y0| + max|b|``; ``None`` picks 1e-9 (float64) or 1e-5 (float32).
        chunk_elements: cap on the elements of one candidate chunk (``B * K * m`` in
            the primal pass, ``B * K`` in the dual pass).
        kernel: ``kernel(name, fn)`` returns the function to run for kernel ``name``
            (``"enumerate"``, ``"enumerate-dual"``), e.g. a compiled one.

    Returns:
        ``(y, mu, feasible)``: ``[B, n]`` the projection (least-violating candidate if
        infeasible), ``[B, m]`` multipliers of ``A y <= b``, ``[B]`` bool.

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
    """:func:`enumerate_projection` per row-count bucket (see its ``bucket`` argument)."""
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
    """:func:`enumerate_projection` on one padded batch."""
    B, m, n = A.shape
    dtype, dev = y0.dtype, y0.device
    tol_rel = feas_tol if feas_tol is not None else _default_tol(dtype, 1e-9, 1e-5)
    det_tol = _default_tol(dtype, 1e-10, 1e-5)
    kernel = kernel or (lambda name, fn: fn)

    An, bn, inv, nonzero, const_infeasible, tol = _unit_rows(y0, A, b, tol_rel)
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
    """Run up to ``steps`` working-set steps from ``state`` (unit-norm rows ``A``, ``[Q]`` ``tol``).

    Stops when no problem runs; once fewer than ``compact_below`` of the problems still
    run, only those are stepped (a host sync per step). ``first``: ``state`` is
    :func:`~safe_coverage.shield.backends.planar.planar_init`'s. Returns the final
    state and ``[Q]`` how many steps each problem moved.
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
    """Exact batched projection ``argmin_y |y - y0|^2 s.t. A y <= b`` for ``n <= 2``.

    The working-set method of :mod:`~safe_coverage.shield.backends.planar`: each step
    adds the most violated row and solves the (at most three-row) sub-problem exactly,
    ``O(m)`` per step; the shield's problems end after 1-4 steps. The batch runs in
    lock-step; once fewer than ``compact_below`` of the problems still run, the finished
    ones are written out and dropped (a host sync per step).

    Args:
        y0: ``[B, n]`` point to project (``n <= 2``).
        A: ``[B, m, n]`` rows (zero rows are neutral when ``b >= 0``).
        b: ``[B, m]`` bounds.
        feas_tol: feasibility tolerance on unit-norm rows, relative to
            ``1 + |y0| + max|b|``; ``None`` picks 1e-9 (float64) or 1e-5 (float32).
        max_steps: step cap (``None``: ``2 m + 4``); problems still running after it
            get status ``MAX_ITER`` at their current point (exact on its working set).
        step_fn: replacement for :func:`~safe_coverage.shield.backends.planar.planar_step`
            (e.g. a compiled one).

    Returns:
        ``(y, mu, status, steps)``: ``[B, n]``, ``[B, m]`` multipliers of ``A y <= b``,
        ``[B]`` :class:`QPStatus` codes and ``[B]`` step counts.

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
    tol_rel = feas_tol if feas_tol is not None else _default_tol(dtype, 1e-9, 1e-5)
    cap = max_steps if max_steps is not None else 2 * m + 4
    An, bn, inv, nonzero, const_infeasible, tol = _unit_rows(y0, A, b, tol_rel)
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
    """Check every candidate against every row (see :func:`_enum_chunk`).

    Returns:
        ``(li, lj, i, j, feasible)`` of the chosen candidate per problem.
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


# --------------------------------------------------------------------------------------
# Dual active set (Goldfarb-Idnani) for projections (general n)
# --------------------------------------------------------------------------------------


def das_init(y0: Tensor, blocked: Tensor) -> tuple[Tensor, ...]:
    """The start of :func:`dual_active_set` for ``y0 [L, n]`` (nothing active).

    ``blocked [L, m]``: rows never to pick (zero rows). Returns
    ``(y, S, M, used, slot_row, u, active, p, up, code)``, the state :func:`das_step` steps.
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
    """One step of :func:`dual_active_set` for every problem (``running`` ones move).

    Returns the updated ``(y, S, M, used, slot_row, u, active, p, up, code, running)``.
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
    """Batched exact projection ``argmin_y |y - y0|^2 s.t. A y <= b`` for any ``n``.

    The dual active-set method of Goldfarb and Idnani (1983) for ``P = I``: it starts
    at the unconstrained optimum ``y0`` (dual feasible, no active row) and repeatedly
    takes the most violated row ``p`` and raises its multiplier, moving
    ``y <- y - t z`` along ``z``, the part of ``a_p`` orthogonal to the active rows,
    while the active multipliers change as ``u <- u - t r`` with
    ``(S S') r = S a_p`` (``S``: the active rows). The step is the smaller of the one
    that satisfies row ``p`` (then ``p`` joins the active set) and the one that drives
    an active multiplier to zero (that row leaves, and the step continues). Every step
    keeps ``y`` the exact projection onto the active rows with ``u >= 0`` and raises
    the dual objective, so the method ends, after about twice as many steps as rows
    are active at the optimum, exactly (up to round-off) at the KKT point; a row
    ``p`` that is a non-positive combination of the active rows proves the problem
    infeasible. At most ``n`` rows are active (they stay linearly independent), so
    each step solves one ``n x n`` system.

    The batch runs in lock-step; problems that finish are written out and dropped
    from the working set (a host sync per step).

    Args:
        y0: ``[B, n]`` point to project.
        A: ``[B, m, n]`` rows (zero rows are neutral when ``b >= 0``).
        b: ``[B, m]`` bounds.
        max_iter: step cap (``None``: ``4 * (n + 8)``); problems still running after
            it are returned with status ``MAX_ITER`` at their current, dual-feasible
            point (exact on its active rows, possibly violating others).
        feas_tol: feasibility tolerance on unit-norm rows, relative to
            ``1 + |y0| + max|b|``; ``None`` picks 1e-9 (float64) or 1e-5 (float32).
        step_fn: replacement for the step kernel :func:`das_step` (e.g. a compiled one).

    Returns:
        ``(y, mu, status, steps)``: ``[B, n]``, ``[B, m]`` multipliers of ``A y <= b``,
        ``[B]`` :class:`QPStatus` codes and ``[B]`` step counts.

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
    tol_rel = feas_tol if feas_tol is not None else _default_tol(dtype, 1e-9, 1e-5)
    lin_tol = _default_tol(dtype, 1e-10, 1e-5)  # |z|^2 below this: a_p depends on S
    cap = max_iter if max_iter is not None else 4 * (n + 8)

    An, bn, inv, nonzero, const_infeasible, tol = _unit_rows(y0, A, b, tol_rel)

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


# --------------------------------------------------------------------------------------
# Primal-dual interior point (general n)
# --------------------------------------------------------------------------------------


def _max_step(v: Tensor, dv: Tensor) -> Tensor:
    """Largest ``a <= 1`` with ``v + a dv >= 0`` per problem (``v > 0``)."""
    ratio = torch.where(
        dv < 0, -v / torch.where(dv < 0, dv, -torch.ones_like(dv)), torch.full_like(v, math.inf)
    )
    return ratio.amin(-1).clamp(max=1.0) if v.shape[-1] > 0 else torch.ones_like(v[..., 0])


def _ipm_iteration(
    P: Tensor,
    q: Tensor,
    G: Tensor,
    h: Tensor,
    x: Tensor,
    s: Tensor,
    z: Tensor,
    rd: Tensor,
    rp: Tensor,
    frozen: Tensor,
    reg: float,
    mu_min: float,
    floor: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One Mehrotra predictor-corrector step for every problem not ``frozen``.

    ``rd = P x + q + G'z`` and ``rp = G x + s - h`` are the current residuals (the
    caller has them from its convergence test).

    Returns:
        ``(x, s, z, chol_failed)``.
    """
    m = G.shape[1]
    Gt = G.transpose(1, 2)
    mu = (s * z).sum(-1, keepdim=True) / m
    w = z / s
    M = P + torch.einsum("bmi,bm,bmj->bij", G, w, G)
    eye = torch.eye(P.shape[-1], dtype=P.dtype, device=P.device)
    M = M + reg * (1.0 + M.diagonal(dim1=-2, dim2=-1).abs().amax(-1)).view(-1, 1, 1) * eye
    L, info = torch.linalg.cholesky_ex(M)
    failed = info > 0
    L = torch.where(failed.view(-1, 1, 1), eye.expand_as(L), L)

    def direction(rc: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        rhs = -rd + (Gt @ (rc / s - w * rp).unsqueeze(-1)).squeeze(-1)
        dx = torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)
        Gdx = (G @ dx.unsqueeze(-1)).squeeze(-1)
        ds = -rp - Gdx
        dz = w * (rp + Gdx) - rc / s
        return dx, ds, dz

    sz = s * z
    dx, ds, dz = direction(sz)
    a = torch.minimum(_max_step(s, ds), _max_step(z, dz)).unsqueeze(-1)
    mu_aff = ((s + a * ds) * (z + a * dz)).sum(-1, keepdim=True) / m
    sigma = (mu_aff / mu).clamp(0.0, 1.0) ** 3
    dx, ds, dz = direction(sz + ds * dz - (sigma * mu).clamp_min(mu_min))
    a = (0.99 * torch.minimum(_max_step(s, ds), _max_step(z, dz))).clamp(max=1.0).unsqueeze(-1)
    a = torch.where((frozen | failed).unsqueeze(-1), torch.zeros_like(a), a)
    x = x + a * dx
    s = (s + a * ds).clamp_min(floor)
    z = (z + a * dz).clamp_min(floor)
    return x, s, z, failed


def _polish(
    P: Tensor, q: Tensor, G: Tensor, h: Tensor, x: Tensor, s: Tensor, z: Tensor, tol: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Re-solve each problem on the IPM's active set exactly; keep it where KKT holds.

    The active set is guessed as the (at most ``n``) rows with the largest ``z / s``
    among those with ``z > s``; the equality-constrained QP on it is solved through
    the ``k x k`` system ``(G_A P^-1 G_A') lam = G_A P^-1 (-q) - h_A``. The polished
    point is accepted only if it is primal feasible and ``lam >= 0`` (within ``tol``),
    i.e. only if it satisfies the KKT conditions of the full problem.

    Returns:
        ``(x, z, accepted)``.
    """
    B, m, n = G.shape
    k = min(n, m)
    vals, idx = (z / s).topk(k, dim=-1)
    act = vals > 1.0
    GK = G.gather(1, idx.unsqueeze(-1).expand(B, k, n))
    hK = h.gather(1, idx)
    LP, info_p = torch.linalg.cholesky_ex(P)
    Y = torch.cholesky_solve(GK.transpose(1, 2), LP)  # P^-1 G_K'   [B, n, k]
    xu = torch.cholesky_solve(-q.unsqueeze(-1), LP).squeeze(-1)
    both = act.unsqueeze(-1) & act.unsqueeze(-2)
    eye = torch.eye(k, dtype=P.dtype, device=P.device)
    S = torch.where(both, GK @ Y, torch.zeros_like(both, dtype=P.dtype)) + torch.diag_embed(
        (~act).to(P.dtype)
    )
    rhs = torch.where(act, (GK @ xu.unsqueeze(-1)).squeeze(-1) - hK, torch.zeros_like(hK))
    LS, info_s = torch.linalg.cholesky_ex(S)
    LS = torch.where((info_s > 0).view(B, 1, 1), eye.expand(B, k, k), LS)
    lam = torch.cholesky_solve(rhs.unsqueeze(-1), LS).squeeze(-1)
    lam = torch.where(act, lam, torch.zeros_like(lam))
    xp = xu - (Y @ lam.unsqueeze(-1)).squeeze(-1)
    scale = 1.0 + h.abs().amax(-1) + xp.abs().amax(-1)
    viol = ((G @ xp.unsqueeze(-1)).squeeze(-1) - h).amax(-1)
    ok = (
        (info_p == 0)
        & (info_s == 0)
        & torch.isfinite(xp).all(-1)
        & (viol <= tol * scale)
        & (lam >= -tol * (1.0 + lam.abs().amax(-1, keepdim=True))).all(-1)
    )
    zp = torch.zeros_like(z).scatter(1, idx, lam.clamp_min(0.0))
    x = torch.where(ok.unsqueeze(-1), xp, x)
    z = torch.where(ok.unsqueeze(-1), zp, z)
    return x, z, ok


def interior_point(
    P: Tensor,
    q: Tensor,
    G: Tensor,
    h: Tensor,
    *,
    max_iter: int = 50,
    eps: float | None = None,
    eps_inf: float | None = None,
    polish: bool = True,
    step_fn: Callable[..., tuple[Tensor, ...]] | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Batched primal-dual interior point for ``min 0.5 x'Px + q'x s.t. G x <= h``.

    Args:
        P: ``[B, n, n]`` SPD Hessians.
        q: ``[B, n]``.
        G: ``[B, m, n]`` (``m >= 1``; neutral rows ``0 x <= 1`` are fine).
        h: ``[B, m]``.
        max_iter: iteration cap.
        eps: tolerance on the scaled primal residual, dual residual and largest
            complementarity product; ``None``: 1e-10 (float64) or 1e-6 (float32).
        eps_inf: primal infeasibility certificate tolerance; ``None``: 1e-9 / 1e-5.
        polish: re-solve on the final active set (see :func:`_polish`).
        step_fn: replacement for the iteration kernel (e.g. a compiled one).

    Returns:
        ``(x, z, status, iterations, polished)`` with ``status`` the ``[B]``
        :class:`QPStatus` codes, ``iterations`` the ``[B]`` iteration counts and
        ``polished`` where the active-set polish was accepted.

    Examples:
        >>> import torch
        >>> P = torch.eye(3, dtype=torch.float64).expand(1, 3, 3)
        >>> q = -torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
        >>> G = torch.ones(1, 1, 3, dtype=torch.float64)
        >>> h = torch.zeros(1, 1, dtype=torch.float64)
        >>> x, z, status, _, _ = interior_point(P, q, G, h)
        >>> [round(v, 9) + 0.0 for v in x[0].tolist()], round(z.item(), 9), status.tolist()
        ([-1.0, 0.0, 1.0], 2.0, [0])
    """
    B, m, n = G.shape
    dtype, dev = P.dtype, P.device
    eps = eps if eps is not None else _default_tol(dtype, 1e-10, 1e-6)
    eps_inf = eps_inf if eps_inf is not None else _default_tol(dtype, 1e-9, 1e-5)
    reg = _default_tol(dtype, 1e-14, 1e-9)
    step_fn = step_fn or _ipm_iteration

    # Unit-norm rows: scale-free tolerances and better conditioning.
    norm = rownorm(G)
    nz = norm > torch.finfo(dtype).tiny ** 0.5
    inv = torch.where(nz, 1.0 / torch.where(nz, norm, torch.ones_like(norm)), torch.ones_like(norm))
    G = G * inv.unsqueeze(-1)
    h = h * inv

    # CVXOPT-style start: (P + G'G) x = -q + G'h, s = h - G x, shifted to be positive.
    Gt = G.transpose(1, 2)
    M0 = P + Gt @ G
    L0, info0 = torch.linalg.cholesky_ex(M0)
    x = torch.cholesky_solve((-q + (Gt @ h.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1), L0).squeeze(
        -1
    )
    x = torch.where((info0 > 0).unsqueeze(-1), torch.zeros_like(x), x)
    s = h - (G @ x.unsqueeze(-1)).squeeze(-1)
    z = -s
    s = s + (1.0 - s.amin(-1, keepdim=True)).clamp_min(0.0)
    z = z + (1.0 - z.amin(-1, keepdim=True)).clamp_min(0.0)

    def merit(P: Tensor, q: Tensor, G: Tensor, h: Tensor, x: Tensor, s: Tensor, z: Tensor):
        """Largest scaled KKT residual per problem (converged when <= eps).

        Returns:
            ``(error, P x + q + G'z, G x + s - h, G'z)``.
        """
        Px = torch.einsum("bij,bj->bi", P, x)
        Gtz = torch.einsum("bmn,bm->bn", G, z)
        Gx = torch.einsum("bmn,bn->bm", G, x)
        q_scale, h_scale = q.abs().amax(-1), h.abs().amax(-1)
        rd = (Px + q + Gtz).abs().amax(-1)
        rd = rd / (
            1.0 + torch.maximum(torch.maximum(Px.abs().amax(-1), Gtz.abs().amax(-1)), q_scale)
        )
        rp = (Gx + s - h).abs().amax(-1) / (1.0 + torch.maximum(Gx.abs().amax(-1), h_scale))
        gap = (s * z).amax(-1) / (1.0 + (x * (Px + q)).sum(-1).abs())
        return torch.maximum(torch.maximum(rd, rp), gap), Px + q + Gtz, Gx + s - h, Gtz

    floor = torch.finfo(dtype).tiny ** 0.25  # s*z, s*z*z stay normal (no denormals)
    # Full-batch results, and the working set (problems still iterating). Once a
    # quarter of the working set has finished, it is compacted so that converged
    # problems stop costing work.
    out = {
        "x": x,
        "s": s,
        "z": z,
        "best_x": x,
        "best_z": z,
        "best_err": torch.full((B,), math.inf, dtype=dtype, device=dev),
        "status": torch.full((B,), _MAX_ITER, dtype=torch.long, device=dev),
        "iters": torch.zeros(B, dtype=torch.long, device=dev),
    }
    data = {"P": P, "q": q, "G": G, "h": h}
    work = dict(out)
    idx = torch.arange(B, device=dev)
    frozen = torch.zeros(B, dtype=torch.bool, device=dev)

    def write_back() -> None:
        for key, value in work.items():
            out[key] = out[key].index_copy(0, idx, value)

    for _ in range(max_iter + 1):
        w, d = work, data
        err, r_dual, r_prim, Gtz = merit(d["P"], d["q"], d["G"], d["h"], w["x"], w["s"], w["z"])
        improved = (err < w["best_err"]) & ~frozen
        w["best_x"] = torch.where(improved.unsqueeze(-1), w["x"], w["best_x"])
        w["best_z"] = torch.where(improved.unsqueeze(-1), w["z"], w["best_z"])
        w["best_err"] = torch.where(improved, err, w["best_err"])
        conv = err <= eps
        z1 = w["z"].sum(-1)
        hz = (d["h"] * w["z"]).sum(-1) / z1
        infeasible = (hz < -eps_inf) & (Gtz.abs().amax(-1) / z1 <= eps_inf * hz.abs())
        finite = torch.isfinite(w["x"]).all(-1) & torch.isfinite(w["z"]).all(-1)
        finite = finite & torch.isfinite(w["s"]).all(-1)
        status = w["status"]
        status = torch.where(conv & ~frozen, torch.full_like(status, _SOLVED), status)
        status = torch.where(
            infeasible & ~conv & ~frozen, torch.full_like(status, _INFEASIBLE), status
        )
        status = torch.where(~finite & ~frozen, torch.full_like(status, _ERROR), status)
        w["status"] = status
        frozen = frozen | conv | infeasible | ~finite
        n_frozen = int(frozen.sum())
        if n_frozen == frozen.numel():
            break
        if n_frozen * 4 >= frozen.numel():
            write_back()
            keep = torch.nonzero(~frozen).squeeze(-1)
            idx = idx[keep]
            work = {key: value[keep] for key, value in work.items()}
            data = {key: value[keep] for key, value in data.items()}
            frozen, r_dual, r_prim = frozen[keep], r_dual[keep], r_prim[keep]
            w, d = work, data
        w["iters"] = w["iters"] + (~frozen).long()
        w["x"], w["s"], w["z"], failed = step_fn(
            d["P"],
            d["q"],
            d["G"],
            d["h"],
            w["x"],
            w["s"],
            w["z"],
            r_dual,
            r_prim,
            frozen,
            reg,
            0.1 * eps,
            floor,
        )
        w["status"] = torch.where(
            failed & ~frozen, torch.full_like(w["status"], _ERROR), w["status"]
        )
        frozen = frozen | failed
    write_back()
    s, status, iters = out["s"], out["status"], out["iters"]
    # Converged/infeasible problems were frozen at their final iterate; the others
    # (iteration cap, numerical trouble) return their best iterate.
    x, z = out["best_x"], out["best_z"]
    polished = torch.zeros(B, dtype=torch.bool, device=dev)
    if polish:
        # A polished point that passes the KKT check is optimal, whatever the IPM said.
        x, z, polished = _polish(P, q, G, h, x, s, z, eps)
        status = torch.where(polished, torch.full_like(status, _SOLVED), status)
    z = z * inv
    return x, z, status, iters, polished


# --------------------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------------------

_COMPILED: dict[str, Callable[..., Any]] = {}
_COMPILE_FAILED: dict[str, str] = {}


def _compiled(key: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    """``torch.compile(fn)`` once per process; eager ``fn`` after a failure (warned once)."""
    if key in _COMPILE_FAILED:
        return fn
    if key not in _COMPILED:
        # torch 2.13 CPU: the vectorised C++ codegen failed on such kernels in a probe
        # (DESIGN.md) and was slower here when it worked; scalar codegen (simdlen 1)
        # works. Scoped to these kernels via ``options``: the process-wide inductor
        # config is left alone.
        _COMPILED[key] = torch.compile(fn, dynamic=True, options={"cpp.simdlen": 1})
    compiled = _COMPILED[key]

    def call(*args: Any) -> Any:
        if key in _COMPILE_FAILED:
            return fn(*args)
        try:
            return compiled(*args)
        except Exception as exc:  # compilation errors surface on the first call
            _COMPILE_FAILED[key] = f"{type(exc).__name__}: {exc}"
            warnings.warn(
                f"torch.compile of the torch QP backend's {key} kernel failed; running eager "
                f"({_COMPILE_FAILED[key][:300]})",
                RuntimeWarning,
                stacklevel=3,
            )
            return fn(*args)

    return call


class TorchBackend(QPBackend):
    """Torch-native batched QP backend (exact enumeration for ``n <= 2``, dual active set otherwise).

    Args:
        method: ``"auto"`` (enumeration if ``n <= 2`` and ``m <= enumerate_max_rows``,
            else the dual active set), ``"enumerate"`` (requires ``n <= 2``),
            ``"planar"`` (:func:`planar_projection`, requires ``n <= 2``; the shield's
            decentralized step runs it inside its own graph, see ``CBFShield``),
            ``"active-set"`` (:func:`dual_active_set`) or ``"ipm"``
            (:func:`interior_point`).
        enumerate_max_rows: above this many rows ``"auto"`` uses the active set for
            ``n <= 2`` too. Enumeration costs ``O(m^2)`` per QP (its dual pass), an
            active-set step ``O(m n + n^2)``.
        feas_tol: feasibility tolerance of enumeration and active set (``None``: 1e-9
            float64, 1e-5 float32), relative to the problem's scale, on unit-norm rows.
        eps: IPM convergence tolerance (``None``: 1e-10 float64, 1e-6 float32).
        max_iter: IPM iteration cap / active-set and planar step cap (``None``: 50 for
            the IPM, ``4 (n + 8)`` steps for the active set, ``2 m + 4`` for planar).
        polish: after the IPM, re-solve on its active set and keep the result where
            it passes the KKT check (makes the IPM exact up to round-off).
        ipm_dtype: working dtype of the general-``n`` methods (IPM and active set):
            ``"float64"`` (float32 problems are solved in float64 and the result cast
            back; in float32 the IPM's normal equations lose definiteness near the
            solution and 1-12% of joint-shield QPs end in ``ERROR`` or ~1e-2 off) or
            ``"input"`` (the problem's dtype).
        chunk_elements: enumeration memory cap (elements per candidate chunk).
        compile: wrap the kernels in :func:`torch.compile` (lazily, cached).

    Examples:
        >>> import torch
        >>> from safe_coverage.shield.qp import QPProblem
        >>> G = torch.tensor([[[1.0, 1.0]]])
        >>> h = torch.tensor([[1.0]])
        >>> sol = TorchBackend().solve(QPProblem.projection(torch.tensor([[1.0, 1.0]]), G, h))
        >>> sol.x, sol.status
        (tensor([[0.5000, 0.5000]]), tensor([0]))
    """

    name = "torch"
    batched = True
    default_settings: ClassVar[dict[str, Any]] = {
        "method": "auto",
        "enumerate_max_rows": 64,
        "feas_tol": None,
        "eps": None,
        "max_iter": None,
        "polish": True,
        "ipm_dtype": "float64",
        "chunk_elements": 1 << 22,
        "compile": False,
    }
    _methods = ("auto", "enumerate", "planar", "active-set", "ipm")
    _ipm_dtypes = ("float64", "input")

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        for key, allowed in (("method", self._methods), ("ipm_dtype", self._ipm_dtypes)):
            if self.settings[key] not in allowed:
                raise ValueError(
                    f"TorchBackend {key} must be one of {allowed}, got {self.settings[key]!r}"
                )

    def _kernel(self, key: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        return _compiled(key, fn) if self.settings["compile"] else fn

    def _solve(self, problem: QPProblem) -> RawSolution:
        B, n, m = problem.batch_size, problem.n_vars, problem.n_constraints
        method = self.settings["method"]
        if method == "auto":
            small = n <= 2 and m <= self.settings["enumerate_max_rows"]
            method = "enumerate" if small else "active-set"
        if method in ("enumerate", "planar") and n > 2:
            raise ValueError(f"TorchBackend(method={method!r}) needs n <= 2 variables, got n={n}")
        in_dtype = problem.P.dtype
        if method not in ("enumerate", "planar") and self.settings["ipm_dtype"] == "float64":
            problem = problem.to(dtype=torch.float64)
        P, q, G, h = problem.P, problem.q, problem.G, problem.h
        if method == "ipm" and m > 0:
            x, z, status, iters, polished = interior_point(
                P,
                q,
                G,
                h,
                max_iter=self.settings["max_iter"] or 50,
                eps=self.settings["eps"],
                polish=self.settings["polish"],
                step_fn=self._kernel("ipm", _ipm_iteration),
            )
            info = {"method": "ipm", "iterations": iters, "polished": polished}
            return RawSolution(x.to(in_dtype), status, z.to(in_dtype), info)
        y0, A, L, chol_ok = projection_form(P, q, G)
        extra: dict[str, Any] = {}
        if m == 0:
            y, z = y0, torch.zeros(B, 0, dtype=P.dtype, device=P.device)
            status = torch.full((B,), _SOLVED, device=P.device)
            method = "unconstrained"
        elif method == "planar":
            y, z, status, steps = planar_projection(
                y0,
                A,
                h,
                feas_tol=self.settings["feas_tol"],
                max_steps=self.settings["max_iter"],
                step_fn=self._kernel("planar", planar_step),
            )
            extra["iterations"] = steps
        elif method == "enumerate":
            y, z, feasible = enumerate_projection(
                y0,
                A,
                h,
                feas_tol=self.settings["feas_tol"],
                chunk_elements=self.settings["chunk_elements"],
                kernel=self._kernel,
            )
            status = torch.where(
                feasible,
                torch.full((B,), _SOLVED, device=P.device),
                torch.full((B,), _INFEASIBLE, device=P.device),
            )
        else:
            y, z, status, steps = dual_active_set(
                y0,
                A,
                h,
                max_iter=self.settings["max_iter"],
                feas_tol=self.settings["feas_tol"],
                step_fn=self._kernel("active-set", das_step),
            )
            extra["iterations"] = steps
        x = from_projection(y, L)
        status = torch.where(chol_ok, status, torch.full_like(status, _ERROR))
        return RawSolution(x.to(in_dtype), status, z.to(in_dtype), {"method": method, **extra})


def projection_form(
    P: Tensor, q: Tensor, G: Tensor
) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
    """``min 1/2 x'Px + q'x s.t. Gx <= h`` as the projection ``min |y - y0|^2 s.t. Ay <= h``.

    ``y = L'x`` with ``P = LL'``. Returns ``(y0, A, L, chol_ok)``; ``L`` is ``None`` when
    ``P = I`` (then ``y0 = -q``, ``A = G``); ``chol_ok [B]`` is false where ``P`` is not
    positive definite (``L = I`` there: the caller reports ``ERROR``).
    """
    B, n = q.shape
    eye = torch.eye(n, dtype=P.dtype, device=P.device)
    chol_ok = torch.ones(B, dtype=torch.bool, device=P.device)
    if bool((P == eye).all()):
        return -q, G, None, chol_ok
    L, info = torch.linalg.cholesky_ex(P)
    chol_ok = info == 0
    L = torch.where(chol_ok.view(B, 1, 1), L, eye.expand(B, n, n))
    y0 = -torch.linalg.solve_triangular(L, q.unsqueeze(-1), upper=False).squeeze(-1)
    # A = G L^{-T}  <=>  A' = L^{-1} G'
    A = torch.linalg.solve_triangular(L, G.transpose(1, 2), upper=False).transpose(1, 2)
    return y0, A, L, chol_ok


def from_projection(y: Tensor, L: Tensor | None) -> Tensor:
    """``x = L'^{-1} y``, the inverse of :func:`projection_form` (``L = None``: ``x = y``)."""
    if L is None:
        return y
    return torch.linalg.solve_triangular(L.transpose(1, 2), y.unsqueeze(-1), upper=True).squeeze(-1)

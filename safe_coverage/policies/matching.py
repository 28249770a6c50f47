r"""Greedy matching of a batched cost `[B, N, M]` in rounds of locally dominant pairs.

The sequential greedy matching takes the cheapest (row, column) pair, removes its row
and its column, and repeats; ties go to the first pair in the flat order `i * M + j`
(what `argmin` over `[B, N * M]` returns). Under that order, lexicographic in
`(c_ij, i * M + j)`, every pair is distinct, and the greedy matching is the union of
rounds in which every remaining pair that is the minimum of its row *and* of its column
is matched at once (a *locally dominant* pair; the smallest remaining pair always is
one, so every round matches at least one). Within a row the flat order is the column
order and within a column the row order, so a row's minimum is its first minimal
column and a column's minimum its first minimal row.

A round reads only what changed:

* every row keeps a list of its `K` cheapest columns in that order (`topk`, re-sorted by
  `(c, j)`; where a tie straddles the cut, the tied entries are left out, so a list is
  always an exact prefix of the row). A row's minimum over the unclaimed columns is its
  list's first unclaimed entry; a row whose list runs out is re-listed over the
  unclaimed columns;
* a column's minimum over the free rows is computed only for the columns some row
  picks, and kept until that row is matched (removing rows cannot move a column's
  minimum otherwise).

Entries are finite or `+inf` (`inf`: not allowed); a row whose cheapest unclaimed
column is `inf` stays unmatched (`-1`).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["LIST_LENGTH", "SEQUENTIAL_UP_TO", "greedy_assignment"]

LIST_LENGTH = 64
"""`K`: how many of its cheapest columns a row lists at a time."""

SEQUENTIAL_UP_TO = 64
"""Teams of at most this many rows run the `N` global `argmin` rounds themselves (fewer
tensor operations at the paper's sizes); larger ones the locally dominant rounds."""

_INF = float("inf")


def _row_lists(rows: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """The `k` smallest entries of each row of `rows [R, M]` in the order `(value, column)`:
    their columns `[R, k]` and whether each is usable `[R, k]` (`False` for the entries
    tied with the `k`-th value where the tie goes on past the list)."""
    M = rows.shape[-1]
    more = k < M  # one entry past the list tells whether a tie straddles its end
    val, col = rows.topk(k + more, dim=-1, largest=False, sorted=True)
    if more:
        straddles = val[:, -1:] == val[:, -2:-1]
        val, col = val[:, :-1], col[:, :-1]
    order = col.argsort(-1)
    val, col = val.gather(-1, order), col.gather(-1, order)
    order = val.argsort(dim=-1, stable=True)
    val, col = val.gather(-1, order), col.gather(-1, order)
    if not more:
        return col, torch.ones_like(col, dtype=torch.bool)
    return col, ~(straddles & (val == val[:, -1:]))


def greedy_assignment(cost: Tensor) -> Tensor:
    """Sequential greedy matching of a cost `[B, N, M]` (finite, or `inf`: not allowed):
    the cheapest (UAV, PoI) pair first, both removed, ties to the first flat index;
    PoI index `[B, N]` (`-1`: none left). Up to `SEQUENTIAL_UP_TO` rows: `N` rounds of
    one `argmin` over `[B, N * M]`; above: the rounds of locally dominant pairs (module
    docstring), the same matching."""
    if cost.shape[1] <= SEQUENTIAL_UP_TO:
        return _greedy_sequential(cost)
    return _greedy_dominant(cost)


def _greedy_sequential(cost: Tensor) -> Tensor:
    """`greedy_assignment` as `N` rounds of a global `argmin` (`O(N^2 M)`)."""
    B, N, M = cost.shape
    idx = torch.full((B, N), -1, dtype=torch.long, device=cost.device)
    if N == 0 or M == 0:
        return idx
    c = cost.detach().clone()
    rows = torch.arange(B, device=cost.device)
    for _ in range(N):
        flat = c.reshape(B, N * M)
        best = flat.argmin(-1)
        ok = torch.isfinite(flat[rows, best])
        i, j = best // M, best % M
        idx[rows[ok], i[ok]] = j[ok]
        c[rows[ok], i[ok], :] = _INF  # the UAV is taken
        c[rows[ok], :, j[ok]] = _INF  # the PoI is claimed
    return idx


def _greedy_dominant(cost: Tensor) -> Tensor:
    """`greedy_assignment` in rounds of locally dominant pairs."""
    B, N, M = cost.shape
    dev = cost.device
    idx = torch.full((B, N), -1, dtype=torch.long, device=dev)
    if N == 0 or M == 0:
        return idx
    c = cost.detach()
    flat = c.reshape(B * N, M)
    k = min(LIST_LENGTH, M)
    env_of = torch.arange(B, device=dev).repeat_interleave(N)  # [B*N]
    uav_of = torch.arange(N, device=dev).repeat(B)
    col_free = torch.ones(B, M, dtype=torch.bool, device=dev)
    row_free = torch.ones(B, N, dtype=torch.bool, device=dev)
    best_row = torch.full((B, M), -1, dtype=torch.long, device=dev)  # a column's cached minimum
    lists, usable = _row_lists(flat, k)
    live = torch.arange(B * N, device=dev)  # rows still unmatched and not dead
    while live.numel():
        b = env_of[live]
        ok = usable[live] & col_free[b.unsqueeze(-1), lists[live]]
        out = ~ok.any(-1)
        if out.any():  # re-list the rows whose list ran out, over the unclaimed columns
            r = live[out]
            rows = flat[r].masked_fill(~col_free[env_of[r]], _INF)
            lists[r], usable[r] = _row_lists(rows, k)
            ok[out] = usable[r] & col_free[env_of[r].unsqueeze(-1), lists[r]]
        pick = lists[live].gather(-1, ok.to(torch.uint8).argmax(-1, keepdim=True)).squeeze(-1)
        if out.any():  # a tie over the whole new list: the row's first minimal column
            tied = ~ok[out].any(-1)
            if tied.any():
                sub = out.nonzero().squeeze(-1)[tied]
                pick[sub] = rows[tied].argmin(-1)
        alive = torch.isfinite(flat[live, pick]) & col_free[b, pick]
        row_free[env_of[live[~alive]], uav_of[live[~alive]]] = False  # no finite column left
        live, b, pick = live[alive], b[alive], pick[alive]
        if not live.numel():
            break
        # the minimum over the free rows of every picked column whose cache is stale
        cached = best_row[b, pick]
        stale = (cached < 0) | ~row_free[b, cached.clamp_min(0)]
        if stale.any():
            sb, sj = b[stale], pick[stale]
            key = sb * M + sj
            key, first = _unique_first(key)
            sb, sj = sb[first], sj[first]
            col = c[sb, :, sj].masked_fill(~row_free[sb], _INF)  # [S, N]
            best_row[sb, sj] = col.argmin(-1)
        i = uav_of[live]
        won = best_row[b, pick] == i
        b, i, j = b[won], i[won], pick[won]
        idx[b, i] = j
        row_free[b, i] = False
        col_free[b, j] = False
        if not won.any():
            raise ValueError("greedy_assignment: the cost must be finite or +inf (it has NaN)")
        live = live[~won]
    return idx


def _unique_first(key: Tensor) -> tuple[Tensor, Tensor]:
    """The distinct values of `key [S]` and the position of each one's first occurrence."""
    uniq, inv = torch.unique(key, return_inverse=True)
    first = torch.full_like(uniq, key.numel())
    first.scatter_reduce_(0, inv, torch.arange(key.numel(), device=key.device), "amin")
    return uniq, first

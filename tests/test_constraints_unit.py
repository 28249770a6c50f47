"""Constraint-builder helpers on configurations worked out by hand.

Which communication edges are critical (Definition 1), which the triangle rule drops
(Remark 2), in both of their forms (pairs `i < j` and `[B, N, N]` matrices), on
positions whose distances are written in the comments.
"""

from __future__ import annotations

import torch

from safe_coverage.shield import DoubleIntegrator
from safe_coverage.shield.constraints import ConnectivityBuilder, ShieldState, critical_edges

D = torch.float64
DYN = DoubleIntegrator(0.5, 1.0, 2.0)


def matrix(n: int, edges) -> torch.Tensor:
    m = torch.zeros(n, n, dtype=torch.bool)
    for i, j in edges:
        m[i, j] = m[j, i] = True
    return m


def critical_matrix(builder: ConnectivityBuilder, s: ShieldState):
    """The builder's `(critical, kept)` pairs as bool `[B, N, N]` matrices."""
    crit, kept = builder.critical_pairs(s)
    return s.pairs_to_matrix(crit, False), s.pairs_to_matrix(kept, False)


def two_teams() -> ShieldState:
    """Env 0: a line 0 - 1 - 2, 5 m apart, with agent 3 half-way between 0 and 1
    (2.5 m from both: their common near neighbour). Env 1: a triangle with sides
    5, 5.15, 5.15 and agent 3 out of everyone's range."""
    x = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [2.5, 0.0]],
                      [[0.0, 0.0], [5.0, 0.0], [2.5, 4.5], [2.5, -20.0]]], dtype=D)
    return ShieldState(x, torch.zeros_like(x), x.new_zeros(2, 0, 2), DYN)


def test_critical_pairs_by_hand():
    s = two_teams()
    crit, kept = critical_matrix(ConnectivityBuilder(6.0, 3.0), s)
    assert crit.dtype == kept.dtype == torch.bool and crit.shape == (2, 4, 4)
    # env 0: 0-1 share the near neighbour 3; 0-3 and 1-3 are near; 0-2 (10 m), 2-3
    # (7.5 m) are out of range: only 1-2 is critical
    assert torch.equal(crit[0], matrix(4, [(1, 2)])) and torch.equal(kept[0], crit[0])
    # env 1: all three triangle edges are far with no common near neighbour; the
    # strictly shortest, 0-1 (5 m < 5.15 m), is dropped
    assert torch.equal(crit[1], matrix(4, [(0, 1), (0, 2), (1, 2)]))
    assert torch.equal(kept[1], matrix(4, [(0, 2), (1, 2)]))
    # another builder on a fresh state: every triangle rule off, every far pair critical
    all_crit, all_kept = critical_matrix(
        ConnectivityBuilder(6.0, 3.0, triangle_rule=False), two_teams())
    assert torch.equal(all_crit, crit) and torch.equal(all_kept, crit)


def test_critical_pairs_count_neighbours_up_to_the_neighbour_radius():
    s = two_teams()
    crit, kept = critical_matrix(ConnectivityBuilder(6.0, 3.0, neighbour_radius=11.0), s)
    # env 0 with neighbours up to 11 m: 0-2 (10 m) and 2-3 (7.5 m) are far too, and 2
    # has no near neighbour; 0-1 still shares 3; no triangle is all critical
    assert torch.equal(crit[0], matrix(4, [(0, 2), (1, 2), (2, 3)]))
    assert torch.equal(kept[0], crit[0])


def test_critical_pairs_agree_with_critical_edges():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(16, 6, 2, generator=g, dtype=D) * 12
    for rule in (True, False):
        s = ShieldState(x, torch.zeros_like(x), x.new_zeros(16, 0, 2), DYN)
        crit, kept = critical_matrix(ConnectivityBuilder(6.0, 3.0, triangle_rule=rule), s)
        ref_crit, ref_kept = critical_edges(torch.cdist(x, x).square(), 6.0, 3.0,
                                            triangle_rule=rule)
        assert torch.equal(crit, ref_crit) and torch.equal(kept, ref_kept)
        assert crit.any() and (rule or torch.equal(crit, kept))


def test_a_builder_made_after_another_is_freed_never_reads_its_cached_results():
    # CPython hands a freed object's memory (and so its id) to the next object of that
    # size: the builders' per-step memo must not mistake the new builder for the old one
    s = two_teams()
    want, _ = critical_matrix(ConnectivityBuilder(6.0, 3.0, triangle_rule=False), two_teams())
    reused = 0
    for _ in range(20):
        old = ConnectivityBuilder(6.0, 3.0)
        critical_matrix(old, s)
        old_id = id(old)
        del old
        new = ConnectivityBuilder(6.0, 3.0, triangle_rule=False)
        reused += id(new) == old_id
        crit, _ = critical_matrix(new, s)
        assert torch.equal(crit, want)
    assert reused == 0  # the memo entry keeps the old builder alive, so its id stays taken

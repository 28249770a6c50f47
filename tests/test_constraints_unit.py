"""The constraint builders and their helpers on configurations worked out by hand.

Which communication edges are critical (Definition 1) and which the triangle rule drops
(Remark 2); the rows' arithmetic, the pair index and the step's state; the input, speed,
boundary, obstacle and collision builders; the inscribed polygons and the chord fan (judged
in numpy); the builders' per-step memo. The numbers are written in the comments.
"""

from __future__ import annotations

import math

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


# --- rows.py: the arithmetic on QP rows --------------------------------------------------


def test_dot_sqnorm_and_clamp_tiny_by_hand():
    from safe_coverage.shield.constraints.rows import clamp_tiny, dot, sqnorm

    a = torch.tensor([[1.0, 2.0], [3.0, -4.0]], dtype=D)
    b = torch.tensor([3.0, 5.0], dtype=D)  # broadcast over the rows of a
    assert dot(a, b).tolist() == [13.0, -11.0]  # 1*3 + 2*5, 3*3 - 4*5
    assert sqnorm(a).tolist() == [5.0, 25.0]
    for dtype, tiny in ((torch.float64, 2.2250738585072014e-308), (torch.float32, 2.0**-126)):
        x = torch.tensor([0.0, -1.0, 3.0], dtype=dtype)
        assert clamp_tiny(x).tolist() == [tiny, tiny, 3.0]


def test_rows_refuse_bad_layouts_naming_the_field():
    import pytest

    from safe_coverage.shield.constraints import Rows

    g, h = torch.zeros(1, 2, 3, 2), torch.zeros(1, 2, 3)
    ok = torch.ones(1, 2, 3, dtype=torch.bool)
    rows = Rows(g, h, ok, "pair")
    gg, hh, mm = rows
    assert gg is g and hh is h and mm is ok and rows.norm is None
    with pytest.raises(ValueError, match=r"Rows.coupling='agents'; accepted values: 'agent', 'pair'"):
        Rows(g, h, ok, "agents")
    for bad in (torch.zeros(2, 3, 2), torch.zeros(1, 2, 3, 3), torch.zeros(1, 2, 4, 2)):
        with pytest.raises(ValueError, match=r"Rows.g must be \[B, N\|P, r, 2\] matching h \(1, 2, 3\)"):
            Rows(bad, h, ok, "agent")
    for bad in (ok.float(), torch.ones(1, 2, 2, dtype=torch.bool)):
        with pytest.raises(ValueError, match=r"Rows.mask must be a bool tensor of shape \(1, 2, 3\)"):
            Rows(g, h, bad, "agent")


def test_unit_rows_by_hand_with_every_kind_of_norm_hint():
    from safe_coverage.shield.constraints.rows import unit_rows

    g = torch.tensor([[[[3.0, 4.0], [0.0, 2.0]]]], dtype=D)  # [1, 1, 2, 2], norms 5 and 2
    h = torch.tensor([[[10.0, 1.0]]], dtype=D)
    want_g = [[[[0.6, 0.8], [0.0, 1.0]]]]
    for norm in (None, torch.tensor([[[5.0, 2.0]]], dtype=D)):
        ug, uh = unit_rows(g, h, norm)
        assert torch.allclose(ug, torch.tensor(want_g, dtype=D), rtol=0, atol=1e-15)
        assert torch.allclose(uh, torch.tensor([[[2.0, 0.5]]], dtype=D), rtol=0, atol=1e-15)
        for scale in (2.0, 3.0):
            ug, uh = unit_rows(g, h, norm, scale=scale)
            assert torch.allclose(ug, scale * torch.tensor(want_g, dtype=D), rtol=0, atol=1e-15)
            assert torch.allclose(uh, scale * torch.tensor([[[2.0, 0.5]]], dtype=D), rtol=0,
                                  atol=1e-15)
    # a norm hint broadcast over the rows, and a zero row scaled by 1 / sqrt(tiny) (finite)
    ug, uh = unit_rows(g, h, torch.tensor([[[2.0]]], dtype=D))
    assert ug.tolist() == [[[[1.5, 2.0], [0.0, 1.0]]]] and uh.tolist() == [[[5.0, 0.5]]]
    zg, zh = unit_rows(torch.zeros(1, 1, 1, 2, dtype=D), torch.ones(1, 1, 1, dtype=D), None)
    assert zg.tolist() == [[[[0.0, 0.0]]]] and zh.item() == 2.0**511  # tiny = 2**-1022
    # a float hint: 1 (and no scale) returns the rows themselves, else divides by it
    same = unit_rows(g, h, 1.0)
    assert same[0] is g and same[1] is h
    ug, uh = unit_rows(g, h, 1.0, scale=2.0)
    assert torch.equal(ug, 2 * g) and torch.equal(uh, 2 * h)
    ug, uh = unit_rows(g, h, 4.0, scale=2.0)
    assert torch.equal(ug, g / 2) and torch.equal(uh, h / 2)
    ug, uh = unit_rows(g, h, 0.5)
    assert torch.equal(ug, 2 * g) and torch.equal(uh, 2 * h)


def _obstacle_state() -> ShieldState:
    x = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]]], dtype=D)
    return ShieldState(x, torch.zeros_like(x), torch.tensor([[[1.5, 1.0]]], dtype=D), DYN)


def test_no_builder_made_after_another_is_freed_reads_its_cached_rows():
    # the same id-reuse check for every builder that memoises under its id: two builders of
    # a class with different parameters; the later one must get its own rows
    from safe_coverage.shield.constraints import (
        BoundaryBuilder,
        CollisionBuilder,
        InputBound,
        ObstacleBuilder,
        VelocityLimit,
    )

    makers = {
        "input": (lambda: InputBound(2.0), lambda: InputBound(3.0)),
        "velocity": (lambda: VelocityLimit(1.0), lambda: VelocityLimit(0.5)),
        "connectivity": (lambda: ConnectivityBuilder(6.0, 3.0),
                         lambda: ConnectivityBuilder(5.5, 3.0)),
        "boundary": (lambda: BoundaryBuilder((-5, -5), (5, 5)),
                     lambda: BoundaryBuilder((-6, -6), (6, 6))),
        "collision": (lambda: CollisionBuilder(0.5), lambda: CollisionBuilder(0.25)),
        "obstacle": (lambda: ObstacleBuilder(1.0), lambda: ObstacleBuilder(0.5)),
    }
    for name, (make_old, make_new) in makers.items():
        # every entry under a builder's id holds that builder (so the id stays taken)
        b, s = make_old(), _obstacle_state()
        b.stop_rows(s), b.local_rows(s), b.margin(s, s.u_stop)
        keys = [k for k in s.cache if k.endswith(f"/{id(b)}") or f"/{id(b)}/" in k]
        assert keys and all(s.cache[k][0] is b for k in keys), (name, keys)
        want = make_new().stop_rows(_obstacle_state()).h
        assert not torch.equal(want, make_old().stop_rows(_obstacle_state()).h), name
        s = _obstacle_state()
        reused = 0
        for _ in range(20):
            old = make_old()
            old.stop_rows(s)
            if name in ("collision", "obstacle"):
                old.local_rows(s)
            old_id = id(old)
            del old
            new = make_new()
            reused += id(new) == old_id
            assert torch.equal(new.stop_rows(s).h, want), name
            if name in ("collision", "obstacle"):
                fresh = make_new().local_rows(_obstacle_state())
                assert torch.equal(new.local_rows(s).h, fresh.h), name
            del new
        assert reused == 0, name  # the entries keep the old builders alive


# --- input_bound.py, velocity.py: the agent-level bounds on hand-worked states ---------------

SHRINK_COS8 = (1.0 - 1e-7) * math.cos(math.pi / 8)  # the inscribed 8-gon's inner radius factor


def _ring(start: float) -> torch.Tensor:
    """The 8-gon's unit normals with a vertex at angle `start`: `start + (2k + 1) pi / 8`."""
    ang = [start + (2 * k + 1) * math.pi / 8 for k in range(8)]
    return torch.tensor([[math.cos(a), math.sin(a)] for a in ang], dtype=D)


def _two_speeds(nominal=None) -> ShieldState:
    """dt 0.5: agent 0 at v = (0.5, 0), stop action (-1, 0); agent 1 at v = (0, -1.2),
    above v_max, stop action (0, 2.4) with norm 2.4 > u_max = 2."""
    x = torch.tensor([[[0.0, 0.0], [5.0, 0.0]]], dtype=D)
    v = torch.tensor([[[0.5, 0.0], [0.0, -1.2]]], dtype=D)
    return ShieldState(x, v, x.new_zeros(1, 0, 2), DYN, nominal=nominal)


def test_input_bound_by_hand():
    import pytest

    from safe_coverage.shield.constraints import InputBound

    b, s = InputBound(2.0), _two_speeds()
    assert b.sides == 8 and b.eta == 1.0 and b.extra_repr() == "u_max=2.0, sides=8"
    u = torch.tensor([[[1.0, 1.0], [0.0, 2.0]]], dtype=D)
    # max(u_max^2, ||u_stop||^2) - ||u||^2: 4 - 2 and 5.76 - 4
    assert torch.allclose(b.margin(s, u), torch.tensor([[[2.0], [1.76]]], dtype=D), atol=1e-12)
    # reach: max(u_max, ||u_stop||) + ||u_stop||
    assert torch.allclose(b.reach(s), torch.tensor([[3.0, 4.8]], dtype=D), atol=1e-12)
    # along u_stop + a d: a = -||d||^2, b = -2 u_stop . d, c = max(4, s2) - s2
    d = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]], dtype=D)
    qa, qb, qc = b.quadratic(s, d)
    assert qa.shape == (1, 2, 1)
    assert torch.allclose(torch.cat([qa, qb, qc], -1),
                          torch.tensor([[[-1.0, 2.0, 3.0], [-1.0, -4.8, 0.0]]], dtype=D), atol=1e-12)
    # the QP rows: the 8-gon with a vertex along u_stop, radius max(u_max, ||u_stop||)
    rows = b.stop_rows(s)
    assert rows.norm == 1.0 and rows.coupling == "agent" and bool(rows.mask.all())
    assert torch.allclose(rows.g[0, 0], _ring(math.pi), atol=1e-12)
    assert torch.allclose(rows.g[0, 1], _ring(math.pi / 2), atol=1e-12)
    cos_k = torch.tensor([math.cos((2 * k + 1) * math.pi / 8) for k in range(8)], dtype=D)
    assert torch.allclose(rows.h[0, 0], 2.0 * SHRINK_COS8 - cos_k, atol=1e-12)
    assert torch.allclose(rows.h[0, 1], 2.4 * SHRINK_COS8 - 2.4 * cos_k, atol=1e-12)
    lin = b.linearize(s)  # the same rows in u: g . u <= r shrink cos(pi / 8)
    assert torch.equal(lin.g, rows.g)
    assert torch.allclose(lin.h, torch.tensor([2.0, 2.4], dtype=D).view(1, 2, 1).expand(1, 2, 8)
                          * SHRINK_COS8, atol=1e-12)
    assert InputBound(2.0, sides=5).normals.shape == (5, 2)
    # u_max = 3 covers both stop actions: 3 + ||u_stop||
    assert torch.allclose(InputBound(3.0).reach(s), torch.tensor([[4.0, 5.4]], dtype=D), atol=1e-12)
    # a float32 state gets float32 rows (the float64 normals follow the state)
    s32 = ShieldState(s.position.float(), s.velocity.float(), s.obstacles.float(), DYN)
    r32 = InputBound(2.0).stop_rows(s32)
    assert r32.g.dtype == r32.h.dtype == torch.float32
    assert torch.allclose(r32.g.double(), rows.g, atol=1e-6)
    for bad in ({"u_max": 0.0}, {"u_max": 2.0, "sides": 2}):
        with pytest.raises(ValueError, match=r"InputBound\.(u_max|sides)"):
            InputBound(**bad)


def test_velocity_limit_by_hand():
    import pytest

    from safe_coverage.shield.constraints import VelocityLimit

    b, s = VelocityLimit(1.0), _two_speeds()
    assert b.sides == 8 and b.eta == 1.0 and b.extra_repr() == "v_max=1.0, sides=8"
    assert b.speed == 1.0 and b.tightening(s) is None and b.reach(s) == 2.0  # v_max / dt
    # 1 - ||v + dt u||^2: v_1 = (1, 0) and (0, -1.2 + 0.5 * 2) = (0, -0.2)
    u = torch.tensor([[[1.0, 0.0], [0.0, 2.0]]], dtype=D)
    assert torch.allclose(b.margin(s, u), torch.tensor([[[0.0], [0.96]]], dtype=D), atol=1e-12)
    # along u_stop + a d: v_1 = a dt d, so a = -dt^2 ||d||^2, b = 0, c = v_max^2
    d = torch.tensor([[[2.0, 0.0], [0.0, 1.0]]], dtype=D)
    qa, qb, qc = b.quadratic(s, d)
    assert torch.allclose(torch.cat([qa, qb, qc], -1),
                          torch.tensor([[[-1.0, 0.0, 1.0], [-0.25, 0.0, 1.0]]], dtype=D), atol=1e-12)
    # no nominal: the vertex at angle 0; rows g . (u - u_stop) <= (v_max / dt) shrink cos(pi/8)
    rows = b.stop_rows(s)
    assert rows.norm == 1.0 and bool(rows.mask.all()) and rows.h.shape == (1, 2, 8)
    assert torch.allclose(rows.g[0, 0], _ring(0.0), atol=1e-12)
    assert torch.allclose(rows.h, torch.full((1, 2, 8), 2.0 * SHRINK_COS8, dtype=D), atol=1e-12)
    lin = b.linearize(s)  # in u: h + g . u_stop
    assert torch.allclose(lin.h[0, 0], 2.0 * SHRINK_COS8 + rows.g[0, 0] @ s.u_stop[0, 0], atol=1e-12)
    # a nominal: the vertex along its change from the stop action, (0, 1) and (-1, 0)
    nominal = torch.tensor([[[-1.0, 1.0], [-1.0, 2.4]]], dtype=D)
    rows = b.stop_rows(_two_speeds(nominal))
    assert torch.allclose(rows.g[0, 0], _ring(math.pi / 2), atol=1e-12)
    assert torch.allclose(rows.g[0, 1], _ring(math.pi), atol=1e-12)
    # a velocity error E: the disc v_max - E, tightened by 2 v_max E - E^2
    b.set_error(0.25)
    assert b.speed == 0.75 and b.reach(s) == 1.5
    t = b.tightening(s)
    assert t.shape == (1, 2, 1) and torch.allclose(t, torch.full_like(t, 0.4375), atol=1e-15)
    assert torch.allclose(b.stop_rows(_two_speeds()).h,
                          torch.full((1, 2, 8), 1.5 * SHRINK_COS8, dtype=D), atol=1e-12)
    fast = VelocityLimit(2.0)
    fast.set_error(0.5)  # 2 * 2 * 0.5 - 0.25
    assert torch.equal(fast.tightening(s), torch.full((1, 2, 1), 1.75, dtype=D))
    # a float32 state gets float32 rows (the float64 normals follow the state)
    s32 = ShieldState(s.position.float(), s.velocity.float(), s.obstacles.float(), DYN)
    r32 = VelocityLimit(1.0).stop_rows(s32)
    assert r32.g.dtype == r32.h.dtype == torch.float32
    for err in (1.0, 1.5):
        with pytest.raises(ValueError, match=r"VelocityLimit: the velocity error .* must be < v_max = 1.0"):
            VelocityLimit(1.0).set_error(err)
    for bad in ({"v_max": -1.0}, {"v_max": 1.0, "sides": 1}):
        with pytest.raises(ValueError, match=r"VelocityLimit\.(v_max|sides)"):
            VelocityLimit(**bad)


def test_boundary_builder_by_hand():
    import pytest

    from safe_coverage.shield.constraints import BoundaryBuilder

    b = BoundaryBuilder((0.0, 0.0), (20.0, 20.0), margin=0.2)
    assert b.bounds.tolist() == pytest.approx([19.8, -0.2, 19.8, -0.2], abs=1e-12)
    assert b.extra_repr() == "low=(0.0, 0.0), high=(20.0, 20.0), margin=0.2, eta=0.5"
    # dt 0.5: agent 0 at x (5, 7), v (0.4, -0.2), so xi = (5.2, 6.9); agent 1 at rest at (19, 0.5)
    x = torch.tensor([[[5.0, 7.0], [19.0, 0.5]]], dtype=D)
    v = torch.tensor([[[0.4, -0.2], [0.0, 0.0]]], dtype=D)
    s = ShieldState(x, v, x.new_zeros(1, 0, 2), DYN)
    h0 = torch.tensor([[[14.6, 5.0, 12.9, 6.7], [0.8, 18.8, 19.3, 0.3]]], dtype=D)  # +x -x +y -y
    assert torch.allclose(b.barrier(s), h0, atol=1e-12)
    assert b.tightening(s) is None
    # u_0 = (2, 0): xi_1 = xi + dt v + dt^2 u = (5.9, 6.8); u_1 = (0, -2): xi_1 = (19, 0)
    u = torch.tensor([[[2.0, 0.0], [0.0, -2.0]]], dtype=D)
    after = torch.tensor([[[13.9, 5.7, 13.0, 6.6], [0.8, 18.8, 19.8, -0.2]]], dtype=D)
    assert torch.allclose(b.margin(s, u), after - 0.5 * h0, atol=1e-12)
    # along u_stop + a d: linear, b = -dt^2 n . d, c = eta h
    d = torch.tensor([[[1.0, 2.0], [0.0, -4.0]]], dtype=D)
    qa, qb, qc = b.quadratic(s, d)
    assert torch.equal(qa, torch.zeros_like(qa))
    assert torch.allclose(qb, torch.tensor([[[-0.25, 0.25, -0.5, 0.5], [0.0, 0.0, 1.0, -1.0]]],
                                           dtype=D), atol=1e-12)
    assert torch.allclose(qc, 0.5 * h0, atol=1e-12)
    rows = b.stop_rows(s)  # dt^2 n . (u - u_stop) <= eta h
    assert rows.norm == 0.25 and rows.g.shape == (1, 2, 4, 2) and bool(rows.mask.all())
    assert torch.equal(rows.g[0, 1], 0.25 * torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0],
                                                          [0.0, -1.0]], dtype=D))
    assert torch.allclose(rows.h, 0.5 * h0, atol=1e-12)
    # in u: + dt^2 n . u_stop, u_stop = (-0.8, 0.4) and (0, 0)
    lin = b.linearize(s)
    assert torch.allclose(lin.h[0, 0], torch.tensor([7.1, 2.7, 6.55, 3.25], dtype=D), atol=1e-12)
    assert torch.allclose(lin.h[0, 1], 0.5 * h0[0, 1], atol=1e-12)
    # a position error E: every wall tightened by E
    b.set_error(0.1)
    assert torch.equal(b.tightening(s), torch.full_like(h0, 0.1))
    assert torch.allclose(b.stop_rows(ShieldState(x, v, x.new_zeros(1, 0, 2), DYN)).h,
                          0.5 * h0 - 0.1, atol=1e-12)
    assert BoundaryBuilder((0, 0), (1, 1), eta=1.0).extra_repr().endswith("margin=0.0, eta=1.0")
    # a box just wider than 2 * margin (0.5 > 0.4) is accepted
    assert BoundaryBuilder((0, 0), (0.5, 20), margin=0.2).bounds[1].item() == pytest.approx(-0.2)
    # a float32 state gets float32 barriers, margins, coefficients and rows
    s32 = ShieldState(x.float(), v.float(), x.new_zeros(1, 0, 2).float(), DYN)
    b32 = BoundaryBuilder((0.0, 0.0), (20.0, 20.0), margin=0.2)
    outs = [b32.barrier(s32), b32.margin(s32, u.float()), *b32.quadratic(s32, d.float()),
            b32.stop_rows(s32).g, b32.stop_rows(s32).h]
    assert all(o.dtype == torch.float32 for o in outs)
    assert torch.allclose(outs[0].double(), h0, atol=1e-5)
    refused = [
        (((0, 0, 0), (1, 1)), {}, r"BoundaryBuilder.low/high must be pairs \(x, y\)"),
        (((0, 0), (1,)), {}, r"BoundaryBuilder.low/high must be pairs \(x, y\)"),
        (((0, -math.inf), (1, 1)), {}, r"BoundaryBuilder.low/high must be finite"),
        (((0, 0), (1, math.nan)), {}, r"BoundaryBuilder.low/high must be finite"),
        (((0, 0), (0.4, 20)), {"margin": 0.2}, r"by more than 2 \* margin = 0.4 in both"),
        (((0, 0), (20, 0.4)), {"margin": 0.2}, r"BoundaryBuilder.high=\(20, 0.4\): must exceed"),
        (((0, 0), (20, 20)), {"margin": -0.1}, r"BoundaryBuilder.margin"),
    ]
    for args, kwargs, match in refused:
        with pytest.raises(ValueError, match=match):
            BoundaryBuilder(*args, **kwargs)


# --- state.py: the pair index and the step's state ---------------------------------------


def test_pair_index_by_hand():
    from safe_coverage.shield.constraints import PairIndex

    p = PairIndex(3)  # pairs (0, 1), (0, 2), (1, 2)
    assert p.n == 3 and p.n_pairs == 3 and p.i.tolist() == [0, 0, 1] and p.j.tolist() == [1, 2, 2]
    assert p.incidence.dtype == torch.float64
    assert p.incidence.tolist() == [[1, -1, 0], [1, 0, -1], [0, 1, -1]]
    assert p.slot_other.tolist() == [[1, 2], [0, 2], [0, 1]]
    assert p.slot_pair.tolist() == [[0, 1], [0, 2], [1, 2]]
    assert p.slot_sign.dtype == torch.float64
    assert p.slot_sign.tolist() == [[1, 1], [-1, 1], [-1, -1]]
    # pair (0, 1) with k = 2: (0, 2) and (1, 2); (0, 2) with k = 1: (0, 1), (1, 2); (1, 2), k = 0
    assert p.third_ik.tolist() == [[1], [0], [0]] and p.third_jk.tolist() == [[2], [2], [1]]
    q = PairIndex(4, dtype=torch.float32)
    assert q.incidence.dtype == q.slot_sign.dtype == torch.float32
    assert q.i.tolist() == [0, 0, 0, 1, 1, 2] and q.j.tolist() == [1, 2, 3, 2, 3, 3]
    assert q.slot_pair[3].tolist() == [2, 4, 5] and q.slot_sign[1].tolist() == [-1, 1, 1]
    assert q.third_ik[5].tolist() == [1, 3] and q.third_jk[5].tolist() == [2, 4]  # (2,3), k = 0, 1
    for n, shapes in ((1, ((1, 0), (0, 0))), (2, ((2, 1), (1, 0)))):
        r = PairIndex(n)
        assert tuple(r.slot_other.shape) == tuple(r.slot_pair.shape) == shapes[0]
        assert tuple(r.third_ik.shape) == tuple(r.third_jk.shape) == shapes[1]
        # empty index tensors are int64 too (index_select refuses float indices)
        idx = (r.slot_other, r.slot_pair, r.third_ik, r.third_jk)
        assert all(t.dtype == torch.long for t in idx)
    assert PairIndex(2).slot_pair.tolist() == [[0], [0]]
    t = q.tensors()
    assert sorted(t) == sorted(["i", "j", "incidence", "slot_pair", "slot_sign", "slot_other",
                                "third_ik", "third_jk"])
    back = PairIndex.from_tensors(4, t)
    assert back.n == 4 and all(getattr(back, k) is v for k, v in t.items())


def _three() -> ShieldState:
    """dt 0.5; agent 0 at (0, 0) moving at (2, 0), so xi_0 = (1, 0); agents 1, 2 at rest
    at (3, 0) and (0, 4)."""
    x = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]]], dtype=D)
    v = torch.tensor([[[2.0, 0.0], [0.0, 0.0], [0.0, 0.0]]], dtype=D)
    return ShieldState(x, v, torch.tensor([[[9.0, 9.0], [1.0, 1.0]]], dtype=D), DYN)


def test_shield_state_by_hand():
    import pytest

    from safe_coverage.shield.constraints.state import ShieldState as State

    s = _three()
    assert (s.batch_size, s.n_agents, s.n_obstacles) == (1, 3, 2)
    assert s.dtype == torch.float64 and s.device == torch.device("cpu")
    assert s.dt == 0.5 and s.dt2 == 0.25 and s.reach_bound() == math.inf
    assert s.xi.tolist() == [[[1.0, 0.0], [3.0, 0.0], [0.0, 4.0]]]
    assert s.u_stop.tolist() == [[[-4.0, 0.0], [0.0, 0.0], [0.0, 0.0]]]
    # xi + dt v + dt^2 u
    assert s.predict(torch.ones(1, 3, 2, dtype=D)).tolist() == [[[2.25, 0.25], [3.25, 0.25],
                                                                 [0.25, 4.25]]]
    assert s.pair_diff.tolist() == [[[-2.0, 0.0], [1.0, -4.0], [3.0, -4.0]]]
    assert s.pair_dist2.tolist() == [[4.0, 17.0, 25.0]]
    assert torch.allclose(s.pair_dist, torch.tensor([[2.0, 17**0.5, 5.0]], dtype=D), atol=1e-15)
    assert s.dist2.tolist() == [[[0, 4, 17], [4, 0, 25], [17, 25, 0]]]
    assert s.pairwise(s.u_stop).tolist() == [[[-4.0, 0.0], [-4.0, 0.0], [0.0, 0.0]]]
    assert s.to_slots(s.pair_dist2).tolist() == [[[4, 17], [4, 25], [17, 25]]]
    assert s.to_slots(s.pair_diff).shape == (1, 3, 2, 2)
    assert s.slot_diff.tolist() == [[[[-2, 0], [1, -4]], [[2, 0], [3, -4]], [[-1, 4], [-3, 4]]]]
    vals = torch.tensor([[1.0, 2.0, 3.0]], dtype=D)
    assert s.pairs_to_matrix(vals, -1).tolist() == [[[-1, 1, 2], [1, -1, 3], [2, 3, -1]]]
    assert s.pairs_to_matrix(vals).tolist() == [[[0, 1, 2], [1, 0, 3], [2, 3, 0]]]
    # the memo: one value per key (and owner); another owner recomputes
    calls = []
    first = s.memo("k", lambda: calls.append(1) or "a")
    assert (first, s.memo("k", lambda: "b"), calls) == ("a", "a", [1])
    owner = object()
    assert s.memo("k", lambda: "c", owner=owner) == "c" and s.memo("k", lambda: "d", owner) == "c"
    # a reach bound is returned as given; states of the same size share one pair index
    r = torch.ones(1, 3, dtype=D)
    assert State(s.position, s.velocity, s.obstacles, DYN, reach=r).reach_bound() is r
    assert State(s.position, s.velocity, s.obstacles, DYN, reach=2.0).reach_bound() == 2.0
    assert _three().pairs is s.pairs
    f32 = State(s.position.float(), s.velocity.float(), s.obstacles.float(), DYN)
    assert f32.pairs is not s.pairs and f32.pairs.incidence.dtype == torch.float32
    x = s.position
    refused = [
        ((x[0], x[0], s.obstacles), r"ShieldState.position must be \[B, N, 2\], got \(3, 2\)"),
        ((torch.zeros(1, 3, 3), torch.zeros(1, 3, 3), s.obstacles),
         r"ShieldState.position must be \[B, N, 2\], got \(1, 3, 3\)"),
        ((x, torch.zeros(1, 2, 2), s.obstacles),
         r"ShieldState.velocity must have the shape of position \(1, 3, 2\), got \(1, 2, 2\)"),
        ((x, x, torch.zeros(2, 1, 2)), r"ShieldState.obstacles must be \[B, K, 2\] with B=1, got \(2, 1, 2\)"),
        ((x, x, torch.zeros(1, 1, 3)), r"ShieldState.obstacles must be \[B, K, 2\] with B=1"),
        ((x, x, torch.zeros(1, 2)), r"ShieldState.obstacles must be \[B, K, 2\] with B=1"),
    ]
    for args, match in refused:
        with pytest.raises(ValueError, match=match):
            State(*args, DYN)


# --- obstacle.py --------------------------------------------------------------------------


def _near_obstacles() -> ShieldState:
    """dt 0.5; agent 0 at rest at (0, 0); agent 1 at (8, 0) moving at (2, 0), so xi_1 = (9, 0)
    and u_stop_1 = (-4, 0). Obstacles (3, 4), absent (NaN), (10, 0): squared distances
    25, -, 100 from xi_0 and 52, -, 1 from xi_1."""
    x = torch.tensor([[[0.0, 0.0], [8.0, 0.0]]], dtype=D)
    v = torch.tensor([[[0.0, 0.0], [2.0, 0.0]]], dtype=D)
    obs = torch.tensor([[[3.0, 4.0], [math.nan, math.nan], [10.0, 0.0]]], dtype=D)
    return ShieldState(x, v, obs, DYN)


def test_obstacle_builder_by_hand():
    import pytest

    from safe_coverage.shield.constraints import ObstacleBuilder

    inf = math.inf
    b, s = ObstacleBuilder(0.5, sensing_radius=6.0), _near_obstacles()
    assert b.extra_repr() == "safe_distance=0.5, sensing_radius=6.0, eta=0.5"
    assert b.barrier(s).tolist() == [[[24.75, inf, 99.75], [51.75, inf, 0.75]]]
    assert b.active(s).tolist() == [[[True, False, False], [False, False, True]]]
    # u = 0: xi_0 stays, xi_1 goes to (10, 0), onto the obstacle: -R_o^2 - (1 - eta) h
    m = b.margin(s, torch.zeros(1, 2, 2, dtype=D))
    assert m.tolist() == [[[12.375, inf, inf], [inf, inf, -0.625]]]
    # along u_stop + a d: a = dt^4 ||d||^2, b = 2 dt^2 e . d, c = eta h (inactive: 0, 0, inf)
    d = torch.tensor([[[1.0, 0.0], [3.0, 2.0]]], dtype=D)
    qa, qb, qc = b.quadratic(s, d)
    assert qa.tolist() == [[[0.0625, 0.0, 0.0], [0.0, 0.0, 0.8125]]]
    assert qb.tolist() == [[[-1.5, 0.0, 0.0], [0.0, 0.0, -1.5]]]
    assert qc.tolist() == [[[12.375, inf, inf], [inf, inf, 0.375]]]
    rows = b.stop_rows(s)  # -2 dt^2 e . (u - u_stop) <= eta h, e from the obstacle (0 if absent)
    assert rows.g.tolist() == [[[[1.5, 2.0], [0.0, 0.0], [5.0, 0.0]],
                                [[-3.0, 2.0], [-4.5, 0.0], [0.5, 0.0]]]]
    assert rows.h.tolist() == [[[12.375, -0.125, 49.875], [25.875, 40.375, 0.375]]]
    assert torch.equal(rows.mask, b.active(s))
    assert torch.allclose(rows.norm, torch.tensor([[[2.5, 0.0, 5.0], [52**0.5 / 2, 4.5, 0.5]]],
                                                  dtype=D), atol=1e-15)
    lin = b.linearize(s)  # + g . u_stop
    assert lin.h.tolist() == [[[12.375, -0.125, 49.875], [37.875, 58.375, -1.625]]]
    # every obstacle when no sensing radius is given
    assert ObstacleBuilder(0.5).active(_near_obstacles()).tolist() == [[[True, False, True],
                                                                        [True, False, True]]]
    # a position error E: ||xi - o|| >= s + E with s^2 = R_o^2 + (1 - eta) h
    assert b.tightening(s) is None
    b.set_error(0.1)
    s = _near_obstacles()
    want = torch.tensor([[[0.2 * 12.625**0.5 + 0.01, 0.0, 0.0],
                          [0.0, 0.0, 0.2 * 0.625**0.5 + 0.01]]], dtype=D)
    assert torch.allclose(b.tightening(s), want, rtol=0, atol=1e-15)
    assert torch.allclose(b.stop_rows(s).h, torch.tensor(
        [[[12.375, -0.125, 49.875], [25.875, 40.375, 0.375]]], dtype=D) - want, atol=1e-14)
    # no obstacles: empty rows and coefficients
    x = torch.zeros(2, 3, 2, dtype=D)
    empty = ShieldState(x, x, x.new_zeros(2, 0, 2), DYN)
    rows = b.stop_rows(empty)
    assert rows.g.shape == (2, 3, 0, 2) and rows.h.shape == rows.mask.shape == (2, 3, 0)
    assert rows.mask.dtype == torch.bool and rows.norm == 1.0
    assert all(t.shape == (2, 3, 0) for t in b.quadratic(empty, x))
    for bad in ({"safe_distance": 0.0}, {"safe_distance": 1.0, "sensing_radius": -1.0}):
        with pytest.raises(ValueError, match=r"ObstacleBuilder\.(safe_distance|sensing_radius)"):
            ObstacleBuilder(**bad)


# --- _polygon.py: the inscribed polygons and the chord fan ---------------------------------


def test_polygon_normals_and_rotation_by_hand():
    import pytest

    from safe_coverage.shield.constraints._polygon import (
        _rotate,
        check_sides,
        polygon_normals,
        rotate_to,
    )

    h = 0.5**0.5
    sq = polygon_normals(4)  # the square with a vertex at angle 0: normals at 45, 135, ... deg
    assert sq.dtype == torch.float64 and sq.shape == (4, 2)
    assert torch.allclose(sq, torch.tensor([[h, h], [-h, h], [-h, -h], [h, -h]], dtype=D), atol=1e-15)
    assert polygon_normals(3, dtype=torch.float32).dtype == torch.float32
    assert torch.allclose(polygon_normals(3)[1], torch.tensor([-1.0, 0.0], dtype=D), atol=1e-15)
    # rotated so the vertex points along (0, 3), (-2, 0); a zero direction keeps angle 0
    dirs = torch.tensor([[0.0, 3.0], [-2.0, 0.0], [0.0, 0.0]], dtype=D)
    r = rotate_to(sq, dirs)
    assert r.shape == (3, 4, 2)
    assert torch.allclose(r[0], torch.tensor([[-h, h], [-h, -h], [h, -h], [h, h]], dtype=D), atol=1e-15)
    assert torch.allclose(r[1], -sq, atol=1e-15) and torch.equal(r[2], sq)
    # (cx + i cy)(nx + i ny), with broadcasting
    p = _rotate(torch.tensor([[0.0], [2.0]]), torch.tensor([[1.0], [0.0]]),
                torch.tensor([1.0, 3.0]), torch.tensor([2.0, -1.0]))
    assert p.tolist() == [[[-2.0, 1.0], [1.0, 3.0]], [[2.0, 4.0], [6.0, -2.0]]]
    assert check_sides("X", 3) == 3
    with pytest.raises(ValueError, match="X.sides"):
        check_sides("X", 2)


def test_the_traced_rotation_branch_is_the_complex_product(monkeypatch):
    from safe_coverage.shield.constraints import _polygon

    args = (torch.tensor([[0.6], [-1.0]], dtype=D), torch.tensor([[0.8], [0.5]], dtype=D),
            torch.tensor([1.0, 0.0, -2.0], dtype=D), torch.tensor([0.0, 1.0, 3.0], dtype=D))
    eager = _polygon._rotate(*args)
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    assert torch.allclose(_polygon._rotate(*args), eager, rtol=0, atol=1e-15)
    assert eager[1, 2].tolist() == [-1.0 * -2.0 - 0.5 * 3.0, -1.0 * 3.0 + 0.5 * -2.0]


def _fan_cases():
    """Random discs around z = 0: axis, dist <= radius, reach (some unbounded)."""
    g = torch.Generator().manual_seed(3)
    n = 64
    ang = torch.rand(n, generator=g, dtype=D) * 2 * math.pi
    axis = torch.stack([ang.cos(), ang.sin()], -1) * (0.1 + 3 * torch.rand(n, 1, generator=g, dtype=D))
    radius = 0.5 + 2 * torch.rand(n, generator=g, dtype=D)
    dist = radius * torch.rand(n, generator=g, dtype=D)
    dist[:4] = radius[:4]  # z = 0 on the circle
    dist[4:6] = 0.0  # z = 0 at the centre
    reach = 0.2 + 3 * torch.rand(n, generator=g, dtype=D)
    reach[-8:] = math.inf
    return axis, dist, radius, reach


def test_chord_fan_is_an_inner_approximation_that_admits_z0():
    # the rows judged in plain numpy: unit normals; z = 0 feasible (slack >= 0, exactly 0
    # on its first chord when z = 0 is on the circle); every point within reach that meets
    # all rows lies in the disc; the vertex on the axis is on the circle and meets the rows
    import numpy as np

    from safe_coverage.shield.constraints._polygon import chord_fan

    axis, dist, radius, reach = _fan_cases()
    rng = np.random.default_rng(0)
    for chords in (1, 2, 3, 4):
        normals, slack = chord_fan(axis, dist, radius, reach, chords)
        assert normals.shape == (64, 2 * chords, 2) and slack.shape == (64, 2 * chords)
        n, sl = normals.numpy(), slack.numpy()
        assert np.allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-12)
        assert (sl >= -1e-12).all()
        assert np.allclose(sl[:4, 0], 0.0, atol=1e-12) and np.allclose(sl[:4, chords], 0.0, atol=1e-12)
        a = axis.numpy() / np.linalg.norm(axis.numpy(), axis=-1, keepdims=True)
        r, d, re = radius.numpy(), dist.numpy(), reach.numpy()
        centre = -d[:, None] * a
        top = (r - d)[:, None] * a  # the vertex on the axis
        assert (np.einsum("bkc,bc->bk", n, top) <= sl + 1e-9).all()
        # the mirrored half: the normals reflected about the axis
        refl = 2 * np.einsum("bkc,bc->bk", n[:, :chords], a)[..., None] * a[:, None] - n[:, :chords]
        assert np.allclose(n[:, chords:], refl, atol=1e-12)
        lim = np.where(np.isfinite(re), re, 3 * r + 1)
        z = rng.normal(size=(64, 4000, 2))
        z *= (lim[:, None] * rng.random((64, 4000)) ** 0.5 / np.linalg.norm(z, axis=-1))[..., None]
        inside_rows = (np.einsum("bkc,bpc->bpk", n, z) <= sl[:, None, :]).all(-1)
        in_disc = np.linalg.norm(z - centre[:, None], axis=-1) <= r[:, None] + 1e-9
        assert inside_rows.any() and not (inside_rows & ~in_disc).any()


def test_chord_fan_by_hand_for_one_chord():
    # K = 1, z = 0 on a circle of radius 1 (dist = radius = 1) along the x axis, reach 1:
    # the circle meets ||z|| = 1 at theta_E = 60 deg from the axis, where the vertex is
    # r_in (cos 60, sin 60) - (1, 0); the chord from (0, 0) has its normal at 30 deg
    from safe_coverage.shield.constraints._polygon import chord_fan

    one = torch.ones(1, dtype=D)
    normals, slack = chord_fan(torch.tensor([[2.0, 0.0]], dtype=D), one, one, one, 1)
    r_in = 1 - 1e-9
    # reach^2 (1 + 1e-6) in the law of cosines: cos theta_E = (r_in^2 + 1 - 1.000001) / (2 r_in)
    ce = (r_in * r_in - 1e-6) / (2 * r_in)
    se = (1 - ce * ce) ** 0.5
    tx, ty = r_in * ce - 1.0, r_in * se
    ln = (tx * tx + ty * ty) ** 0.5
    want = torch.tensor([[[ty / ln, -tx / ln], [ty / ln, tx / ln]]], dtype=D)
    assert torch.allclose(normals, want, atol=1e-12) and torch.equal(slack, torch.zeros(1, 2, dtype=D))
    assert abs(float(normals[0, 0, 0]) - math.cos(math.pi / 6)) < 1e-6
    # K = 3 chords, unbounded reach: theta_E = pi, phi = pi / 3, the inscribed hexagon;
    # chord k's normal points at (k + 1/2) phi from the axis, mirrored on the other side
    normals, _ = chord_fan(torch.tensor([[1.0, 0.0]], dtype=D), 0.5 * one, one,
                           torch.full((1,), math.inf, dtype=D), 3)
    ang = [(k + 0.5) * math.pi / 3 for k in range(3)]
    want = [[math.cos(a), math.sin(a)] for a in ang] + [[math.cos(a), -math.sin(a)] for a in ang]
    assert torch.allclose(normals[0], torch.tensor(want, dtype=D), atol=1e-6)


# --- collision.py -------------------------------------------------------------------------


def test_collision_builder_by_hand():
    import pytest

    from safe_coverage.shield.constraints import CollisionBuilder, ConstraintBuilder

    inf, r17 = math.inf, 17**0.5
    # _three(): xi = (1, 0), (3, 0), (0, 4); pairs (0,1), (0,2), (1,2) at squared distances
    # 4, 17, 25; u_stop = (-4, 0), 0, 0. R_m = 0.5 (4 R_m^2 = 1), neighbours up to 4.5 m
    b, s = CollisionBuilder(0.5, neighbour_radius=4.5), _three()
    assert b.extra_repr() == "uav_radius=0.5, neighbour_radius=4.5, eta=0.5"
    assert b.barrier(s).tolist() == [[3.0, 16.0, 24.0]]
    assert b.active(s).tolist() == [[True, True, False]]
    assert CollisionBuilder(0.5).active(_three()).tolist() == [[True, True, True]]
    # u = 0: xi_0 -> (2, 0); pairs (-1, 0), (2, -4): h_1 = 0, 19; minus (1 - eta) h
    assert b.margin(s, torch.zeros(1, 3, 2, dtype=D)).tolist() == [[[-1.5], [11.0], [inf]]]
    d = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]]], dtype=D)  # pair dirs (1,-1), (-1,-2)
    qa, qb, qc = b.quadratic(s, d)
    assert qa.tolist() == [[[0.125], [0.3125], [0.0]]]  # dt^4 ||d_ij||^2
    assert qb.tolist() == [[[-1.0], [3.5], [0.0]]]  # 2 dt^2 xi_ij . d_ij
    assert qc.tolist() == [[[1.5], [8.0], [inf]]]  # eta h
    rows = b.stop_rows(s)  # -2 dt^2 xi_ij . (delta_i - delta_j) <= eta h
    assert rows.coupling == "pair" and rows.g.tolist() == [[[[1.0, 0.0]], [[-0.5, 2.0]], [[-1.5, 2.0]]]]
    assert rows.h.tolist() == [[[1.5], [8.0], [12.0]]]
    assert rows.mask.tolist() == [[[True], [True], [False]]]
    assert torch.allclose(rows.norm, torch.tensor([[[1.0], [r17 / 2], [2.5]]], dtype=D), atol=1e-15)
    assert b.linearize(s).h.tolist() == [[[-2.5], [10.0], [12.0]]]  # + g . (u_stop_i - u_stop_j)
    # decentralized: each agent's half rows per slot (others 1, 2 / 0, 2 / 0, 1)
    u = torch.zeros(1, 3, 2, dtype=D)  # u - u_stop = (4, 0), 0, 0
    assert b.local_margin(s, u).tolist() == [[[-3.25, 6.0], [0.75, inf], [4.0, inf]]]
    la, lb, lc = b.local_quadratic(s, d)
    assert torch.equal(la, torch.zeros(1, 3, 2, dtype=D))
    assert lb.tolist() == [[[-1.0, 0.5], [0.0, 0.0], [3.0, 0.0]]]
    assert lc.tolist() == [[[0.75, 4.0], [0.75, inf], [4.0, inf]]]
    lr = b.local_rows(s)
    assert lr.norm == 1.0 and lr.coupling == "agent" and lr.g.shape == (1, 3, 2, 2)
    want_g = torch.tensor([[[[1.0, 0.0], [-1 / r17, 4 / r17]], [[-1.0, 0.0], [-0.6, 0.8]],
                            [[1 / r17, -4 / r17], [0.6, -0.8]]]], dtype=D)
    want_h = torch.tensor([[[0.75, 8 / r17], [0.75, 2.4], [8 / r17, 2.4]]], dtype=D)
    assert torch.allclose(lr.g, want_g, atol=1e-15) and torch.allclose(lr.h, want_h, atol=1e-15)
    assert lr.mask.tolist() == [[[True, True], [True, False], [True, False]]]
    # the generic split gives the same half rows; another share scales them
    gen = ConstraintBuilder.local_rows(b, s, 0.5)
    assert torch.allclose(gen.g, want_g, atol=1e-15) and torch.allclose(gen.h, want_h, atol=1e-15)
    assert torch.allclose(b.local_rows(s, 0.3).h, 0.6 * want_h, atol=1e-15)
    assert torch.allclose(b.local_rows(s, 1.5).h, 3.0 * want_h, atol=1e-15)
    # a pair error E: ||xi_ij|| >= s + E, s^2 = 4 R_m^2 + (1 - eta) h: tightened by 2 E s + E^2
    assert b.tightening(s) is None and b.local_tightening(s) is None
    b.set_error(0.1)
    s = _three()
    t = torch.tensor([0.2 * 2.5**0.5 + 0.01, 0.61, 0.0], dtype=D)
    assert torch.allclose(b.tightening(s), t.view(1, 3, 1), rtol=0, atol=1e-15)
    half = torch.tensor([[[t[0], t[1]], [t[0], t[2]], [t[1], t[2]]]], dtype=D) / 2
    assert torch.allclose(b.local_tightening(s), half, rtol=0, atol=1e-15)
    assert torch.allclose(b.stop_rows(s).h, torch.tensor([[[1.5], [8.0], [12.0]]], dtype=D)
                          - t.view(1, 3, 1), atol=1e-14)
    inv = torch.tensor([[[0.5, 1 / r17], [0.5, 0.2], [1 / r17, 0.2]]], dtype=D)
    lc_t = torch.tensor([[[0.75, 4.0], [0.75, 6.0], [4.0, 6.0]]], dtype=D) - half
    assert torch.allclose(b.local_rows(s).h, 2 * lc_t * inv, atol=1e-14)
    for kwargs, match in (({"uav_radius": 0.0}, r"CollisionBuilder\.uav_radius"),
                          ({"uav_radius": 0.5, "neighbour_radius": -1.0},
                           r"CollisionBuilder\.neighbour_radius"),
                          ({"uav_radius": 0.5, "neighbour_radius": 1.0},
                           r"CollisionBuilder.neighbour_radius=1.0: must exceed 2 \* uav_radius = 1$"),
                          ({"uav_radius": 0.2, "neighbour_radius": 0.4},
                           r"neighbour_radius=0.4: must exceed 2 \* uav_radius = 0.4$")):
        with pytest.raises(ValueError, match=match):
            CollisionBuilder(**kwargs)
    # any radius above 2 R_m is accepted, 2.5 R_m included
    assert CollisionBuilder(0.2, neighbour_radius=0.5).neighbour_radius == 0.5


def test_a_state_builds_and_caches_its_pair_index(monkeypatch):
    # with an empty cache (a test process may have cached every size already)
    from safe_coverage.shield.constraints import state as state_mod

    monkeypatch.setattr(state_mod, "_PAIR_CACHE", {})
    x = torch.zeros(1, 5, 2, dtype=torch.float32)
    a = ShieldState(x, x, x.new_zeros(1, 0, 2), DYN)
    assert a.pairs.n == 5 and a.pairs.n_pairs == 10 and a.pairs.incidence.dtype == torch.float32
    assert list(state_mod._PAIR_CACHE) == [(5, "cpu", torch.float32)]
    assert ShieldState(x, x, x.new_zeros(1, 0, 2), DYN).pairs is a.pairs


def test_neighbourhoods_include_the_exact_radius():
    from safe_coverage.shield.constraints import CollisionBuilder, ObstacleBuilder

    # _three(): squared pair distances 4, 17, 25; the pair (1, 2) is exactly 5 m apart
    assert CollisionBuilder(0.5, neighbour_radius=5.0).active(_three()).tolist() == [
        [True, True, True]]
    # _near_obstacles(): the obstacle (3, 4) is exactly 5 m from xi_0 = (0, 0)
    assert ObstacleBuilder(0.5, sensing_radius=5.0).active(_near_obstacles()).tolist() == [
        [[True, False, False], [False, False, True]]]


def test_collision_tightening_by_hand_for_a_close_pair():
    from safe_coverage.shield.constraints import CollisionBuilder

    # agents at rest at (0, 0), (1, 0), (0, 3): squared distances 1, 9, 10; R_m = 0.2
    # (4 R_m^2 = 0.16), eta = 0.25: h = 0.84, 8.84, 9.84 and
    # s^2 = 4 R_m^2 + (1 - eta) h = 0.79, 6.79, 7.54 (the close pair's below 1);
    # with E = 0.1 the tightening is 2 E s + E^2
    x = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 3.0]]], dtype=D)
    s = ShieldState(x, torch.zeros_like(x), x.new_zeros(1, 0, 2), DYN)
    b = CollisionBuilder(0.2, eta=0.25)
    b.set_error(0.1)
    t = torch.tensor([0.2 * s2**0.5 + 0.01 for s2 in (0.79, 6.79, 7.54)], dtype=D)
    assert torch.allclose(b.tightening(s), t.view(1, 3, 1), rtol=0, atol=1e-15)
    # the rows: eta h - t; each agent's half of it per slot (others 1, 2 / 0, 2 / 0, 1)
    eta_h = torch.tensor([0.21, 2.21, 2.46], dtype=D)
    assert torch.allclose(b.stop_rows(s).h, (eta_h - t).view(1, 3, 1), rtol=0, atol=1e-15)
    half = torch.tensor([[[t[0], t[1]], [t[0], t[2]], [t[1], t[2]]]], dtype=D) / 2
    assert torch.allclose(b.local_tightening(s), half, rtol=0, atol=1e-15)


def test_obstacle_barrier_marks_each_envs_absent_obstacles():
    from safe_coverage.shield.constraints import ObstacleBuilder

    # two envs of two agents at rest; env 0 lacks obstacle 0, env 1 obstacle 1.
    # env 0: agents (0, 0), (2, 0), obstacle (1, 1): squared distances 2, 2;
    # env 1: agents (0, 0), (0, 3), obstacle (0, 1): squared distances 1, 4. R_o = 0.5
    x = torch.tensor([[[0.0, 0.0], [2.0, 0.0]], [[0.0, 0.0], [0.0, 3.0]]], dtype=D)
    nan, inf = math.nan, math.inf
    obs = torch.tensor([[[nan, nan], [1.0, 1.0]], [[0.0, 1.0], [inf, 0.0]]], dtype=D)
    s = ShieldState(x, torch.zeros_like(x), obs, DYN)
    b = ObstacleBuilder(0.5)
    assert b.barrier(s).tolist() == [[[inf, 1.75], [inf, 1.75]], [[0.75, inf], [3.75, inf]]]
    assert b.active(s).tolist() == [[[False, True], [False, True]], [[True, False], [True, False]]]


def test_obstacle_quadratic_with_one_obstacle():
    from safe_coverage.shield.constraints import ObstacleBuilder

    # _near_obstacles() with only the obstacle (10, 0): sensed by agent 1 only (1 m from
    # xi_1 = (9, 0)); along u_stop + a d: a = dt^4 ||d||^2, b = 2 dt^2 e . d, c = eta h
    x = torch.tensor([[[0.0, 0.0], [8.0, 0.0]]], dtype=D)
    v = torch.tensor([[[0.0, 0.0], [2.0, 0.0]]], dtype=D)
    s = ShieldState(x, v, torch.tensor([[[10.0, 0.0]]], dtype=D), DYN)
    d = torch.tensor([[[1.0, 0.0], [3.0, 2.0]]], dtype=D)
    qa, qb, qc = ObstacleBuilder(0.5, sensing_radius=6.0).quadratic(s, d)
    assert qa.tolist() == [[[0.0], [0.8125]]]
    assert qb.tolist() == [[[0.0], [-1.5]]]
    assert qc.tolist() == [[[math.inf], [0.375]]]


def test_no_robust_builder_made_after_another_is_freed_reads_its_cached_tightening():
    # the id-reuse check of the robust forms: the tightening's memo entry holds its builder
    from safe_coverage.shield.constraints import CollisionBuilder, ObstacleBuilder

    def robust(builder, error):
        builder.set_error(error)
        return builder

    makers = {
        "collision": (lambda: robust(CollisionBuilder(0.5), 0.1),
                      lambda: robust(CollisionBuilder(0.5), 0.2)),
        "obstacle": (lambda: robust(ObstacleBuilder(1.0), 0.1),
                     lambda: robust(ObstacleBuilder(1.0), 0.2)),
    }
    for name, (make_old, make_new) in makers.items():
        b, s = make_old(), _obstacle_state()
        t = b.tightening(s)
        assert b.tightening(s) is t, name  # once per step
        keys = [k for k in s.cache if str(k).endswith(f"/{id(b)}")]
        assert keys and all(s.cache[k][0] is b for k in keys), (name, keys)
        want = make_new().tightening(_obstacle_state())
        assert not torch.equal(want, make_old().tightening(_obstacle_state())), name
        s = _obstacle_state()
        reused = 0
        for _ in range(20):
            old = make_old()
            old.tightening(s)
            old_id = id(old)
            del old
            new = make_new()
            reused += id(new) == old_id
            assert torch.equal(new.tightening(s), want), name
            del new
        assert reused == 0, name

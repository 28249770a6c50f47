"""Hand-computed checks of `shield/constraints/base.py`: the pair and per-agent forms
every builder inherits (joint rows, the decentralized split, local margins and
quadratics), `first_crossing` and the argument checks."""

from __future__ import annotations

import math

import pytest
import torch
from _builders import NoFlyZone

from safe_coverage.shield import DoubleIntegrator
from safe_coverage.shield.constraints import (
    CollisionBuilder,
    ConstraintBuilder,
    ObstacleBuilder,
    Rows,
    ShieldState,
    VelocityLimit,
    check_eta,
    first_crossing,
)
from safe_coverage.shield.constraints.rows import dot, sqnorm

D = torch.float64
DYN = DoubleIntegrator(0.5, 1.0, 2.0)  # dt = 0.5, dt^2 = 0.25
INF = math.inf
R2 = math.sqrt(2.0)


def t(x) -> torch.Tensor:
    return torch.tensor(x, dtype=D)


def three() -> ShieldState:
    """dt 0.5; agent 0 at (0, 0) moving at (2, 0), so xi_0 = (1, 0) and u_stop_0 = (-4, 0);
    agents 1, 2 at rest at xi = (3, 0), (0, 4). Pairs (0,1), (0,2), (1,2); agent slots
    (others) 1, 2 / 0, 2 / 0, 1 with signs +,+ / -,+ / -,-."""
    x = t([[[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]]])
    v = t([[[2.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    return ShieldState(x, v, t([[[9.0, 9.0], [1.0, 1.0]]]), DYN)


# --- minimal builders that use the base class's default forms -------------------------------


# Two rows per pair, `w . (u_i - u_j) <= c` (norms 5, 2 / 1, 1 / 0.5, 2); pair (0,2)'s
# second row inactive.
W = t([[[3.0, 4.0], [0.0, 2.0]], [[1.0, 0.0], [0.0, -1.0]], [[0.0, 0.5], [-2.0, 0.0]]])
C = t([[10.0, 3.0], [2.0, 5.0], [1.0, 4.0]])
MASK = torch.tensor([[True, True], [True, False], [True, True]])
W_NORM = t([[5.0, 2.0], [1.0, 1.0], [0.5, 2.0]])


class LinearPair(ConstraintBuilder):
    """A convex pairwise builder, `m(u) = c - w . (u_i - u_j) >= 0` (linear in `u`), with
    rows in `u` form only: `stop_rows`, `joint_rows` and the decentralized split (the
    halves of every row) are the base class's."""

    name = "linear_pair"
    coupling = "pair"
    convex = True

    def __init__(self, w=W, c=C, mask=MASK, norm=None, *, eta=0.5):
        super().__init__(eta=eta)
        self.w, self.c, self.mask, self.norm = w, c, mask, norm

    def linearize(self, state):
        B = state.batch_size
        g = self.w.expand(B, *self.w.shape).clone()
        h = self.c.expand(B, *self.c.shape).clone()
        return Rows(g, h, self.mask.expand(B, *self.mask.shape).clone(), "pair", self.norm)

    def margin(self, state, u):
        du = state.pairwise(u).unsqueeze(-2)
        m = self.c - dot(self.w, du)
        return torch.where(self.mask, m, INF)


class DiscPair(ConstraintBuilder):
    """A non-convex pairwise builder that gives only its per-agent `local_margin` (a
    concave quadratic in `u_i`): `local_quadratic` is the base class's interpolation.

    `m_as(u) = k_s - ||dt^2 delta_a||^2 - dt^2 (xi_a - xi_o) . delta_a`,
    `delta_a = u_a - u_stop_a`, `k` = 1, 2, 3 for the pairs (0,1), (0,2), (1,2), the
    pair (0, 2) inactive."""

    name = "disc_pair"
    coupling = "pair"

    def local_margin(self, state, u):
        delta = state.dt2 * (u - state.u_stop)
        k = state.to_slots(t([[1.0, 2.0, 3.0]]))
        act = state.to_slots(torch.tensor([[True, False, True]]))
        m = k - sqnorm(delta).unsqueeze(-1) - dot(state.slot_diff, delta.unsqueeze(-2))
        return torch.where(act, m, INF)


# --- first_crossing -----------------------------------------------------------------------


def test_first_crossing_by_hand():
    cases = [  # (a, b, c, first alpha >= 0 with q(alpha) < 0)
        (-1.0, 0.5, 0.0, 0.5),  # concave, c = 0, rising first: the other root -b/a
        (-1.0, 2.0, 3.0, 3.0),  # roots -1, 3
        (-1.0, -2.0, 3.0, 1.0),  # roots -3, 1 (b < 0: the cancellation-free 2c/(s - b))
        (-1.0, 0.0, 4.0, 2.0),  # b = 0
        (-1.0, 0.0, 0.0, 0.0),  # touches 0 and falls
        (1.0, -3.0, 2.0, 1.0),  # convex, roots 1, 2
        (1.0, -2.0, 1.0, 1.0),  # a double root: the touching point (conservative)
        (1.0, -1.0, 1.0, INF),  # no real root
        (1.0, 2.0, 1.0, INF),  # roots < 0
        (1.0, 0.0, 0.0, INF),  # q = alpha^2 >= 0
        (0.0, 0.0, 0.0, INF),  # q = 0
        (0.0, -2.0, 3.0, 1.5),  # linear
        (0.0, -2.0, 0.0, 0.0),  # c = 0 and decreasing
        (0.0, 2.0, 3.0, INF),
        (0.0, 0.0, 3.0, INF),
        (2.0, -1.0, -1.0, 0.0),  # q(0) < 0
        (-1.0, 1.0, -0.5, 0.0),
        (0.0, 0.0, INF, INF),  # an inactive condition (0, 0, +inf)
        (0.0, -1.0, INF, INF),
    ]
    a, b, c, want = (t([x[k] for x in cases]) for k in range(4))
    got = first_crossing(a, b, c)
    assert torch.equal(got, want), (got, want)
    # a nearly linear concave q rising first: (b + s) / (-2a), no cancellation in s - b
    got = first_crossing(t([-1e-10]), t([0.5]), t([1.0]))
    root = (0.5 + math.sqrt(0.25 + 4e-10)) / 2e-10
    assert torch.allclose(got, t([root]), rtol=1e-13, atol=0)


# --- check_eta and the constructor ---------------------------------------------------------


def test_check_eta_accepts_0_to_1_and_names_the_owner():
    assert check_eta("X", 1) == 1.0 and isinstance(check_eta("X", 1), float)
    assert check_eta("X", 0.25) == 0.25
    for bad in (True, False, "0.5", None, math.nan, math.inf):
        with pytest.raises(ValueError, match=r"^X\.eta=.*: must be a number in \(0, 1\]$"):
            check_eta("X", bad)
    for bad in (0, 0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match=r"^X\.eta=.*: must be in \(0, 1\] \(paper eq\. 3\)$"):
            check_eta("X", bad)
    with pytest.raises(ValueError, match=r"^CollisionBuilder\.eta=0: must be in"):
        CollisionBuilder(0.5, eta=0)
    with pytest.raises(ValueError, match=r"^NoFlyZone\.eta=2\.0: must be in"):
        NoFlyZone((0, 0), 1.0, eta=2.0)
    # plain bounds have no rate: eta is 1 and is not shown
    v = VelocityLimit(1.0)
    assert v.eta == 1.0 and ConstraintBuilder.extra_repr(v) == ""
    z = NoFlyZone((0, 0), 1.0, eta=0.25)
    assert z.eta == 0.25 and z.extra_repr() == "eta=0.25" and "eta=0.25" in repr(z)


def test_set_error_and_the_abstract_methods_name_the_builder():
    z = NoFlyZone((0, 0), 1.0)
    assert z.error == 0.0
    z.set_error(0.5)
    assert z.error == 0.5 and isinstance(z.error, float)
    z.set_error(0)
    assert z.error == 0.0
    for bad in (-0.1, math.nan, math.inf, True, "0.1"):
        with pytest.raises(ValueError, match=r"^NoFlyZone\.error=.*: must be a non-negative finite"):
            z.set_error(bad)
    assert z.error == 0.0

    class Bare(ConstraintBuilder):
        pass

    s = three()
    with pytest.raises(NotImplementedError, match=r"^Bare must implement linearize\(state\)$"):
        Bare().linearize(s)
    with pytest.raises(NotImplementedError, match=r"^Bare must implement margin\(state, u\)$"):
        Bare().margin(s, s.u_stop)

    class Pair(ConstraintBuilder):
        coupling = "pair"

    with pytest.raises(NotImplementedError, match=r"^Pair is a non-convex pairwise builder: "
                       r"it must implement local_margin\(state, u\) for decentralized mode$"):
        Pair().local_margin(s, s.u_stop)
    assert not Pair().supports_decentralized()
    assert LinearPair().supports_decentralized() and DiscPair().supports_decentralized()
    assert Bare().supports_decentralized() and Bare().check_dynamics(DYN) is None


# --- an agent builder through the defaults --------------------------------------------------


def test_agent_builder_default_forms_by_hand():
    # NoFlyZone at (2, 1), r = 1: e = xi - c = (-1, -1), (1, -1), (-2, 3); h = 1, 1, 12;
    # g = -2 dt^2 e = (0.5, 0.5), (-0.5, 0.5), (1, -1.5); u_stop = (-4, 0), 0, 0
    b, s = NoFlyZone((2.0, 1.0), 1.0), three()
    lin = b.rows(s)
    assert lin is b.rows(s) and lin.h.tolist() == [[[-1.5], [0.5], [6.0]]]  # eta h + g . u_stop
    rows = b.stop_rows(s)  # g . delta <= eta h
    assert rows.coupling == "agent" and rows.norm is None and rows is b.stop_rows(s)
    assert rows.g.tolist() == [[[[0.5, 0.5]], [[-0.5, 0.5]], [[1.0, -1.5]]]]
    assert rows.h.tolist() == [[[0.5], [0.5], [6.0]]] and rows.mask.all()
    back = ConstraintBuilder.u_form(s, rows)  # back to g . u <= h
    assert back.h.tolist() == [[[-1.5], [0.5], [6.0]]] and back.g is rows.g
    assert back.mask is rows.mask and back.coupling == "agent"
    # joint rows: unit norm, h / ||g||
    n = t([0.5**0.5, 0.5**0.5, 3.25**0.5])
    jr = b.joint_rows(s)
    assert jr.norm == 1.0 and jr.coupling == "agent"
    assert torch.allclose(jr.g, rows.g / n.view(1, 3, 1, 1), atol=1e-15)
    assert torch.allclose(jr.h, t([[[0.5], [0.5], [6.0]]]) / n.view(1, 3, 1), atol=1e-15)
    # decentralized: the agent's own rows, unit (local_rows) or as they are (the split)
    lr = b.local_rows(s)
    assert lr.norm == 1.0 and lr.coupling == "agent"
    assert torch.allclose(lr.g, jr.g, atol=1e-15) and torch.allclose(lr.h, jr.h, atol=1e-15)
    assert b._local_split(s, 0.5, unit=False) is rows
    # local margin = margin: u = 0 moves xi_0 to (2, 0): h = 0 - 0.5 * 1; the others stay
    assert b.local_margin(s, torch.zeros(1, 3, 2, dtype=D)).tolist() == [[[-0.5], [0.5], [6.0]]]
    # along d: xi + dt^2 alpha d: a = dt^4 |d|^2, b = 2 dt^2 e . d, c = eta h
    d = t([[[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]]])
    qa, qb, qc = b.local_quadratic(s, d)
    assert torch.allclose(qa, t([[[0.0625], [0.0625], [0.5]]]), atol=1e-14)
    assert torch.allclose(qb, t([[[-0.5], [-0.5], [1.0]]]), atol=1e-14)
    assert qc.tolist() == [[[0.5], [0.5], [6.0]]]
    assert b.tightening(s) is None and b.local_tightening(s) is None


def test_agent_local_tightening_is_the_builders_tightening():
    # obstacles (9, 9), (1, 1); squared distances from xi: 145, 1 / 117, 5 / 106, 10;
    # R_o = 0.5, E = 0.1: t = 2 E sqrt(R_o^2 + (1 - eta)(d2 - R_o^2)) + E^2
    b, s = ObstacleBuilder(0.5), three()
    assert b.local_tightening(s) is None
    b.set_error(0.1)
    want = t([[[0.2 * math.sqrt(0.125 + 0.5 * d2) + 0.01 for d2 in row]
               for row in ((145, 1), (117, 5), (106, 10))]])
    assert torch.allclose(b.local_tightening(s), want, rtol=0, atol=1e-15)
    assert b.local_tightening(s) is b.tightening(s)

    class RobustPair(LinearPair):  # a pair builder's tightening is not its local one
        def tightening(self, state):
            return torch.ones(state.batch_size, 3, 2, dtype=D)

    assert RobustPair().local_tightening(s) is None


# --- a convex pair builder through the defaults ----------------------------------------------


def _h_stop():
    # c - w . (u_stop_i - u_stop_j); u_stop_i - u_stop_j = (-4, 0), (-4, 0), 0
    return t([[[22.0, 3.0], [6.0, 5.0], [1.0, 4.0]]])


def test_pair_stop_and_joint_rows_by_hand():
    b, s = LinearPair(), three()
    rows = b.stop_rows(s)
    assert rows.coupling == "pair" and rows.norm is None and rows is b.stop_rows(s)
    assert torch.equal(rows.g, W.unsqueeze(0)) and torch.equal(rows.h, _h_stop())
    assert torch.equal(rows.mask, MASK.unsqueeze(0))
    assert torch.equal(ConstraintBuilder.u_form(s, rows).h, C.unsqueeze(0))
    # a norm hint is passed on by both forms
    hinted = LinearPair(norm=W_NORM)
    assert hinted.stop_rows(s).norm is W_NORM
    assert ConstraintBuilder.u_form(s, hinted.stop_rows(s)).norm is W_NORM
    # joint rows: ||g|| = 1/sqrt(2) over (delta_i, delta_j), h alike
    want_g = W.unsqueeze(0) / (W_NORM.unsqueeze(0).unsqueeze(-1) * R2)
    want_h = _h_stop() / (W_NORM.unsqueeze(0) * R2)
    for norm in (None, W_NORM, W_NORM.unsqueeze(0)):
        jr = LinearPair(norm=norm).joint_rows(s)
        assert jr.coupling == "pair" and jr.norm == pytest.approx(1 / R2, rel=1e-15)
        assert torch.allclose(jr.g, want_g, atol=1e-15) and torch.allclose(jr.h, want_h, atol=1e-15)
        assert torch.equal(jr.mask, MASK.unsqueeze(0))
    # a float hint (every row of norm 2)
    w2 = 2.0 * W / W_NORM.unsqueeze(-1)
    jr = LinearPair(w=w2, norm=2.0).joint_rows(s)
    assert torch.allclose(jr.g, W.unsqueeze(0) / (W_NORM.unsqueeze(0).unsqueeze(-1) * R2),
                          atol=1e-15)
    h2 = C - dot(w2, t([[-4.0, 0.0], [-4.0, 0.0], [0.0, 0.0]]).unsqueeze(-2))
    assert torch.allclose(jr.h, h2.unsqueeze(0) / (2.0 * R2), atol=1e-15)


# the halves of the rows per agent slot, 4 rows per agent (slot 0 rows 0, 1; slot 1 rows
# 0, 1): g = sign * w, h = h_stop / 2
SPLIT_G = [[[3.0, 4.0], [0.0, 2.0], [1.0, 0.0], [0.0, -1.0]],
           [[-3.0, -4.0], [0.0, -2.0], [0.0, 0.5], [-2.0, 0.0]],
           [[-1.0, 0.0], [0.0, 1.0], [0.0, -0.5], [2.0, 0.0]]]
SPLIT_H = [[11.0, 1.5, 3.0, 2.5], [11.0, 1.5, 0.5, 2.0], [3.0, 2.5, 0.5, 2.0]]
SPLIT_MASK = [[True, True, True, False], [True, True, True, True], [True, False, True, True]]
SPLIT_NORM = [[5.0, 2.0, 1.0, 1.0], [5.0, 2.0, 0.5, 2.0], [1.0, 1.0, 0.5, 2.0]]


def test_pair_split_in_halves_by_hand():
    s = three()
    for norm in (None, W_NORM, W_NORM.unsqueeze(0)):
        sp = LinearPair(norm=norm)._local_split(s, 0.5, unit=False)
        assert sp.coupling == "agent" and sp.g.tolist() == [SPLIT_G]
        assert sp.h.tolist() == [SPLIT_H] and sp.mask.tolist() == [SPLIT_MASK]
        if norm is None:
            assert sp.norm is None
        else:  # the hint follows the rows into their slots
            assert sp.norm.tolist() == [SPLIT_NORM]
    w2 = 2.0 * W / W_NORM.unsqueeze(-1)  # a float hint: every row of norm 2
    sp = LinearPair(w=w2, norm=2.0)._local_split(s, 0.5, unit=False)
    sign = t([[1, 1, 1, 1], [-1, -1, 1, 1], [-1, -1, -1, -1]]).view(1, 3, 4, 1)
    slot_w = w2[[[0, 0, 1, 1], [0, 0, 2, 2], [1, 1, 2, 2]], [[0, 1, 0, 1]] * 3]
    assert sp.norm == 2.0 and torch.equal(sp.g, sign * slot_w.unsqueeze(0))
    sp = LinearPair()._local_split(s, 0.25, unit=False)
    assert sp.h.tolist() == [[[x / 2 for x in row] for row in SPLIT_H]]


def test_pair_local_rows_by_hand():
    # unit halves: g = sign * w / |w|, h = h_stop / (2 |w|)
    want_g = t([[[[0.6, 0.8], [0.0, 1.0], [1.0, 0.0], [0.0, -1.0]],
                 [[-0.6, -0.8], [0.0, -1.0], [0.0, 1.0], [-1.0, 0.0]],
                 [[-1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [1.0, 0.0]]]])
    want_h = t([[[2.2, 0.75, 3.0, 2.5], [2.2, 0.75, 1.0, 1.0], [3.0, 2.5, 1.0, 1.0]]])
    s = three()
    for norm in (None, W_NORM, W_NORM.unsqueeze(0)):
        b = LinearPair(norm=norm)
        lr = b.local_rows(s)  # the default share: half each
        assert lr.coupling == "agent" and lr.norm == 1.0 and lr.mask.tolist() == [SPLIT_MASK]
        assert torch.allclose(lr.g, want_g, atol=1e-15), norm
        assert torch.allclose(lr.h, want_h, atol=1e-15), norm
        assert torch.allclose(b.local_rows(s, 0.2).h, 0.4 * want_h, atol=1e-15)
        assert torch.allclose(b.local_rows(s, 0.5).h, want_h, atol=1e-15)
    # a float hint: every row of norm 2
    w2 = 2.0 * W / W_NORM.unsqueeze(-1)
    lr = LinearPair(w=w2, norm=2.0).local_rows(s)
    assert lr.norm == 1.0 and torch.allclose(lr.g, want_g, atol=1e-15)
    h2 = C - dot(w2, t([[-4.0, 0.0], [-4.0, 0.0], [0.0, 0.0]]).unsqueeze(-2))  # [P, r]
    slots = [[(0, 1), (1, 1)], [(0, -1), (2, 1)], [(1, -1), (2, -1)]]
    want = [[h2[p, r].item() / 4.0 for p, _ in agent for r in (0, 1)] for agent in slots]
    assert torch.allclose(lr.h, t([want]), atol=1e-15)


def test_pair_local_margin_and_quadratic_by_hand():
    b, s = LinearPair(), three()
    # u - u_stop = (5, 1), (2, -1), (-1, 3): each half row h - g . delta
    u = t([[[1.0, 1.0], [2.0, -1.0], [-1.0, 3.0]]])
    m = b.local_margin(s, u)
    assert m.tolist() == [[[-8.0, -0.5, -2.0, INF], [13.0, -0.5, 1.0, 6.0], [2.0, INF, 2.0, 4.0]]]
    # the two halves of a pair row add up to the pair's margin (linear rows)
    pm = b.margin(s, u)  # [B, P, r]
    assert pm[0, 0].tolist() == [m[0, 0, 0].item() + m[0, 1, 0].item(),
                                 m[0, 0, 1].item() + m[0, 1, 1].item()]
    assert pm[0, 2].tolist() == [m[0, 1, 2].item() + m[0, 2, 2].item(),
                                 m[0, 1, 3].item() + m[0, 2, 3].item()]
    # along d = (1, 0), (0, 1), (2, 2): a = 0, b = -g . d, c = h (inactive: 0, 0, +inf)
    d = t([[[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]]])
    qa, qb, qc = b.local_quadratic(s, d)
    assert torch.equal(qa, torch.zeros(1, 3, 4, dtype=D))
    assert qb.tolist() == [[[-3.0, 0.0, -1.0, 0.0], [4.0, 2.0, -0.5, 0.0], [2.0, 0.0, 1.0, -4.0]]]
    assert qc.tolist() == [[[11.0, 1.5, 3.0, INF], [11.0, 1.5, 0.5, 2.0], [3.0, INF, 0.5, 2.0]]]
    assert b.local_tightening(s) is None


def test_collision_through_the_generic_split_by_hand():
    # CollisionBuilder's pair rows (tensor norm hint) through the base class's local forms.
    # _three's pairs: g = -2 dt^2 xi_ij = (1, 0), (-0.5, 2), (-1.5, 2); h = eta (|xi_ij|^2 - 1)
    # = 1.5, 8, 12; all pairs constrained
    class GenericCollision(CollisionBuilder):
        local_margin = ConstraintBuilder.local_margin
        local_quadratic = ConstraintBuilder.local_quadratic

    b, s = GenericCollision(0.5), three()
    u = t([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])  # delta = (4, 0), (1, 0), (0, 1)
    assert b.local_margin(s, u).tolist() == [[[-3.25, 6.0], [1.75, 7.5], [6.0, 8.0]]]
    qa, qb, qc = b.local_quadratic(s, t([[[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]]]))
    assert torch.equal(qa, torch.zeros(1, 3, 2, dtype=D))
    assert qb.tolist() == [[[-1.0, 0.5], [0.0, -2.0], [3.0, 1.0]]]
    assert qc.tolist() == [[[0.75, 4.0], [0.75, 6.0], [4.0, 6.0]]]
    sp = b._local_split(s, 0.5, unit=False)
    r17 = 17**0.5
    assert torch.allclose(sp.norm, t([[[1.0, r17 / 2], [1.0, 2.5], [r17 / 2, 2.5]]]), atol=1e-15)
    # an inactive pair (1, 2) beyond the neighbour radius: +inf, b = 0
    b = GenericCollision(0.5, neighbour_radius=4.5)
    assert b.local_margin(s, u).tolist() == [[[-3.25, 6.0], [1.75, INF], [6.0, INF]]]
    _, qb, qc = b.local_quadratic(s, t([[[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]]]))
    assert qb.tolist() == [[[-1.0, 0.5], [0.0, 0.0], [3.0, 0.0]]]
    assert qc.tolist() == [[[0.75, 4.0], [0.75, INF], [4.0, INF]]]


# --- a non-convex pair builder with its own local margin -------------------------------------


def test_local_quadratic_interpolates_an_own_local_margin_by_hand():
    # slot_diff xi_a - xi_o: (-2, 0), (1, -4) / (2, 0), (3, -4) / (-1, 4), (-3, 4);
    # along d: a = -dt^4 |d_a|^2, b = -dt^2 slot_diff . d_a, c = k (pair (0, 2) inactive)
    b, s = DiscPair(), three()
    assert b.local_margin(s, s.u_stop).tolist() == [[[1.0, INF], [1.0, 3.0], [INF, 3.0]]]
    d = t([[[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]]])
    qa, qb, qc = b.local_quadratic(s, d)
    assert torch.allclose(qa, t([[[-0.0625, 0.0], [-0.0625, -0.0625], [0.0, -0.5]]]), atol=1e-14)
    assert torch.allclose(qb, t([[[0.5, 0.0], [0.0, 1.0], [0.0, -0.5]]]), atol=1e-14)
    assert qc.tolist() == [[[1.0, INF], [1.0, 3.0], [INF, 3.0]]]
    # the interpolation is exact: q(alpha) = local_margin(u_stop + alpha d)
    for alpha in (0.3, 2.0, -1.5):
        m = b.local_margin(s, s.u_stop + alpha * d)
        q = (qa * alpha + qb) * alpha + qc
        assert torch.allclose(q, m, atol=1e-13)


# --- the joint requirement ---------------------------------------------------------------


class StepCap(ConstraintBuilder):
    """A joint requirement only (no `requirement_holds` of its own): the step along `d`
    is capped at `alpha' = 1 / (1 + max_i ||xi_i|| * max_i ||d_i||)`."""

    def joint_requirement(self, state, direction, alpha):
        cap = 1.0 / (1.0 + sqnorm(state.xi).sqrt().amax(-1) * sqnorm(direction).sqrt().amax(-1))
        return torch.minimum(alpha, cap)


def test_requirement_holds_is_the_joint_requirement_at_alpha():
    # max ||xi_i|| = 4 (agent 2), max ||d_i|| = 0.5 (env 0) or 0.25 (env 1): cap 1/3, 1/2
    s = three()
    s = ShieldState(s.position.expand(2, 3, 2), s.velocity.expand(2, 3, 2),
                    s.obstacles.expand(2, 2, 2), DYN)
    d = torch.zeros(2, 3, 2, dtype=D)
    d[0, 1, 0], d[1, 2, 1] = 0.5, -0.25
    b = StepCap()
    assert b.joint_requirement(s, d, t([1.0, 1.0])).tolist() == [1 / 3, 0.5]
    assert b.requirement_holds(s, d, t([1 / 3, 0.5])).tolist() == [True, True]  # at the cap
    assert b.requirement_holds(s, d, t([0.34, 0.25])).tolist() == [False, True]
    assert b.requirement_holds(s, d, t([0.2, 0.5 + 1e-12])).tolist() == [True, False]
    # the default requirement: none
    one = t([1.0, 0.5])
    assert ConstraintBuilder().joint_requirement(s, d, one) is one
    assert ConstraintBuilder().requirement_holds(s, d, one).tolist() == [True, True]
    assert ConstraintBuilder().reach(s) is None and ConstraintBuilder().tightening(s) is None


# --- memo: one entry per builder and form, under the builder's id, holding it ----------------


def _every_form(b, s):
    b.rows(s), b.stop_rows(s), b.joint_rows(s), b.local_rows(s), b.local_rows(s, 0.25)
    b.local_margin(s, s.u_stop), b.local_quadratic(s, s.u_stop)


def test_every_default_form_is_memoised_under_the_builder():
    for make in (LinearPair, lambda: NoFlyZone((2.0, 1.0), 1.0)):
        b, s = make(), three()
        _every_form(b, s)
        mine = {k for k, v in s.cache.items() if isinstance(v, tuple) and v[0] is b}
        tag = f"/{id(b)}"
        assert mine and all(k.endswith(tag) or tag + "/" in k for k in mine), mine
        for form in ("rows", "stop_rows", "joint_rows"):
            assert f"{form}{tag}" in mine, form
        assert f"local_split{tag}/0.25/True" in mine
        if b.coupling == "pair":
            assert f"local_split{tag}/0.5/False" in mine
        # the entries are reused, not recomputed
        assert b.joint_rows(s) is s.cache[f"joint_rows{tag}"][1]
        assert b.local_rows(s) is s.cache[f"local_split{tag}/0.5/True"][1]


def test_a_builder_made_after_another_is_freed_gets_its_own_default_forms():
    # CPython hands a freed object's id to the next object of its size: the memo entries
    # hold their builder, so the id stays taken and the new builder computes its own rows
    s = three()
    other_c = C + 1.0
    want = LinearPair(c=other_c)
    want_forms = (want.joint_rows(three()).h, want.local_rows(three()).h,
                  want.local_margin(three(), three().u_stop))
    reused = 0
    for _ in range(5):
        old = LinearPair()
        _every_form(old, s)
        old_id = id(old)
        del old
        new = LinearPair(c=other_c)
        reused += id(new) == old_id
        assert torch.equal(new.joint_rows(s).h, want_forms[0])
        assert torch.equal(new.local_rows(s).h, want_forms[1])
        assert torch.equal(new.local_margin(s, s.u_stop), want_forms[2])
        del new
    assert reused == 0

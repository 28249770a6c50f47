"""The certificate's pieces on conditions written out by hand.

Fake builders hand the certificate known quadratics $q(\\alpha) = a\\alpha^2 + b\\alpha + c$
along the segment from the stop action, so every expected $\\alpha$, action and flag
below is computed on paper: the closed-form root and its shrink, the rounding
fall-backs, the joint requirement's pull-back and its verification, decentralized
per-agent steps, and the diagnostics' margins. The shield-level tests (real builders,
random states, every backend) are in `tests/test_shield.py`.
"""

from __future__ import annotations

import math

import pytest
import torch

from safe_coverage.shield import DoubleIntegrator, certify
from safe_coverage.shield import certificate as cert
from safe_coverage.shield.build import Screen
from safe_coverage.shield.constraints import ConstraintBuilder, ShieldState

D = torch.float64
DYN = DoubleIntegrator(0.5, 1.0, 2.0)
SHRINK = 1 - 1e-9


def state(B: int = 3, N: int = 2) -> ShieldState:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(B, N, 2, generator=g, dtype=D) * 5
    v = torch.randn(B, N, 2, generator=g, dtype=D) * 0.3
    return ShieldState(x, v, x.new_zeros(B, 0, 2), DYN)


class Quad(ConstraintBuilder):
    """Hands out fixed coefficients `[B, C]` (joint) / `[B, N, C]` (local), and
    `margin(u) = q(alpha)` for `u = u_stop + alpha d` evaluated from them."""

    name = "quad"
    coupling = "agent"
    convex = True

    def __init__(self, a, b, c, *, local=None, name=None):
        super().__init__()
        self.abc = [torch.as_tensor(t, dtype=D) for t in (a, b, c)]
        self.local = local
        if name is not None:
            self.name = name

    def quadratic(self, state, direction):
        return tuple(self.abc)

    def local_quadratic(self, state, direction):
        return tuple(self.local)

    def margin(self, state, u):
        return self.abc[2].clone()


class Requirement(ConstraintBuilder):
    """No rows; a joint requirement `alpha -> f(alpha)`."""

    name = "requirement"
    coupling = "agent"
    convex = True

    def __init__(self, f):
        super().__init__()
        self.f = f
        self.calls = []

    def quadratic(self, state, direction):
        z = state.xi.new_zeros(state.batch_size, 0)
        return z, z, z

    def joint_requirement(self, state, direction, alpha):
        self.calls.append(alpha.clone())
        return self.f(alpha)

    def margin(self, state, u):
        return state.xi.new_zeros(state.batch_size, 0)


def t(*rows):
    return torch.tensor(rows, dtype=D)


# ---------------------------------------------------------------- the step along the segment
def test_holds_counts_a_zero_margin_as_holding():
    a, b, c = t([0.0, 0.0]), t([-1.0, 1.0]), t([1.0, 0.0])
    assert cert._holds(a, b, c, t(1.0)).tolist() == [True]  # q = 0 and q = 1
    assert cert._holds(a, b, c, t(1.0 + 1e-12)).tolist() == [False]
    assert cert._holds(t([1.0]), t([-2.0]), t([1.0]), t(1.0)).tolist() == [True]  # (a-1)^2
    assert cert._holds(t([-1.0]), t([0.0]), t([0.5]), t(1.0)).tolist() == [False]
    e = torch.zeros(4, 0, dtype=D)
    empty = cert._holds(e, e, e, torch.ones(4, dtype=D))
    assert empty.dtype == torch.bool and empty.shape == (4,) and empty.all()
    e3 = torch.zeros(4, 3, 0, dtype=D)  # per agent, no conditions
    empty = cert._holds(e3, e3, e3, torch.ones(4, 3, dtype=D))
    assert empty.shape == (4, 3) and empty.all()


@pytest.mark.parametrize("a,b,c,root", [
    (0.0, -2.0, 1.0, 0.5),        # linear: 1 - 2 alpha
    (-1.0, 0.0, 0.25, 0.5),       # concave: 0.25 - alpha^2
    (-4.0, 1.0, 0.0, 0.25),       # concave from 0: alpha (1 - 4 alpha)
    (4.0, -4.0, 0.75, 0.25),      # convex, roots 0.25 and 0.75: the first one
    (0.0, -4.0, 0.0, 0.0),        # at the boundary and decreasing: no step
])
def test_largest_alpha_is_the_shrunk_first_root(a, b, c, root):
    alpha = cert.largest_alpha(t([a]), t([b]), t([c]))
    assert alpha.tolist() == [root * SHRINK]


@pytest.mark.parametrize("a,b,c", [
    (0.0, 1.0, 0.0),              # increasing
    (1.0, -1.0, 0.5),             # convex dip that stays above zero
    (0.0, -1.0, 1.0),             # reaches zero exactly at alpha = 1
    (-1.0, 0.0, 4.0),             # concave, root at 2 beyond the segment
    (0.0, 0.0, math.inf),         # an inactive row
])
def test_largest_alpha_is_one_where_nothing_crosses_before_one(a, b, c):
    assert cert.largest_alpha(t([a]), t([b]), t([c])).tolist() == [1.0]


def test_largest_alpha_takes_the_earliest_row_per_element():
    a = t([0.0, 0.0, -1.0], [0.0, 1.0, 0.0])
    b = t([-2.0, -4.0, 0.0], [1.0, -1.0, 0.0])
    c = t([1.0, 1.0, 1.0], [1.0, 0.5, 2.0])
    assert cert.largest_alpha(a, b, c).tolist() == [0.25 * SHRINK, 1.0]
    # per agent ([B, N, C], decentralized): the earliest row of each agent
    la, lb, lc = a.view(1, 2, 3), b.view(1, 2, 3), c.view(1, 2, 3)
    assert cert.largest_alpha(la, lb, lc).tolist() == [[0.25 * SHRINK, 1.0]]
    for dtype in (D, torch.float32):
        e = torch.zeros(2, 3, 0, dtype=dtype)
        out = cert.largest_alpha(e, e, e)
        assert out.shape == (2, 3) and out.dtype == dtype and (out == 1).all()


def test_largest_alpha_falls_back_when_the_root_is_off(monkeypatch):
    """A closed-form root that rounding put past the crossing: a slightly smaller step
    (1e-6 relative) where that holds, else the stop action."""
    a, b, c = t([0.0], [0.0]), t([-2.0], [-2.0]), t([1.0], [1.0])  # root 0.5
    off = t(0.5 * (1 + 1e-7), 0.6)
    monkeypatch.setattr(cert, "first_crossing", lambda a, b, c: off.view(2, 1))
    first = 0.5 * (1 + 1e-7) * SHRINK
    assert cert.largest_alpha(a, b, c).tolist() == [first * (1 - 1e-6), 0.0]
    monkeypatch.setattr(cert, "first_crossing", lambda a, b, c: t([[3.0]]))
    assert cert.largest_alpha(t([0.0]), t([-0.5]), t([1.0])).tolist() == [[1.0]]


def test_pull_back_only_where_the_rows_fail():
    a = t([0.0], [0.0], [0.0])
    b = t([-2.0], [-4.0], [1.0])
    c = t([1.0], [1.0], [1.0])
    ones = torch.ones(3, dtype=D)
    ok = cert._holds(a, b, c, ones)
    assert ok.tolist() == [False, False, True]
    alpha = cert._pull_back(a, b, c, ok, ones)
    assert alpha.tolist() == [0.5 * SHRINK, 0.25 * SHRINK, 1.0]
    assert ones.tolist() == [1.0, 1.0, 1.0], "the ones are not written into"
    # rows claimed to hold are not searched (the caller verified them)
    assert cert._pull_back(a, b, c, torch.ones(3, dtype=torch.bool), ones).tolist() == [1, 1, 1]
    local = cert._pull_back(a.view(1, 3, 1), b.view(1, 3, 1), c.view(1, 3, 1), ok.view(1, 3),
                            torch.ones(1, 3, dtype=D))
    assert local.tolist() == [[0.5 * SHRINK, 0.25 * SHRINK, 1.0]]


# ---------------------------------------------------------------- stacking the conditions
def test_stack_quadratics_concatenates_in_builder_order():
    s = state(B=2, N=3)
    one = Quad(t([1.0, 2.0], [3.0, 4.0]), t([5.0, 6.0], [7.0, 8.0]), t([9.0, 10.0], [11.0, 12.0]),
               local=[torch.full((2, 3, 1), v, dtype=D) for v in (1.0, 2.0, 3.0)])
    per_agent = torch.arange(6, dtype=D).view(2, 3, 1)  # an agent-shaped condition
    two = Quad(per_agent, per_agent + 10, per_agent + 20,
               local=[per_agent.expand(2, 3, 2) + k for k in (0.0, 10.0, 20.0)])
    d = torch.zeros(2, 3, 2, dtype=D)
    a, b, c = cert.stack_quadratics([one, two], s, d)
    assert a.tolist() == [[1, 2, 0, 1, 2], [3, 4, 3, 4, 5]]
    assert b.tolist() == [[5, 6, 10, 11, 12], [7, 8, 13, 14, 15]]
    assert c.tolist() == [[9, 10, 20, 21, 22], [11, 12, 23, 24, 25]]
    la, lb, lc = cert.stack_quadratics([one, two], s, d, local=True)
    assert la.shape == lb.shape == lc.shape == (2, 3, 3)
    assert la[1, 2].tolist() == [1.0, 5.0, 5.0]
    assert lb[1, 2].tolist() == [2.0, 15.0, 15.0]
    assert lc[1, 2].tolist() == [3.0, 25.0, 25.0]
    for local, shape in ((False, (2, 0)), (True, (2, 3, 0))):
        za, zb, zc = cert.stack_quadratics([], s, d, local=local)
        for z in (za, zb, zc):
            assert z.shape == shape and z.dtype == D


# ---------------------------------------------------------------- joint certificate
def segment(s, cand, alpha):
    return s.u_stop + alpha.view(-1, 1, 1) * (cand - s.u_stop)


def test_certify_joint_keeps_passing_candidates_and_pulls_back_the_others():
    s = state(B=3)
    cand = torch.randn(3, 2, 2, generator=torch.Generator().manual_seed(1), dtype=D)
    # env 0 holds at alpha = 1; env 1 crosses at 0.5; env 2 is a barrier a rounding
    # below zero at the stop action that does not decrease: it only must not decrease
    q = Quad(t([0.0], [0.0], [0.0]), t([1.0], [-2.0], [0.0]), t([1.0], [1.0], [-1e-13]))
    res = cert.certify_joint([q], s, cand)
    assert res.alpha.tolist() == [1.0, 0.5 * SHRINK, 1.0]
    assert torch.equal(res.action[0], cand[0]) and torch.equal(res.action[2], cand[2])
    assert torch.equal(res.action[1], segment(s, cand, res.alpha)[1])
    assert res.exact_ok.tolist() == [True, False, True]
    assert res.pulled_back.tolist() == [False, True, False]
    trusted = cert.certify_joint([q], s, cand, torch.tensor([False, True, True]))
    assert trusted.exact_ok.tolist() == [False, False, True]
    assert torch.equal(trusted.action, res.action), "trust only changes the report"


def test_certify_joint_applies_and_verifies_the_requirement():
    s = state(B=3)
    cand = torch.randn(3, 2, 2, generator=torch.Generator().manual_seed(2), dtype=D)
    rows = Quad(t([0.0], [0.0], [0.0]), t([-2.0], [1.0], [1.0]), t([1.0], [1.0], [1.0]))
    # a monotone requirement: alpha' = min(alpha, 0.3) in env 1 only
    req = Requirement(lambda al: torch.where(torch.arange(3) == 1, al.clamp_max(0.3), al))
    res = cert.certify_joint([rows, req], s, cand)
    assert res.alpha.tolist() == [0.5 * SHRINK, 0.3, 1.0]
    assert len(req.calls) == 2, "the requirement is checked again at its own answer"
    assert req.calls[0].tolist() == [0.5 * SHRINK, 1.0, 1.0]
    assert torch.equal(res.action, torch.where(
        (res.alpha >= 1).view(-1, 1, 1), cand, segment(s, cand, res.alpha)))
    assert res.exact_ok.tolist() == [False, False, True]
    # a requirement that does not hold at its own answer: the stop action
    shrinking = Requirement(lambda al: torch.where(torch.arange(3) == 2, 0.5 * al, al))
    res = cert.certify_joint([rows, shrinking], s, cand)
    assert res.alpha.tolist() == [0.5 * SHRINK, 1.0, 0.0]
    assert torch.equal(res.action[2], s.u_stop[2])
    assert res.pulled_back.tolist() == [True, False, True]
    # no requirement pulled back: checked once only
    once = Requirement(lambda al: al)
    cert.certify_joint([rows, once], s, cand)
    assert len(once.calls) == 1


def test_certify_joint_rejects_a_requirement_step_where_the_rows_fail():
    """Rows checked at alpha = 1 only (a convex dip: 4a^2 - 4a + 0.75 >= 0 at 1, < 0 at
    0.5): a requirement that pulls back into the dip gets the stop action."""
    s = state(B=2)
    cand = torch.randn(2, 2, 2, generator=torch.Generator().manual_seed(3), dtype=D)
    rows = Quad(t([4.0], [0.0]), t([-4.0], [1.0]), t([0.75], [1.0]))
    half = Requirement(lambda al: torch.full_like(al, 0.5))
    res = cert.certify_joint([rows, half], s, cand)
    assert res.alpha.tolist() == [0.0, 0.5]
    assert torch.equal(res.action[0], s.u_stop[0])


# ---------------------------------------------------------------- decentralized certificate
def test_certify_local_steps_every_agent_on_its_own():
    s = state(B=2, N=3)
    cand = torch.randn(2, 3, 2, generator=torch.Generator().manual_seed(4), dtype=D)
    la = torch.zeros(2, 3, 1, dtype=D)
    lb = t([[-2.0], [1.0], [-4.0]], [[1.0], [0.0], [0.0]])
    lc = t([[1.0], [1.0], [1.0]], [[1.0], [-1e-13], [2.0]])
    q = Quad(t([0.0]), t([0.0]), t([0.0]), local=[la, lb, lc])
    res = cert.certify_local([q], s, cand)
    want = [[0.5 * SHRINK, 1.0, 0.25 * SHRINK], [1.0, 1.0, 1.0]]
    assert res.alpha.tolist() == want
    assert res.exact_ok.tolist() == [[False, True, False], [True, True, True]]
    assert res.pulled_back.tolist() == [[True, False, True], [False, False, False]]
    step = s.u_stop + res.alpha.unsqueeze(-1) * (cand - s.u_stop)
    assert torch.equal(res.action[0, 0], step[0, 0]) and torch.equal(res.action[0, 2], step[0, 2])
    assert torch.equal(res.action[1], cand[1]) and torch.equal(res.action[0, 1], cand[0, 1])
    trusted = torch.tensor([[True, True, True], [True, False, True]])
    assert cert.certify_local([q], s, cand, trusted).exact_ok.tolist() == [
        [False, True, False], [True, False, True]]
    fast = cert.certify_local([q], s, cand, pull_back=False)
    assert fast.alpha.tolist() == [[0.0, 1.0, 0.0], [1.0, 1.0, 1.0]]
    assert torch.equal(fast.action[0, 0], s.u_stop[0, 0])
    assert torch.equal(fast.action[0, 2], s.u_stop[0, 2])
    assert torch.equal(fast.action[1], cand[1])
    assert fast.pulled_back.tolist() == [[True, False, True], [False, False, False]]


# ---------------------------------------------------------------- diagnostics
def test_joint_margins_name_every_builder_once():
    s = state(B=2)
    ones = torch.ones(2, 1, dtype=D)
    bs = [Quad(ones, ones, t([1.0, -2.0], [3.0, 4.0])),
          Quad(ones, ones, torch.arange(4, dtype=D).view(2, 2, 1)),
          Quad(ones, ones, t([5.0], [6.0]), name="other"),
          Quad(ones, ones, t([7.0], [8.0]))]
    m = cert.joint_margins(bs, s, s.u_stop)
    assert list(m) == ["quad", "quad_", "other", "quad__"]
    assert m["quad"].tolist() == [[1.0, -2.0], [3.0, 4.0]]
    assert m["quad_"].tolist() == [[0.0, 1.0], [2.0, 3.0]]
    assert m["quad__"].tolist() == [[7.0], [8.0]]


def test_joint_violation_is_the_worst_margin_and_the_broken_requirement():
    s = state(B=3)
    ones = torch.ones(3, 1, dtype=D)
    margins = Quad(ones, ones, t([0.5, -0.25], [2.0, 1.0], [-1.0, 3.0]))
    req = Requirement(lambda al: torch.where(torch.arange(3) == 1, 0.5 * al, al))
    worst, broken = cert.joint_violation([margins, req], s, s.u_stop)
    assert worst.tolist() == [0.25, 0.0, 1.0]
    assert broken.tolist() == [False, True, False]
    assert req.calls[0].tolist() == [1.0, 1.0, 1.0]
    worst, broken = cert.joint_violation([req], s, s.u_stop)  # a builder with no margins
    assert worst.tolist() == [0.0, 0.0, 0.0] and worst.dtype == D
    assert broken.tolist() == [False, True, False]
    worst, broken = cert.joint_violation([], s, s.u_stop)
    assert worst.tolist() == [0.0, 0.0, 0.0] and worst.dtype == D and not broken.any()


# ---------------------------------------------------------------- the certify stage's outputs
def test_delivered_dtype_is_at_least_float32():
    assert certify.delivered_dtype(torch.float16) == torch.float32
    assert certify.delivered_dtype(torch.bfloat16) == torch.float32
    assert certify.delivered_dtype(torch.float32) == torch.float32
    assert certify.delivered_dtype(torch.float64) == torch.float64


def screen(passed, unsafe, need, nominal, nominal_ok):
    return Screen(nominal=nominal, nominal_ok=torch.tensor(nominal_ok), unsafe=torch.tensor(unsafe),
                  passed=torch.tensor(passed), need=torch.tensor(need))


def test_certify_stage_joint_outputs():
    """Env 0 passes (its float32 nominal is executed bit for bit), env 1's QP answer is
    pulled back to alpha = 0.5, env 2's state is unsafe (the stop action), env 3's
    answer passes but agent 1's nominal is not finite."""
    s = state(B=4)
    g = torch.Generator().manual_seed(5)
    u_raw = (torch.randn(4, 2, 2, generator=g, dtype=D) * 3).float()
    u_raw[3, 1] = float("nan")
    nominal = u_raw.to(D).clone()
    nominal[3, 1] = s.u_stop[3, 1]
    cand = torch.randn(4, 2, 2, generator=g, dtype=D)
    rows = Quad(t([0.0], [0.0], [0.0], [0.0]), t([-0.5], [-2.0], [-0.5], [1.0]),
                t([1.0], [1.0], [1.0], [1.0]))
    sc = screen([True, False, False, False], [False, False, True, False],
                [False, True, False, True], nominal,
                [[True, True], [True, True], [True, True], [True, False]])
    stage = certify.CertifyStage([rows], local=False, intervention_tol=1e-3, dtype=D)
    solved = torch.tensor([True, True, True, False])
    out = stage(s, u_raw, sc, cand, solved)
    assert out.action.dtype == torch.float32 and out.correction.dtype == torch.float32
    assert torch.equal(out.action[0], u_raw[0])
    half = 0.5 * SHRINK
    assert torch.equal(out.action[1], (s.u_stop[1] + half * (cand[1] - s.u_stop[1])).float())
    assert torch.equal(out.action[2], s.u_stop[2].float())
    assert torch.equal(out.action[3], cand[3].float())
    assert out.alpha.tolist() == [1.0, half, 1.0, 1.0]
    # the fallback: unsafe state, a pulled-back or untrusted answer, a non-finite nominal
    assert out.fallback.tolist() == [False, True, True, True]
    ref = u_raw.to(D).nan_to_num(0.0)
    ref[3, 1] = 0.0
    want = torch.hypot(*(out.action.to(D) - ref).unbind(-1)).unsqueeze(-1)
    assert torch.equal(out.correction, want.float()), "computed in float64, then delivered"
    assert out.correction[0].eq(0).all()
    assert out.intervened.shape == (4, 2, 1)
    assert out.intervened[:, :, 0].tolist() == [
        [False, False], [True, True], [True, True], [True, True]]
    assert out.fallback_agent is None and out.pending is None
    # the same with a trusted env 3: only its non-finite nominal makes it a fallback
    sc3 = screen([False] * 4, [False] * 4, [False, False, False, True], nominal,
                 [[True, True]] * 3 + [[True, True]])
    out3 = stage(s, u_raw.nan_to_num(0.0), sc3, cand, torch.ones(4, dtype=torch.bool))
    assert out3.fallback.tolist() == [False, False, False, False]
    assert out3.alpha.tolist() == [1.0, 1.0, 1.0, 1.0]
    assert torch.equal(out3.action[0], nominal[0].float()), "not needed: the nominal"


def test_certify_stage_intervention_tolerance_and_huge_corrections():
    s = state(B=1)
    big = torch.full((1, 2, 2), 3e38, dtype=torch.float32)
    nominal = big.to(D)
    rows = Quad(t([0.0]), t([1.0]), t([1.0]))
    sc = screen([False], [True], [False], nominal, [[True, True]])
    out = certify.CertifyStage([rows], local=False, intervention_tol=1e-3, dtype=D)(
        s, big, sc, s.u_stop, torch.ones(1, dtype=torch.bool))
    assert torch.isfinite(out.correction).all(), "clamped to the delivered dtype's range"
    assert out.correction.eq(torch.finfo(torch.float32).max).all()
    # a correction at the tolerance is not an intervention; one above it is
    u = s.u_stop.float()
    for shift, flag in ((0.0, False), (0.25, True)):
        u_raw = (s.u_stop + torch.tensor([shift, 0.0], dtype=D)).float()
        sc = screen([False], [True], [False], u_raw.to(D), [[True, True]])
        out = certify.CertifyStage([rows], local=False, intervention_tol=0.25 - 1e-6 if flag
                                   else 0.0, dtype=D)(s, u_raw, sc, s.u_stop,
                                                      torch.ones(1, dtype=torch.bool))
        assert torch.equal(out.action, u)
        assert out.intervened.tolist() == [[[flag], [flag]]]


def test_certify_stage_decentralized_outputs():
    """Agent-level screen: env 0 agent 0 passes, agent 1 is pulled back (its own
    condition crosses at 0.25), agent 2 is unsafe; env 1's agents all need the QP and
    all pass their checks."""
    s = state(B=2, N=3)
    g = torch.Generator().manual_seed(6)
    u_raw = torch.randn(2, 3, 2, generator=g, dtype=D)
    cand = torch.randn(2, 3, 2, generator=g, dtype=D)
    la = torch.zeros(2, 3, 1, dtype=D)
    lb = t([[1.0], [-4.0], [-4.0]], [[1.0], [1.0], [0.0]])
    lc = t([[1.0], [1.0], [1.0]], [[1.0], [1.0], [1.0]])
    q = Quad(t([0.0]), t([0.0]), t([0.0]), local=[la, lb, lc])
    sc = screen([[True, False, False], [False, False, False]],
                [[False, False, True], [False, False, False]],
                [[False, True, False], [True, True, True]], u_raw.clone(), [[True] * 3] * 2)
    stage = certify.CertifyStage([q], local=True, intervention_tol=1e-9, dtype=D)
    solved = torch.tensor([True, True, True, True, False, True])
    out = stage(s, u_raw, sc, cand.reshape(6, 1, 2), solved)
    quarter = 0.25 * SHRINK
    assert out.alpha.tolist() == [[1.0, quarter, 1.0], [1.0, 1.0, 1.0]]
    assert torch.equal(out.action[0, 0], u_raw[0, 0])
    assert torch.equal(out.action[0, 1], s.u_stop[0, 1] + quarter * (cand[0, 1] - s.u_stop[0, 1]))
    assert torch.equal(out.action[0, 2], s.u_stop[0, 2])
    assert torch.equal(out.action[1], cand[1])
    assert out.fallback_agent.tolist() == [[False, True, True], [False, True, False]]
    assert out.fallback.tolist() == [True, True]
    assert out.pending is None
    fast = stage(s, u_raw, sc, cand.reshape(6, 1, 2), solved, pull_back=False)
    assert fast.alpha.tolist() == [[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]]
    assert torch.equal(fast.action[0, 1], s.u_stop[0, 1])
    assert fast.pending is not None and bool(fast.pending)
    calm = screen([[True, False, False], [False] * 3], [[False, False, True], [False] * 3],
                  [[False, False, False], [True] * 3], u_raw.clone(), [[True] * 3] * 2)
    quiet = stage(s, u_raw, calm, cand.reshape(6, 1, 2), torch.ones(6, dtype=torch.bool),
                  pull_back=False)
    assert not bool(quiet.pending), "the failing agent did not need the QP"
    assert quiet.fallback_agent.tolist() == [[False, False, True], [False, False, False]]
    assert quiet.fallback.tolist() == [True, False]
    assert torch.equal(quiet.action[0, 1], u_raw[0, 1]), "not needed, not passed: the nominal"


def test_the_compiled_branches_give_the_eager_results(monkeypatch):
    """Under `torch.compile` the pull-back runs on every row and the requirement is always
    checked again (no data-dependent branches): the same alpha and actions as eager."""
    s = state(B=3)
    cand = torch.randn(3, 2, 2, generator=torch.Generator().manual_seed(7), dtype=D)
    a, b, c = t([0.0], [0.0], [0.0]), t([-2.0], [1.0], [-4.0]), t([1.0], [1.0], [1.0])
    ones = torch.ones(3, dtype=D)
    ok = cert._holds(a, b, c, ones)
    rows = Quad(a, b, c)
    req = Requirement(lambda al: torch.where(torch.arange(3) == 1, al.clamp_max(0.3), al))
    eager_alpha = cert._pull_back(a, b, c, ok, ones)
    eager = cert.certify_joint([rows, req], s, cand)
    shrinking = Requirement(lambda al: torch.where(torch.arange(3) == 2, 0.5 * al, al))
    eager_shrunk = cert.certify_joint([rows, shrinking], s, cand)
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    assert torch.equal(cert._pull_back(a, b, c, ok, ones), eager_alpha)
    assert eager_alpha.tolist() == [0.5 * SHRINK, 1.0, 0.25 * SHRINK]
    compiled = cert.certify_joint([rows, req], s, cand)
    assert torch.equal(compiled.alpha, eager.alpha) and torch.equal(compiled.action, eager.action)
    assert torch.equal(cert.certify_joint([rows, shrinking], s, cand).alpha, eager_shrunk.alpha)
    assert eager_shrunk.alpha.tolist() == [0.5 * SHRINK, 1.0, 0.0]
    steady = Requirement(lambda al: al)
    cert.certify_joint([rows, steady], s, cand)
    assert len(steady.calls) == 2, "compiled: the requirement is always checked again"


# ---------------------------------------------------------------- robust margins
class TightQuad(Quad):
    """`Quad` with a fixed `tightening` (joint `[B, C]`) and `local_tightening` (`[B, N, C]`)."""

    def __init__(self, a, b, c, tight, *, local=None, local_tight=None):
        super().__init__(a, b, c, local=local, name="tight")
        self.tight = torch.as_tensor(tight, dtype=D)
        self.local_tight = None if local_tight is None else torch.as_tensor(local_tight, dtype=D)

    def tightening(self, state):
        return self.tight

    def local_tightening(self, state):
        return self.local_tight


def test_robust_constants_by_hand():
    c = torch.tensor([0.5, 0.2, -1e-12, 3.0], dtype=D)
    tight = torch.tensor([0.5, 0.3, 0.1, 1.0], dtype=D)
    c_rob, c_line = cert.robust_constants(c, tight)
    # c_robust = max(c, 0) - t; the line search keeps it where >= 0, else max(c, 0)
    assert c_rob.tolist() == pytest.approx([0.0, -0.1, -0.1, 2.0], abs=1e-15)
    assert c_line.tolist() == pytest.approx([0.0, 0.2, 0.0, 2.0], abs=1e-15)
    assert c_line[0] == 0.0  # exactly at the robust bound: the robust constant, not c
    c0, line = cert.robust_constants(c, None)
    assert c0.tolist() == [0.5, 0.2, 0.0, 3.0] and torch.equal(line, c0)


def test_certify_joint_and_local_pull_back_to_the_robust_condition():
    # q(alpha) = 1 - alpha holds up to 1; tightened by 0.5 it holds up to 0.5
    s = state(B=2, N=2)
    cand = torch.randn(2, 2, 2, generator=torch.Generator().manual_seed(5), dtype=D)
    q = TightQuad(t([0.0], [0.0]), t([-1.0], [-1.0]), t([1.0], [1.0]), t([0.5], [0.0]))
    steady = Requirement(lambda al: al)
    res = cert.certify_joint([q, steady], s, cand)
    assert res.alpha.tolist() == [0.5 * SHRINK, 1.0]
    assert res.exact_ok.tolist() == [False, True]
    assert len(steady.calls) >= 2, "a robust shield checks the requirement at the candidate"
    exact = Quad(t([0.0], [0.0]), t([-1.0], [-1.0]), t([1.0], [1.0]))
    assert cert.certify_joint([exact, steady], s, cand).alpha.tolist() == [1.0, 1.0]
    # the robust requirement at the candidate: rows that pass do not excuse a broken one
    broken = Requirement(lambda al: torch.where(torch.arange(2) == 1, 0.5 * al, al))
    ok = TightQuad(t([0.0], [0.0]), t([-1.0], [-1.0]), t([3.0], [3.0]), t([0.5], [0.5]))
    res = cert.certify_joint([ok, broken], s, cand)
    assert res.exact_ok.tolist() == [True, False] and res.alpha.tolist()[0] == 1.0
    assert res.alpha.tolist()[1] < 1.0
    la, lb = torch.zeros(2, 2, 1, dtype=D), torch.full((2, 2, 1), -1.0, dtype=D)
    lc = torch.ones(2, 2, 1, dtype=D)
    lq = TightQuad(t([0.0]), t([0.0]), t([0.0]), t([0.0]), local=[la, lb, lc],
                   local_tight=t([[0.5], [0.0]], [[0.0], [0.75]]))
    res = cert.certify_local([lq], s, cand)
    assert res.alpha.tolist() == [[0.5 * SHRINK, 1.0], [1.0, 0.25 * SHRINK]]


def test_stack_tightenings_lays_zeros_in_an_untightened_builders_layout():
    s = state(B=1, N=2)
    tq = TightQuad(t([0.0]), t([0.0]), t([1.0]), t([0.5]), local=[torch.zeros(1, 2, 1, dtype=D)] * 3,
                   local_tight=t([[0.25], [0.75]]))
    plain = Quad(t([0.0, 0.0]), t([0.0, 0.0]), t([1.0, 2.0]), local=[torch.ones(1, 2, 3, dtype=D)] * 3)
    assert cert.stack_tightenings([plain], s) is None
    joint = cert.stack_tightenings([tq, plain], s)
    assert joint.tolist() == [[0.5, 0.0, 0.0]]
    local = cert.stack_tightenings([tq, plain], s, local=True)
    assert local.tolist() == [[[0.25, 0.0, 0.0, 0.0], [0.75, 0.0, 0.0, 0.0]]]
    d = torch.zeros(1, 2, 2, dtype=D)
    assert joint.shape == cert.stack_quadratics([tq, plain], s, d)[2].shape
    assert local.shape == cert.stack_quadratics([tq, plain], s, d, local=True)[2].shape


def test_joint_violation_reads_the_requirement_along_u_minus_u_stop():
    s = state(B=3)
    assert float(s.u_stop.abs().amax()) > 0.1  # moving agents: u_stop = -v / dt != 0

    class Along(Requirement):
        def joint_requirement(self, state, direction, alpha):
            self.direction = direction.clone()
            return alpha

    req = Along(lambda al: al)
    u = torch.randn(3, 2, 2, generator=torch.Generator().manual_seed(9), dtype=D)
    cert.joint_violation([req], s, u)
    assert torch.equal(req.direction, u - s.u_stop)

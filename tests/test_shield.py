"""The CBF shield without TorchRL: dynamics, builders, certificate, joint/decentralized QPs.

Property tests draw random *safe* states (collision-free, connected on xi, speeds
within v_max) and adversarial nominal actions, and check the exact discrete-time CBF
conditions of the executed action -- never the QP's linear rows.
"""

from __future__ import annotations

import math
import warnings

import _geometry as ref
import numpy as np
import pytest
import torch
from _builders import NoFlyZone
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safe_coverage.shield import (
    BoundaryBuilder,
    CBFShield,
    CollisionBuilder,
    ConnectivityBuilder,
    ConstraintBuilder,
    DoubleIntegrator,
    InputBound,
    ObstacleBuilder,
    QPSolution,
    QPStatus,
    ShieldState,
    VelocityLimit,
)
from safe_coverage.shield import certificate as cert
from safe_coverage.shield.backends import available_backends
from safe_coverage.shield.constraints import critical_edges, first_crossing, graph_connected

D = torch.float64
DT, VMAX, UMAX = 0.5, 1.0, 2.0
RM, RC, REPS, RO, RS = 0.2, 6.0, 3.0, 0.5, 2.5
DYN = DoubleIntegrator(DT, VMAX, UMAX)


def paper_builders(boundary: bool = False) -> list[ConstraintBuilder]:
    b = [
        CollisionBuilder(RM, neighbour_radius=RC),
        ConnectivityBuilder(RC, REPS),
        ObstacleBuilder(RO, sensing_radius=RS),
        VelocityLimit(VMAX),
        InputBound(UMAX),
    ]
    if boundary:
        b.append(BoundaryBuilder((0.0, 0.0), (20.0, 20.0)))
    return b


def shield(
    mode: str = "joint", backend="torch", boundary: bool = False, n: int = 4, **kw
) -> CBFShield:
    return CBFShield(
        paper_builders(boundary), dynamics=DYN, n_agents=n, mode=mode, backend=backend, **kw
    )


def state(x, v=None, obs=None) -> ShieldState:
    x = torch.as_tensor(x, dtype=D)
    if x.dim() == 2:
        x = x.unsqueeze(0)
    v = torch.zeros_like(x) if v is None else torch.as_tensor(v, dtype=D).reshape(x.shape)
    obs = (
        x.new_zeros(x.shape[0], 0, 2)
        if obs is None
        else torch.as_tensor(obs, dtype=D).reshape(x.shape[0], -1, 2)
    )
    return ShieldState(x, v, obs, DYN)


@pytest.fixture(autouse=True)
def _one_thread():
    """Small batched ops run single-threaded: on a shared 2-core machine intra-op threads
    contend with other processes and slow these tests down by an order of magnitude."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ----------------------------------------------------------------------------- generators
def safe_states(gen: torch.Generator, B: int, N: int, K: int, vscale: float):
    """Random safe states: xi collision-free and connected (chain growth), |v| <= v_max,
    obstacles outside R_o (+ margin) of every xi; x = xi - dt v."""
    xi = torch.zeros(B, N, 2, dtype=D)
    xi[:, 0] = 10.0 + torch.rand(B, 2, generator=gen, dtype=D)
    for k in range(1, N):
        placed = torch.zeros(B, dtype=torch.bool)
        cand = xi[:, 0].clone()
        for _ in range(200):
            parent = torch.randint(0, k, (B,), generator=gen)
            r = 0.45 + 5.45 * torch.rand(B, generator=gen, dtype=D)
            th = 2 * math.pi * torch.rand(B, generator=gen, dtype=D)
            p = xi[torch.arange(B), parent] + r.unsqueeze(-1) * torch.stack(
                [th.cos(), th.sin()], -1
            )
            ok = ((xi[:, :k] - p.unsqueeze(1)).norm(dim=-1) > 2 * RM + 0.02).all(-1)
            take = ok & ~placed
            cand = torch.where(take.unsqueeze(-1), p, cand)
            placed |= ok
            if bool(placed.all()):
                break
        assert bool(placed.all())
        xi[:, k] = cand
    speed = vscale * VMAX * torch.rand(B, N, 1, generator=gen, dtype=D)
    th = 2 * math.pi * torch.rand(B, N, 1, generator=gen, dtype=D)
    v = speed * torch.cat([th.cos(), th.sin()], -1)
    obs = torch.full((B, K, 2), math.nan, dtype=D)
    for k in range(K):
        p = xi[:, 0] + (torch.rand(B, 2, generator=gen, dtype=D) * 2 - 1) * 4.0
        ok = ((xi - p.unsqueeze(1)).norm(dim=-1) > RO + 0.02).all(-1)
        obs[:, k] = torch.where(ok.unsqueeze(-1), p, torch.full_like(p, math.nan))
    obs = torch.where(torch.isnan(obs), torch.full_like(obs, 100.0), obs)  # far away: inactive
    return xi - DT * v, v, obs


def adversarial(gen: torch.Generator, x, v, obs, kind: str):
    B, N, _ = x.shape
    xi = x + DT * v
    if kind == "random":
        return (torch.rand(B, N, 2, generator=gen, dtype=D) * 2 - 1) * 3 * UMAX
    if kind == "obstacle" and obs.shape[1] == 0:
        kind = "collide"
    if kind == "collide":
        d = xi.unsqueeze(2) - xi.unsqueeze(1)
        d2 = d.square().sum(-1) + torch.eye(N, dtype=D) * 1e9
        j = d2.argmin(-1)
        to = xi[torch.arange(B).unsqueeze(-1), j] - xi
        return 2.5 * UMAX * to / to.norm(dim=-1, keepdim=True)
    if kind == "scatter":
        out = xi - xi.mean(1, keepdim=True)
        return 2.5 * UMAX * out / out.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    if kind == "obstacle":
        d = obs.unsqueeze(1) - xi.unsqueeze(2)
        j = d.square().sum(-1).argmin(-1)
        to = obs[torch.arange(B).unsqueeze(-1), j] - xi
        return 2 * UMAX * to / to.norm(dim=-1, keepdim=True)
    if kind == "huge":
        return torch.randn(B, N, 2, generator=gen, dtype=D) * 1e6
    if kind == "near_stop":
        return -v / DT + 1e-3 * torch.randn(B, N, 2, generator=gen, dtype=D)
    raise ValueError(kind)


def exact_violation(builders, x, v, obs, u) -> torch.Tensor:
    """Max violation of every exact condition (direct evaluation), ``[B]``."""
    s = ShieldState(x, v, obs, DYN)
    worst = torch.cat([b.margin(s, u).reshape(x.shape[0], -1) for b in builders], -1).amin(-1)
    return (-worst).clamp_min(0.0)


def predicted_graph_connected(x, v, u) -> torch.Tensor:
    xi1 = DYN.predict(x + DT * v, v, u)
    d = (xi1.unsqueeze(2) - xi1.unsqueeze(1)).norm(dim=-1)
    return graph_connected(d <= RC)


def daqp_reference(problem):
    """Tiny local reference: DAQP per QP at tight tolerances (independent of the registry)."""
    import daqp

    B = problem.batch_size
    xs, status = [], []
    for k in range(B):
        m = problem.mask[k]
        A = problem.G[k][m].numpy().astype(np.float64)
        bu = problem.h[k][m].numpy().astype(np.float64)
        H = problem.P[k].numpy().astype(np.float64)
        f = problem.q[k].numpy().astype(np.float64)
        if A.shape[0] == 0:
            xs.append(np.linalg.solve(H, -f))
            status.append(0)
            continue
        x, _, flag, _ = daqp.solve(
            H,
            f,
            np.ascontiguousarray(A),
            bu,
            np.full_like(bu, -1e30),
            np.zeros(len(bu), dtype=np.intc),
            primal_tol=1e-12,
            dual_tol=1e-12,
        )
        xs.append(np.asarray(x))
        status.append(0 if flag == 1 else 1)
    return torch.tensor(np.stack(xs), dtype=D), torch.tensor(status)


# ----------------------------------------------------------------------------- dynamics
def test_double_integrator():
    m = DoubleIntegrator(0.5, 1.0, 2.0)
    x = torch.tensor([[1.0, 2.0]], dtype=D)
    v = torch.tensor([[0.4, -0.2]], dtype=D)
    u = torch.tensor([[1.0, 1.0]], dtype=D)
    xi = m.compensated(x, v)
    assert torch.equal(xi, torch.tensor([[1.2, 1.9]], dtype=D))
    assert torch.allclose(m.predict(xi, v, u), xi + 0.5 * v + 0.25 * u)
    # the stop action keeps xi and zeroes the velocity; x_{k+1} = xi_k
    us = m.stop_action(v)
    assert torch.allclose(m.predict(xi, v, us), xi)
    x1, v1 = m.step(x, v, us)
    assert torch.allclose(v1, torch.zeros_like(v1)) and torch.allclose(x1, xi)
    # prediction agrees with two integrator steps
    x1, v1 = m.step(x, v, u)
    assert torch.allclose(m.compensated(x1, v1), m.predict(xi, v, u))


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(dt=0.5, v_max=1.0, u_max=1.5), "u_max"),
        (dict(dt=0.0, v_max=1.0, u_max=2.0), "dt"),
        (dict(dt=0.5, v_max=-1.0, u_max=2.0), "v_max"),
        (dict(dt=0.5, v_max=1.0, u_max=math.inf), "u_max"),
    ],
)
def test_double_integrator_validation(kw, field):
    with pytest.raises(ValueError, match=f"DoubleIntegrator.{field}"):
        DoubleIntegrator(**kw)


# ----------------------------------------------------------------------------- builders
def test_collision_exact_by_hand():
    x = torch.tensor([[0.0, 0.0], [1.0, 0.0], [9.0, 0.0]], dtype=D)
    v = torch.tensor([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.0]], dtype=D)
    s = state(x, v)
    b = CollisionBuilder(0.2, neighbour_radius=6.0, eta=0.25)
    # xi = (0.25, 0), (0.75, 0), (9, 0): h_01 = 0.5^2 - 0.16
    assert b.barrier(s)[0, 0].item() == pytest.approx(0.25 - 0.16)
    assert b.active(s).tolist() == [[True, False, False]]  # (0,2), (1,2) farther than R_c
    u = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [0.0, 0.0]]], dtype=D)
    m = b.margin(s, u)
    xi1_0 = np.array([0.25 + 0.25 + 0.25, 0.0])
    xi1_1 = np.array([0.75 - 0.25 + 0.0, 0.5])
    hand = np.sum((xi1_0 - xi1_1) ** 2) - 0.16 - 0.75 * (0.25 - 0.16)
    assert m[0, 0, 0].item() == pytest.approx(hand, abs=1e-12)
    assert math.isinf(m[0, 1, 0].item()) and math.isinf(m[0, 2, 0].item())
    # the quadratic agrees with the direct margin, and the linear row with its tangent
    a, bq, c = b.quadratic(s, u - s.u_stop)
    assert (a + bq + c)[0, 0, 0].item() == pytest.approx(hand, abs=1e-12)
    rows = b.linearize(s)
    lin = rows.h[0, 0, 0] - (rows.g[0, 0, 0] * (u[0, 0] - u[0, 1])).sum()
    tangent = (c + bq)[0, 0, 0]  # eta h + b alpha: the linearisation at alpha = 0
    assert lin.item() == pytest.approx(tangent.item(), abs=1e-12)
    assert hand >= tangent.item() - 1e-12  # convex: the linear row is conservative


def test_obstacle_exact_by_hand_and_sensing_range():
    x = torch.tensor([[0.0, 0.0], [5.0, 0.0]], dtype=D)
    obs = torch.tensor([[1.0, 0.0], [math.nan, math.nan]], dtype=D)
    s = state(x, None, obs)
    b = ObstacleBuilder(0.5, sensing_radius=2.5, eta=0.5)
    h = b.barrier(s)
    assert h[0, 0, 0].item() == pytest.approx(1.0 - 0.25)
    assert h[0, 1, 0].item() == pytest.approx(16.0 - 0.25)
    assert math.isinf(h[0, 0, 1].item())  # NaN row: absent obstacle
    assert b.active(s).tolist() == [[[True, False], [False, False]]]  # agent 1 is 4 m away
    u = torch.tensor([[[2.0, 0.0], [0.0, 0.0]]], dtype=D)
    m = b.margin(s, u)
    assert m[0, 0, 0].item() == pytest.approx((1.0 - 0.5) ** 2 - 0.25 - 0.5 * 0.75)


def test_connectivity_exact_and_local_by_hand():
    x = torch.tensor([[0.0, 0.0], [5.0, 0.0]], dtype=D)
    s = state(x)
    b = ConnectivityBuilder(6.0, 3.0, eta=0.5)
    assert b.active(s).tolist() == [[True]]  # far neighbours, no common near neighbour
    assert b.barrier(s)[0, 0].item() == pytest.approx(36.0 - 25.0)
    u = torch.tensor([[[-1.0, 1.0], [2.0, 0.0]]], dtype=D)
    d1 = np.array([0 - 0.25, 0.25]) - np.array([5 + 0.5, 0.0])
    hand = 36 - np.sum(d1**2) - 0.5 * 11.0
    assert b.margin(s, u)[0, 0, 0].item() == pytest.approx(hand, abs=1e-12)
    # concave: the linearisation over-estimates
    a, bq, c = b.quadratic(s, u - s.u_stop)
    assert (c + bq)[0, 0, 0].item() > hand
    # local midpoint discs: both hold => the pair condition holds
    loc = b.local_margin(s, u)  # [B, N, N-1]
    mid = 0.5 * np.array([-5.0, 0.0])
    rho2 = (25.0 + 0.5 * 11.0) / 4
    assert loc[0, 0, 0].item() == pytest.approx(
        rho2 - np.sum((mid + 0.25 * np.array([-1.0, 1.0])) ** 2)
    )
    assert loc[0, 1, 0].item() == pytest.approx(
        rho2 - np.sum((-mid + 0.25 * np.array([2.0, 0.0])) ** 2)
    )
    la, lb, lc = b.local_quadratic(s, u - s.u_stop)
    assert torch.allclose(la + lb + lc, loc)


def test_velocity_input_boundary_by_hand():
    v = torch.tensor([[0.6, 0.0], [0.0, 0.0]], dtype=D)
    s = state(torch.tensor([[1.0, 1.0], [5.0, 5.0]], dtype=D), v)
    u = torch.tensor([[[1.0, 0.0], [0.0, -3.0]]], dtype=D)
    vel = VelocityLimit(1.0).margin(s, u)
    assert vel[0, 0, 0].item() == pytest.approx(1.0 - (0.6 + 0.5) ** 2)
    assert vel[0, 1, 0].item() == pytest.approx(1.0 - 1.5**2)
    inp = InputBound(2.0).margin(s, u)
    assert inp[0, 0, 0].item() == pytest.approx(4.0 - 1.0) and inp[0, 1, 0].item() == pytest.approx(
        4.0 - 9.0
    )
    bnd = BoundaryBuilder((0.0, 0.0), (20.0, 20.0), margin=0.5, eta=0.5)
    # xi_0 = (1.3, 1): distances to the walls (+x, -x, +y, -y) inside [0.5, 19.5]^2
    assert bnd.barrier(s)[0, 0].tolist() == pytest.approx([18.2, 0.8, 18.5, 0.5])
    m = bnd.margin(s, u)
    xi1 = np.array([1.3 + 0.3 + 0.25, 1.0])
    assert m[0, 0, 1].item() == pytest.approx((xi1[0] - 0.5) - 0.5 * 0.8)
    # polygon rows are inside the exact discs (inner approximation) and hold at u_stop
    for bld in (VelocityLimit(1.0, sides=6), InputBound(2.0, sides=6)):
        s.nominal = u
        rows = bld.linearize(s)
        vert = torch.linalg.solve(
            torch.stack([rows.g[0, 0, 0], rows.g[0, 0, 1]]),
            torch.stack([rows.h[0, 0, 0], rows.h[0, 0, 1]]),
        )
        assert bld.margin(s, vert.expand(1, 2, 2))[0, 0, 0].item() >= 0
        assert bool(((rows.g * s.u_stop.unsqueeze(-2)).sum(-1) <= rows.h + 1e-12).all())


def test_input_bound_admits_stop_action_above_limit():
    v = torch.tensor([[1.0 + 1e-7, 0.0]], dtype=D)  # rounding above v_max
    s = state(torch.zeros(1, 2, dtype=D), v)
    assert InputBound(2.0).margin(s, s.u_stop)[0, 0, 0].item() >= 0


def test_critical_robots_definition_1():
    # 0 -- 1 far (4 m) with common near neighbour 2 (2 m from both) -> not critical;
    # 3 is 5 m from 1 and only reachable from 1 -> critical for 1.
    x = torch.tensor([[[0.0, 0.0], [4.0, 0.0], [2.0, 0.5], [9.0, 0.0]]], dtype=D)
    s = state(x)
    crit, kept = critical_edges(s.dist2, RC, REPS, triangle_rule=True)
    c = crit[0]
    assert not c[0, 1] and not c[1, 0]
    assert c[1, 3] and c[3, 1]
    assert not c[0, 2] and not c[1, 2]  # near neighbours are never critical
    assert bool((crit == crit.transpose(1, 2)).all())
    assert torch.equal(kept, crit)


def test_triangle_rule_remark_2():
    # an all-critical triangle with sides 4, 5, 5.5: the shortest (0, 1) is dropped
    x = torch.tensor([[[0.0, 0.0], [4.0, 0.0], [1.34375, math.sqrt(25 - 1.34375**2)]]], dtype=D)
    d = (x[0].unsqueeze(0) - x[0].unsqueeze(1)).norm(dim=-1)
    assert 3.0 < d[0, 1] < d[0, 2] < d[1, 2] < 6.0
    s = state(x)
    crit, kept = critical_edges(s.dist2, RC, REPS)
    assert crit[0, 0, 1] and crit[0, 0, 2] and crit[0, 1, 2]
    assert not kept[0, 0, 1] and kept[0, 0, 2] and kept[0, 1, 2]
    b = ConnectivityBuilder(RC, REPS)
    assert b.active(s).tolist() == [[False, True, True]]
    assert ConnectivityBuilder(RC, REPS, triangle_rule=False).active(s).tolist() == [
        [True, True, True]
    ]
    # equal sides (no strictly shortest edge): nothing is dropped
    eq = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [2.5, 5.0 * math.sqrt(3) / 2]]], dtype=D)
    assert ConnectivityBuilder(RC, REPS).active(state(eq)).all()


def test_builder_validation_errors():
    with pytest.raises(ValueError, match="eta"):
        CollisionBuilder(0.2, eta=0.0)
    with pytest.raises(ValueError, match="eta"):
        ConnectivityBuilder(6.0, 3.0, eta=1.5)
    with pytest.raises(ValueError, match="near_radius"):
        ConnectivityBuilder(6.0, 6.0)
    with pytest.raises(ValueError, match="edges"):
        ConnectivityBuilder(6.0, 3.0, edges="some")
    with pytest.raises(ValueError, match="sides"):
        VelocityLimit(1.0, sides=2)
    with pytest.raises(ValueError, match="uav_radius"):
        CollisionBuilder(-0.2)
    with pytest.raises(ValueError, match="high"):
        BoundaryBuilder((0.0, 0.0), (1.0, 1.0), margin=0.6)


def test_first_crossing_closed_form():
    a = torch.tensor([-1.0, 1.0, 0.0, 0.0, 1.0, 1.0, -2.0, 0.0], dtype=D)
    b = torch.tensor([0.0, -3.0, -1.0, 0.0, 1.0, -1.0, 4.0, -1.0], dtype=D)
    c = torch.tensor([1.0, 2.0, 1.0, math.inf, 1.0, 1.0, 0.0, -1.0], dtype=D)
    r = first_crossing(a, b, c)
    assert r.tolist() == pytest.approx([1.0, 1.0, 1.0, math.inf, math.inf, math.inf, 2.0, 0.0])
    # random quadratics: q >= 0 on [0, r) and q < 0 right after r
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(2000, generator=g, dtype=D), torch.randn(2000, generator=g, dtype=D)
    c = torch.rand(2000, generator=g, dtype=D)
    r = first_crossing(a, b, c)
    assert not torch.isnan(r).any()
    t = torch.linspace(0, 1, 101, dtype=D).unsqueeze(-1) * r.clamp(max=10.0)
    q = a * t**2 + b * t + c
    assert bool((q >= -1e-9).all())
    fin = torch.isfinite(r)
    after = r * (1 + 1e-6) + 1e-9
    assert bool(((a * after**2 + b * after + c)[fin] < 0).all())


# ----------------------------------------------------------------------------- a user builder
@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_user_builder_in_one_file(mode):
    sh = CBFShield(
        [NoFlyZone((5.0, 5.0), 1.0), VelocityLimit(VMAX), InputBound(UMAX)],
        dynamics=DYN,
        n_agents=2,
        mode=mode,
        backend="torch",
    )
    x = torch.tensor([[[3.0, 5.0], [7.5, 5.0]]], dtype=D).expand(16, 2, 2).clone()
    v = torch.zeros_like(x)
    u = torch.tensor([[2.0, 0.0], [-2.0, 0.0]], dtype=D).expand(16, 2, 2).clone()
    for _ in range(10):
        out = sh.filter(u, x, v)
        s = ShieldState(x, v, x.new_zeros(16, 0, 2), DYN)
        assert (NoFlyZone((5.0, 5.0), 1.0).margin(s, out.action) >= -1e-12).all()
        x, v = DYN.step(x, v, out.action)
    assert ((x - torch.tensor([5.0, 5.0], dtype=D)).norm(dim=-1) >= 1.0 - 1e-9).all()
    assert out.intervened.any()


# ----------------------------------------------------------------------------- properties
KINDS = ["random", "collide", "scatter", "obstacle", "huge", "near_stop"]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 5),
    k=st.integers(0, 3),
    vscale=st.sampled_from([0.0, 0.5, 1.0]),
    kind=st.sampled_from(KINDS),
    mode=st.sampled_from(["joint", "decentralized"]),
    boundary=st.booleans(),
)
def test_property_exactly_safe(seed, n, k, vscale, kind, mode, boundary):
    g = torch.Generator().manual_seed(seed)
    x, v, obs = safe_states(g, 48, n, k, vscale)
    if boundary:  # keep the states inside the area (at rest)
        x = (x + DT * v).clamp(1.0, 19.0)
        v = torch.zeros_like(v)
        s0 = ShieldState(x, v, obs, DYN)
        ok = (s0.pair_dist2 > (2 * RM) ** 2).all(-1) & graph_connected(s0.dist2 <= RC**2)
        x, v, obs = x[ok], v[ok], obs[ok]
        if x.shape[0] == 0:
            return
    sh = shield(mode, boundary=boundary, n=n)
    u = adversarial(g, x, v, obs, kind)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a safe state must never be reported unsafe
        out = sh.filter(u, x, v, obs)
    assert torch.isfinite(out.action).all()
    viol = exact_violation(list(sh.constraints), x, v, obs, out.action)
    assert viol.max().item() <= 1e-9, (kind, mode, viol.max().item())
    if mode == "joint":
        assert predicted_graph_connected(x, v, out.action).all()
    # judged independently of the builders: plain geometry of xi_{k+1} = x + 2 dt v + dt^2 u
    u = out.action
    xi1 = x + 2 * DT * v + DT * DT * u
    assert (ref.min_pair_distance(xi1) >= 2 * RM - 1e-9).all(), (kind, mode)
    assert (ref.min_obstacle_distance(xi1, obs) >= RO - 1e-9).all(), (kind, mode)
    assert (ref.norms(v + DT * u) <= VMAX + 1e-9).all() and (ref.norms(u) <= UMAX + 1e-9).all()
    if boundary:
        assert ((xi1 >= -1e-9) & (xi1 <= 20.0 + 1e-9)).all()
    if mode == "joint":
        assert ref.connected(xi1, RC).all(), (kind, mode)
    # the same through the diagnostics API
    worst, broken = sh.violations(out.action, x, v, obs)
    assert worst.max().item() <= 1e-9
    if mode == "joint":
        assert not broken.any()


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 4),
    kind=st.sampled_from(["random", "collide", "obstacle"]),
    mode=st.sampled_from(["joint", "decentralized"]),
)
def test_property_minimal_correction(seed, n, kind, mode):
    g = torch.Generator().manual_seed(seed)
    B = 24
    x, v, obs = safe_states(g, B, n, 2, 0.5)
    u = adversarial(g, x, v, obs, kind)
    sh = shield(mode, n=n)
    out = sh.filter(u, x, v, obs)
    prob = sh.build_qp(u, x, v, obs)
    x_ref, status = daqp_reference(prob)
    assert bool((status == 0).all())  # the QP is feasible at every safe state (Theorem 1)
    act = out.action.reshape(-1, 2 * n) if mode == "joint" else out.action.reshape(-1, 2)
    nom = prob.q.neg()
    passed = out.info["pass_through"].reshape(-1)
    certified = ~passed & (out.info["alpha"].reshape(-1) >= 1)
    assert certified.any()
    # (1) certified QP answers are the QP optimum
    err = (act - x_ref).norm(dim=-1)
    assert err[certified].max().item() <= 1e-6
    # (2) no QP-feasible point found by sampling is closer to the nominal than the answer
    dist = (act - nom).norm(dim=-1)
    S = 400
    for scale in (1e-3, 1e-1, 1.0):
        cand = act.unsqueeze(1) + scale * torch.randn(
            act.shape[0], S, act.shape[1], generator=g, dtype=D
        )
        cand = torch.cat(
            [
                cand,
                nom.unsqueeze(1)
                + scale * torch.randn(act.shape[0], S, act.shape[1], generator=g, dtype=D),
            ],
            1,
        )
        lhs = torch.einsum("qmn,qsn->qsm", prob.G, cand)
        feas = ((lhs <= prob.h.unsqueeze(1)) | ~prob.mask.unsqueeze(1)).all(-1)
        cd = (cand - nom.unsqueeze(1)).norm(dim=-1)
        closer = feas & (cd < dist.unsqueeze(-1) - 1e-9)
        assert not closer[certified].any()
    # (3) pass-through where the nominal satisfies everything
    assert torch.equal(act[passed], nom[passed].to(act.dtype))


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_pass_through_bit_exact(mode):
    g = torch.Generator().manual_seed(3)
    x, v, obs = safe_states(g, 64, 4, 2, 1.0)
    u = (-v / DT + 1e-4 * torch.randn(64, 4, 2, generator=g, dtype=D)).to(torch.float32)
    sh = shield(mode)
    out = sh.filter(u, x, v, obs)
    assert out.action.dtype == torch.float32
    assert torch.equal(out.action, u)  # bit-exact, every agent
    assert not out.intervened.any() and not out.fallback.any()
    assert bool((out.correction == 0).all())
    assert out.info["n_qp"] == 0


@pytest.mark.parametrize("backend", available_backends())
@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_full_speed_nominals_are_not_flagged(mode, backend):
    """A nominal that commands exactly v_max (the assignment rules) puts the QP's answer on
    a vertex of the speed polygon; a backend's feasibility tolerance must not carry it
    across the exact speed disc, or the certificate pulls it back by rounding and flags a
    fallback that is none. The polygons' margin (`POLYGON_SHRINK`) keeps it inside."""
    g = torch.Generator().manual_seed(11)
    x, v, obs = safe_states(g, 512, 4, 0, 0.9)
    th = 2 * math.pi * torch.rand(512, 4, 1, generator=g, dtype=D)
    v_des = VMAX * torch.cat([th.cos(), th.sin()], -1)
    u = (v_des - v) / DT
    u = u * (UMAX / u.norm(dim=-1, keepdim=True)).clamp(max=1.0)
    out = shield(mode, backend=backend).filter(u, x, v, obs)
    alpha = out.info["alpha"]
    rounding = alpha > 1 - 1e-6
    flagged = out.fallback.squeeze(-1) if mode == "joint" else out.info["fallback_agent"]
    assert not (flagged & rounding).any(), f"{int((flagged & rounding).sum())} rounding pull-backs flagged"
    assert exact_violation(list(paper_builders()), x, v, obs, out.action).max() <= 1e-9


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_nonfinite_nominal(mode):
    g = torch.Generator().manual_seed(4)
    x, v, obs = safe_states(g, 8, 3, 1, 1.0)
    u = torch.zeros(8, 3, 2, dtype=D)
    u[0, 1] = math.nan
    u[1, :, 0] = math.inf
    u[2] = -math.inf
    sh = shield(mode, n=3)
    out = sh.filter(u, x, v, obs)
    assert torch.isfinite(out.action).all() and torch.isfinite(out.correction).all()
    assert out.fallback[:3].all() and out.intervened[0, 1] and out.intervened[1].all()
    stop = -v / DT
    assert torch.allclose(out.action[2], stop[2], atol=1e-9)  # every agent non-finite: stop
    assert torch.allclose(out.action[0, 1], stop[0, 1], atol=1e-6)
    assert exact_violation(list(sh.constraints), x, v, obs, out.action).max() <= 1e-9


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_unsafe_state_flags_stops_and_warns_once(mode):
    x = torch.tensor(
        [[[5.0, 5.0], [5.3, 5.0], [8.0, 5.0]], [[5.0, 5.0], [7.0, 5.0], [9.0, 5.0]]], dtype=D
    )
    v = torch.zeros_like(x)
    v[0, 0] = torch.tensor([0.5, 0.0], dtype=D)
    x[0] -= DT * v[0]
    u = torch.ones(2, 3, 2, dtype=D)
    sh = shield(mode, n=3)
    with pytest.warns(RuntimeWarning, match="already violate"):
        out = sh.filter(u, x, v)
    assert out.fallback[0].item() and not out.fallback[1].item()
    stop = (-v / DT)[0]
    if mode == "joint":
        assert torch.equal(out.action[0], stop)
    else:  # the colliding pair stops, agent 2 is free
        assert torch.equal(out.action[0, :2], stop[:2])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sh.filter(u, x, v)  # warned once per shield
    # non-finite state: never NaN out
    x2 = x.clone()
    x2[1, 0, 0] = math.nan
    out2 = sh.filter(u, x2, v)
    assert torch.isfinite(out2.action).all() and out2.fallback[1].item()


class BadBackend:
    """A backend that returns garbage: random points, NaN, wrong statuses, or raises."""

    name = "bad"

    def __init__(self, how: str):
        self.how = how
        self.g = torch.Generator().manual_seed(0)

    def solve(self, problem):
        B, n = problem.batch_size, problem.n_vars
        if self.how == "raise":
            raise RuntimeError("solver exploded")
        x = torch.randn(B, n, generator=self.g, dtype=problem.dtype) * 5
        if self.how == "nan":
            x[::2] = math.nan
        status = torch.randint(0, 4, (B,), generator=self.g)
        if self.how == "lying":
            status = torch.zeros(B, dtype=torch.long)
        return QPSolution(x=x, status=status)


@pytest.mark.parametrize("how", ["lying", "nan", "random", "raise"])
@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_certificate_whatever_the_backend(how, mode):
    g = torch.Generator().manual_seed(5)
    x, v, obs = safe_states(g, 64, 4, 2, 1.0)
    u = adversarial(g, x, v, obs, "random")
    sh = shield(mode, backend=BadBackend(how))
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        out = sh.filter(u, x, v, obs)
    assert torch.isfinite(out.action).all()
    assert exact_violation(list(sh.constraints), x, v, obs, out.action).max() <= 1e-9
    if mode == "joint":
        assert predicted_graph_connected(x, v, out.action).all()
    assert out.fallback.any()
    assert int(QPStatus.SOLVED) == 0


def test_certifier_pulls_back_linearisation_error():
    # Two agents at 5.9 m moving apart: the QP's tangent row (the paper's linearisation)
    # of the concave connectivity barrier lets a tangential push through; the
    # certificate pulls back.
    x = torch.tensor([[[0.0, 0.0], [5.5, 0.0]]], dtype=D)
    v = torch.tensor([[[-0.3, 0.0], [0.3, 0.0]]], dtype=D)
    u = torch.tensor([[[0.0, 2.0], [0.0, -2.0]]], dtype=D)
    tangent = ConnectivityBuilder(RC, REPS, eta=1.0, linearization="tangent")
    sh = CBFShield([tangent], dynamics=DYN, n_agents=2, backend="torch")
    s = ShieldState(x, v, x.new_zeros(1, 0, 2), DYN)
    lin = tangent.linearize(s)
    assert tangent.margin(s, u).item() < 0  # nominal violates
    assert (
        lin.h - (lin.g[..., 0, :] * (u[:, 0] - u[:, 1]).unsqueeze(1)).sum(-1) < 0
    ).all()  # row violated
    out = sh.filter(u, x, v)
    assert out.fallback.item() and 0 < out.info["alpha"].item() < 1
    assert exact_violation(list(sh.constraints), x, v, x.new_zeros(1, 0, 2), out.action).item() == 0


def test_joint_checks_the_graph_itself():
    # With R_eps close to R_c almost no edge is critical, so the paper's proxy maintains
    # nothing (Lemma 2's speed bound fails); joint mode still keeps the graph connected.
    x = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]]], dtype=D)
    v = torch.zeros_like(x)
    u = torch.tensor([[[-2.0, 0.0], [0.0, 2.0], [2.0, 0.0]]], dtype=D)
    broke = {}
    for check in (False, True):
        with pytest.warns(UserWarning, match="Lemma 2"):
            sh = CBFShield(
                [
                    ConnectivityBuilder(RC, 5.9, check_graph=check),
                    VelocityLimit(VMAX),
                    InputBound(UMAX),
                ],
                dynamics=DYN,
                n_agents=3,
                backend="torch",
            )
        xx, vv = x.clone(), v.clone()
        broke[check] = False
        for _ in range(10):
            out = sh.filter(u, xx, vv)
            broke[check] |= not bool(predicted_graph_connected(xx, vv, out.action).all())
            xx, vv = DYN.step(xx, vv, out.action)
    assert broke[False] and not broke[True]


def test_joint_requirement_bottleneck_is_exact():
    b = ConnectivityBuilder(RC, REPS, edges="all")
    # a path 0-1-2 where pushing 2 outward breaks the (1, 2) edge at a known alpha
    x = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]]], dtype=D)
    s = ShieldState(x, torch.zeros_like(x), x.new_zeros(1, 0, 2), DYN)
    d = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [8.0, 0.0]]], dtype=D)  # xi_2 moves by 2 alpha
    alpha = b.joint_requirement(s, d, torch.ones(1, dtype=D))
    assert alpha.item() == pytest.approx(0.5, rel=1e-6) and alpha.item() < 0.5


def test_shield_construction_errors():
    with pytest.raises(ValueError, match="mode"):
        shield("central")
    with pytest.raises(TypeError, match="constraints\\[0\\]"):
        CBFShield([object()], dynamics=DYN, n_agents=2)
    with pytest.raises(ValueError, match="n_agents"):
        CBFShield([], dynamics=DYN, n_agents=0)
    with pytest.raises(ValueError, match="intervention_penalty"):
        shield(intervention_penalty=-1.0)
    with pytest.raises(TypeError, match="solve"):
        shield(backend=object())
    with pytest.raises(ValueError, match="dtype=torch.float32.*float64"):
        CBFShield([], dynamics=DYN, n_agents=2, dtype=torch.float32)

    class Concave(ConstraintBuilder):
        name = "concave_pair"
        coupling = "pair"

    with pytest.raises(ValueError, match="local_margin"):
        CBFShield([Concave()], dynamics=DYN, n_agents=2, mode="decentralized")
    sh = shield(n=4)
    with pytest.raises(ValueError, match="n_agents=4"):
        sh.filter(torch.zeros(2, 3, 2), torch.zeros(2, 3, 2), torch.zeros(2, 3, 2))


def test_any_leading_batch_dims_and_dtype():
    g = torch.Generator().manual_seed(7)
    x, v, obs = safe_states(g, 12, 3, 1, 1.0)
    u = adversarial(g, x, v, obs, "collide")
    sh = shield(n=3)
    flat = sh.filter(u, x, v, obs)
    nested = sh.filter(
        u.reshape(3, 4, 3, 2), x.reshape(3, 4, 3, 2), v.reshape(3, 4, 3, 2), obs.reshape(3, 4, 1, 2)
    )
    assert nested.action.shape == (3, 4, 3, 2) and nested.fallback.shape == (3, 4, 1)
    assert torch.equal(nested.action.reshape(12, 3, 2), flat.action)
    f32 = sh.filter(u.float(), x.float(), v.float(), obs.float())
    assert f32.action.dtype == torch.float32 and f32.correction.dtype == torch.float32
    single = sh.filter(u[0], x[0], v[0], obs[0])
    assert single.action.shape == (3, 2) and single.fallback.shape == (1,)


def test_certify_helpers_directly():
    g = torch.Generator().manual_seed(8)
    x, v, obs = safe_states(g, 32, 3, 1, 1.0)
    builders = paper_builders()
    s = ShieldState(x, v, obs, DYN)
    cand = torch.randn(32, 3, 2, generator=g, dtype=D) * 4
    res = cert.certify_joint(builders, s, cand)
    assert exact_violation(builders, x, v, obs, res.action).max() <= 1e-9
    assert ((res.alpha >= 0) & (res.alpha <= 1)).all()
    assert torch.equal(res.action[res.alpha >= 1], cand[res.alpha >= 1])
    loc = cert.certify_local(builders, s, cand)
    assert exact_violation(builders, x, v, obs, loc.action).max() <= 1e-9

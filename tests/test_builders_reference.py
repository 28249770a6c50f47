"""Every builder's exact condition against a formula written out here, with parameters
that are not 1 or symmetric (a unit speed limit hides `v_max**3`, a square area hides a
swapped coordinate), and the quadratic a builder hands the certificate against its own
margin along the segment from the stop action.

The conditions (the paper's eq. 17-21, on $\\xi = x + \\Delta t\\, v$ and
$\\xi' = x + 2\\Delta t\\, v + \\Delta t^2 u$): a barrier $h$ must satisfy
$h(\\xi') - (1 - \\eta)\\, h(\\xi) \\ge 0$; the speed and input bounds are
$v_{max}^2 - \\|v + \\Delta t\\, u\\|^2 \\ge 0$ and $u_{max}^2 - \\|u\\|^2 \\ge 0$.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from safe_coverage.shield import (
    BoundaryBuilder,
    CBFShield,
    CollisionBuilder,
    ConnectivityBuilder,
    ConstraintBuilder,
    DoubleIntegrator,
    InputBound,
    ObstacleBuilder,
    ShieldState,
    VelocityLimit,
)

D = torch.float64
DT, VMAX, UMAX, ETA = 0.4, 1.5, 4.0, 0.3
RM, RO, RS, RC, REPS = 0.3, 0.7, 2.5, 6.0, 3.0
LOW, HIGH, WALL = (1.1, 2.3), (15.7, 9.1), 0.45  # not exact in float32 either
DYN = DoubleIntegrator(DT, VMAX, UMAX)


def _case(seed: int, B: int = 64, N: int = 3, K: int = 2):
    g = torch.Generator().manual_seed(seed)
    x = torch.stack([3 + 10 * torch.rand(B, N, generator=g, dtype=D),
                     3 + 5 * torch.rand(B, N, generator=g, dtype=D)], -1)
    v = (torch.rand(B, N, 2, generator=g, dtype=D) * 2 - 1) * VMAX / math.sqrt(2)
    obs = x[:, :1] + (torch.rand(B, K, 2, generator=g, dtype=D) * 2 - 1) * 3.0
    obs[::5, -1] = math.nan  # an absent obstacle
    u = (torch.rand(B, N, 2, generator=g, dtype=D) * 2 - 1) * 1.3 * UMAX
    return x, v, obs, u


def _np(t):
    return t.detach().numpy().astype(np.float64)


def _reference(kind, x, v, obs, u):
    """``[B]`` the smallest exact margin, from the formulas of the module docstring."""
    x, v, obs, u = map(_np, (x, v, obs, u))
    xi, xi1 = x + DT * v, x + 2 * DT * v + DT * DT * u
    B, N = x.shape[:2]
    out = np.full(B, np.inf)
    if kind == "velocity":
        return VMAX**2 - ((v + DT * u) ** 2).sum(-1).max(-1)
    if kind == "input":
        return UMAX**2 - (u**2).sum(-1).max(-1)
    if kind == "collision":
        for i in range(N):
            for j in range(i + 1, N):
                h0 = ((xi[:, i] - xi[:, j]) ** 2).sum(-1) - (2 * RM) ** 2
                h1 = ((xi1[:, i] - xi1[:, j]) ** 2).sum(-1) - (2 * RM) ** 2
                out = np.minimum(out, h1 - (1 - ETA) * h0)
    if kind == "obstacle":
        for i in range(N):
            for k in range(obs.shape[1]):
                d0 = ((xi[:, i] - obs[:, k]) ** 2).sum(-1)
                m = (((xi1[:, i] - obs[:, k]) ** 2).sum(-1) - RO**2) - (1 - ETA) * (d0 - RO**2)
                near = np.isfinite(d0) & (d0 <= RS**2)
                out = np.where(near, np.minimum(out, np.where(near, m, np.inf)), out)
    if kind == "boundary":
        for c, (lo, hi) in enumerate(zip(LOW, HIGH)):
            for h0, h1 in ((hi - WALL - xi[..., c], hi - WALL - xi1[..., c]),
                           (xi[..., c] - lo - WALL, xi1[..., c] - lo - WALL)):
                out = np.minimum(out, (h1 - (1 - ETA) * h0).min(-1))
    return out


BUILDERS = {
    "velocity": lambda: VelocityLimit(VMAX),
    "input": lambda: InputBound(UMAX),
    "collision": lambda: CollisionBuilder(RM, eta=ETA),
    "obstacle": lambda: ObstacleBuilder(RO, sensing_radius=RS, eta=ETA),
    "boundary": lambda: BoundaryBuilder(LOW, HIGH, margin=WALL, eta=ETA),
}


@pytest.mark.parametrize("kind", list(BUILDERS))
def test_margin_matches_the_written_out_condition(kind):
    x, v, obs, u = _case(1)
    builder = BUILDERS[kind]()
    m = builder.margin(ShieldState(x, v, obs, DYN), u).reshape(x.shape[0], -1)
    got = m.amin(-1).numpy() if m.shape[-1] else np.full(x.shape[0], np.inf)
    want = _reference(kind, x, v, obs, u)
    assert np.isfinite(want).mean() > 0.5
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-10)
    assert (want < 0).any() and (want > 0).any()  # the cases cover both sides


@pytest.mark.parametrize("kind", [*BUILDERS, "connectivity"])
def test_quadratic_is_the_margin_along_the_segment(kind):
    """``a alpha^2 + b alpha + c`` equals ``margin(u_stop + alpha d)``: what the certificate
    line-searches is the exact condition itself."""
    x, v, obs, u = _case(2)
    builder = (ConnectivityBuilder(RC, REPS, eta=ETA) if kind == "connectivity"
               else BUILDERS[kind]())
    state = ShieldState(x, v, obs, DYN)
    d = u - state.u_stop
    a, b, c = builder.quadratic(state, d)
    for alpha in (0.0, 0.37, 1.0):
        m = builder.margin(ShieldState(x, v, obs, DYN), state.u_stop + alpha * d)
        q = (a * alpha + b) * alpha + c
        fin = torch.isfinite(m)
        assert fin.any()
        torch.testing.assert_close(q[fin], m[fin], rtol=1e-10, atol=1e-10)


def test_connectivity_margin_on_one_critical_edge():
    """Two UAVs between R_eps and R_c apart: one critical edge, margin
    ``(R_c^2 - ||xi'_01||^2) - (1 - eta)(R_c^2 - ||xi_01||^2)``."""
    g = torch.Generator().manual_seed(3)
    B = 32
    gap = REPS + 0.2 + (RC - REPS - 0.4) * torch.rand(B, generator=g, dtype=D)
    x = torch.zeros(B, 2, 2, dtype=D)
    x[:, 1, 0] = gap
    x[:, :, 1] = 4.0
    v = torch.zeros_like(x)
    u = (torch.rand(B, 2, 2, generator=g, dtype=D) * 2 - 1) * UMAX
    builder = ConnectivityBuilder(RC, REPS, eta=ETA)
    m = builder.margin(ShieldState(x, v, x.new_zeros(B, 0, 2), DYN), u).reshape(B, -1)
    xi1 = x + DT * DT * u
    want = (RC**2 - ((xi1[:, 0] - xi1[:, 1]) ** 2).sum(-1)) - (1 - ETA) * (RC**2 - gap**2)
    torch.testing.assert_close(m[torch.isfinite(m)].reshape(B), want)


class OnlyMargin(ConstraintBuilder):
    """A user builder that defines only the exact condition (a disc to keep out of, not
    centred on an axis); everything else comes from the base class."""

    name = "keep_out"
    coupling = "agent"
    convex = True

    def __init__(self, centre=(6.0, 5.5), radius=1.25, eta=ETA):
        super().__init__(eta=eta)
        self.centre, self.radius = torch.tensor(centre, dtype=D), radius

    def barrier(self, state):
        return ((state.xi - self.centre) ** 2).sum(-1) - self.radius**2

    def margin(self, state, u):
        h1 = ((state.predict(u) - self.centre) ** 2).sum(-1) - self.radius**2
        return (h1 - (1 - self.eta) * self.barrier(state)).unsqueeze(-1)

    def stop_rows(self, state):
        from safe_coverage.shield import Rows

        e = state.xi - self.centre
        g = (-2.0 * state.dt2) * e
        h = self.eta * self.barrier(state)
        return Rows(g=g.unsqueeze(-2), h=h.unsqueeze(-1),
                    mask=torch.ones_like(h, dtype=torch.bool).unsqueeze(-1), coupling="agent")


def test_base_quadratic_of_a_margin_only_builder():
    """The base class's quadratic (margins at 0, 1/2, 1) reproduces a quadratic margin at
    every alpha, and the shield built on it keeps the disc exactly."""
    x, v, _, u = _case(4)
    builder = OnlyMargin()
    state = ShieldState(x, v, x.new_zeros(x.shape[0], 0, 2), DYN)
    d = u - state.u_stop
    a, b, c = builder.quadratic(state, d)
    for alpha in (0.0, 0.21, 0.5, 0.8, 1.0):
        m = builder.margin(state, state.u_stop + alpha * d)
        torch.testing.assert_close((a * alpha + b) * alpha + c, m.reshape(a.shape))
    safe = builder.barrier(state) > 0
    sh = CBFShield([builder, VelocityLimit(VMAX), InputBound(UMAX)], dynamics=DYN,
                   n_agents=x.shape[1], mode="joint")
    out = sh.filter(u[safe.all(-1)], x[safe.all(-1)], v[safe.all(-1)])
    xi1 = x[safe.all(-1)] + 2 * DT * v[safe.all(-1)] + DT * DT * out.action
    assert (((xi1 - builder.centre) ** 2).sum(-1) >= builder.radius**2 - 1e-9).all()


def test_boundary_keeps_an_asymmetric_box():
    """A box that is not a square and not at the origin, with a wall margin: the shield
    keeps xi' inside ``[low + margin, high - margin]`` in each coordinate separately."""
    x, v, _, u = _case(5, B=128)
    xi = x + DT * v
    inside = ((xi > torch.tensor(LOW, dtype=D) + WALL)
              & (xi < torch.tensor(HIGH, dtype=D) - WALL)).all(-1).all(-1)
    x, v, u = x[inside], v[inside], 3 * u[inside]
    u = u * (UMAX / u.norm(dim=-1, keepdim=True).clamp_min(UMAX))
    builders = [BoundaryBuilder(LOW, HIGH, margin=WALL, eta=ETA), VelocityLimit(VMAX),
                InputBound(UMAX)]
    for mode in ("joint", "decentralized"):
        out = CBFShield(builders, dynamics=DYN, n_agents=x.shape[1], mode=mode).filter(u, x, v)
        xi1 = x + 2 * DT * v + DT * DT * out.action
        for c in (0, 1):
            assert (xi1[..., c] >= LOW[c] + WALL - 1e-9).all(), (mode, c)
            assert (xi1[..., c] <= HIGH[c] - WALL + 1e-9).all(), (mode, c)
        # the QP answer is used, not the stop action: a wall only ever slows a UAV down
        assert out.intervened.any() and not out.fallback.all()


@pytest.mark.parametrize("kind", list(BUILDERS))
def test_qp_rows_are_inside_the_exact_condition(kind):
    """The QP rows ``g . u <= h`` (``g . (u_i - u_j)`` for pair rows) of every builder imply
    its exact condition (they are linear, or an inner linearisation of a convex set), cut
    some of the random actions, and for the linear boundary barrier are that condition."""
    x, v, obs, u = _case(6, B=256)
    builder = BUILDERS[kind]()
    state = ShieldState(x, v, obs, DYN)
    rows = builder.linearize(ShieldState(x, v, obs, DYN))
    du = u if rows.coupling == "agent" else state.pairwise(u)
    lhs = (rows.g * du.unsqueeze(-2)).sum(-1)
    holds = (lhs <= rows.h + 1e-12) | ~rows.mask  # [B, N or P, C]
    m = builder.margin(state, u)  # [B, N or P, C'] (C' = 1: one exact condition per slot)
    inside = holds.all(-1)
    assert (m[inside] >= -1e-9).all()
    assert (~inside).any() and inside.any()
    if kind == "boundary":  # linear: the rows are the condition, row by row
        sure = m.abs() > 1e-9
        assert torch.equal(holds[sure], (m >= 0)[sure])


class Wall(ConstraintBuilder):
    """A user builder given only by its exact QP rows (``linearize``): keep coordinate
    ``axis`` of xi below ``limit``; ``h(xi) = limit - xi_axis`` is linear, so the rows are
    the condition ``dt^2 u_axis <= eta h(xi) - dt v_axis``."""

    coupling = "agent"
    convex = True

    def __init__(self, axis: int, limit: float, eta=ETA):
        super().__init__(eta=eta)
        self.axis, self.limit, self.name = axis, limit, f"wall{axis}"

    def barrier(self, state):
        return self.limit - state.xi[..., self.axis]

    def margin(self, state, u):
        h1 = self.limit - state.predict(u)[..., self.axis]
        return (h1 - (1 - self.eta) * self.barrier(state)).unsqueeze(-1)

    def linearize(self, state):
        from safe_coverage.shield import Rows

        g = torch.zeros(*state.xi.shape[:-1], 1, 2, dtype=state.dtype)
        g[..., 0, self.axis] = state.dt2
        h = self.eta * self.barrier(state) - state.dt * state.velocity[..., self.axis]
        return Rows(g=g, h=h.unsqueeze(-1), mask=torch.ones_like(h, dtype=torch.bool).unsqueeze(-1),
                    coupling="agent")


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_two_row_only_user_builders_give_the_exact_projection(mode):
    """Two walls known only by their rows: the shield's answer is the projection of the
    nominal onto both half-planes, coordinate by coordinate (each builder's rows are its
    own, none is taken for another's)."""
    x, v, _, _ = _case(7, B=32)
    x = x.clamp(max=torch.tensor([HIGH[0] - 2.0, HIGH[1] - 2.0], dtype=D))
    walls = [Wall(0, HIGH[0]), Wall(1, HIGH[1])]
    u = torch.full_like(x, 40.0)  # far beyond both walls
    out = CBFShield(walls, dynamics=DYN, n_agents=x.shape[1], mode=mode).filter(u, x, v)
    xi = x + DT * v
    limit = torch.tensor(HIGH, dtype=D)
    want = torch.minimum(u, (ETA * (limit - xi) - DT * v) / DT**2)
    torch.testing.assert_close(out.action, want, rtol=0, atol=1e-6)
    assert not out.fallback.any()


def test_builder_errors_name_the_field():
    with pytest.raises(ValueError, match=r"BoundaryBuilder\.low/high must be pairs"):
        BoundaryBuilder((0.0,), (1.0, 1.0))
    with pytest.raises(ValueError, match=r"BoundaryBuilder\.margin"):
        BoundaryBuilder((0.0, 0.0), (5.0, 5.0), margin=-1.0)
    with pytest.raises(ValueError, match=r"than 2 \* margin = 1\.2 in both"):
        BoundaryBuilder((0.0, 0.0), (5.0, 1.0), margin=0.6)

    class NoRows(ConstraintBuilder):
        name, coupling, convex = "no_rows", "agent", True

    x, v, obs, _ = _case(9, B=2)
    with pytest.raises(NotImplementedError, match="NoRows must implement linearize"):
        NoRows().linearize(ShieldState(x, v, obs, DYN))


def test_collision_local_shares_imply_the_pair_condition():
    """Decentralized mode: where every UAV keeps its own share of every pair row
    (`local_margin >= 0`), the joint pair condition holds."""
    x, v, obs, u = _case(8, B=512)
    builder = CollisionBuilder(RM, eta=ETA)
    state = ShieldState(x, v, obs, DYN)
    u = state.u_stop + 0.1 * (u - state.u_stop)
    local = builder.local_margin(state, u)
    ok = (local >= 0).flatten(1).all(-1)
    assert ok.any() and (~ok).any()
    assert (builder.margin(state, u)[ok] >= -1e-9).all()

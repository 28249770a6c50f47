"""The shield's guarantee wherever the config accepts a setting: the start state, huge
finite nominals and low-precision actions (judged by `tests/_geometry.py`'s plain numpy
geometry and by the shield's exact joint check)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _geometry import as_np, connected, min_obstacle_distance, min_pair_distance
from torchrl.envs import TransformedEnv

from safe_coverage.envs import CoverageEnv
from safe_coverage.envs.config import MIN_SPAWN_MARGIN, ConfigError, make_config
from safe_coverage.shield import CBFShield


# --- the start state -------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides",
    [dict(spawn_margin=0.0, spawn_size=1.2, n_agents=12), dict(spawn_margin=0.0, spawn_size=3.0),
     dict(spawn_margin=MIN_SPAWN_MARGIN / 2)],
)
def test_spawn_inside_the_shields_margins_is_refused(overrides):
    with pytest.raises(ConfigError, match="spawn_margin"):
        make_config("a", **overrides)


def test_spawn_diagonal_leaves_the_margin_below_comm_radius():
    # spawn_size * sqrt(2) = 5.9997 < R_c = 6, but inside the connectivity margin
    with pytest.raises(ConfigError, match="spawn_size"):
        make_config("a", spawn_size=5.9997 / math.sqrt(2))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_tightest_accepted_spawn_clears_the_shield_after_rounding(dtype):
    # 12 UAVs at the smallest margin in the smallest square that holds them: rejection
    # sampling mostly fails and the grid places them at exactly the spacing
    spacing = 0.4 + MIN_SPAWN_MARGIN
    size = 3 * spacing
    base = CoverageEnv(scenario="a", num_envs=64, n_agents=12, spawn_margin=MIN_SPAWN_MARGIN,
                       spawn_size=size, dtype=dtype, seed=3)
    td = base.reset()
    x = td["agents", "position"]
    cfg = base.config
    assert x.dtype == dtype
    # the shield's collision barrier sits at 2 R_m + 1e-3 (its default safety margin)
    assert min_pair_distance(x).min() >= 2 * cfg.uav_radius + 1e-3 + 1e-6
    for mode in ("joint", "decentralized"):
        sh = CBFShield.for_env(base, mode=mode)
        u = (torch.rand(64, 12, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1) * 2
        out = sh.filter(u.to(dtype), x, td["agents", "velocity"], td["obstacle_position"])
        assert not bool(out.fallback.any()), mode  # no frozen team at the start
        assert bool((out.action.abs().sum((-1, -2)) > 0).all())


# --- huge finite nominals ----------------------------------------------------------------
def _reset_state(num_envs: int = 64, seed: int = 0):
    base = CoverageEnv(scenario="a", num_envs=num_envs, dtype=torch.float64, seed=seed)
    td = base.reset()
    # give the team a speed so the stop action is not zero
    v = (torch.rand(num_envs, base.config.n_agents, 2, generator=torch.Generator().manual_seed(seed),
                    dtype=torch.float64) * 2 - 1) * 0.5
    return base, td["agents", "position"], v, td["obstacle_position"]


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
@pytest.mark.parametrize("scale", [1e9, 1e30, 1e300])
def test_huge_finite_nominals_do_not_freeze_the_team(mode, scale):
    base, x, v, obs = _reset_state()
    cfg = base.config
    g = torch.Generator().manual_seed(1)
    u = torch.randn(x.shape, generator=g, dtype=torch.float64) * scale
    sh = CBFShield.for_env(base, mode=mode)
    out = sh.filter(u, x, v, obs)
    assert bool(torch.isfinite(out.action).all())
    assert bool(torch.isfinite(out.correction).all())
    assert out.fallback.double().mean().item() <= 0.02
    worst, broken = sh.violations(out.action, x, v, obs)
    assert worst.max().item() <= 1e-9 and not bool(broken.any())
    # the team moves: the executed action points along the nominal (it is clipped, not stopped)
    moved = (out.action - (-v / cfg.dt)).norm(dim=-1)
    assert (moved > 1e-3).double().mean().item() >= 0.9


def test_nominal_inside_the_scale_disc_is_projected_unchanged():
    base, x, v, obs = _reset_state(16)
    sh = CBFShield.for_env(base, mode="joint")
    g = torch.Generator().manual_seed(2)
    u = torch.randn(x.shape, generator=g, dtype=torch.float64) * 3 * base.config.u_max
    prob = sh.build_qp(u, x, v, obs)
    assert torch.equal(prob.q.neg().reshape(u.shape), u)


# --- low-precision actions ------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["joint", "decentralized"])
@pytest.mark.parametrize("low", [torch.float16, torch.bfloat16])
def test_low_precision_action_satisfies_the_certificate_as_delivered(mode, low):
    base = CoverageEnv(scenario="a", num_envs=128, dtype=torch.float32, seed=4)
    cfg = base.config
    td = base.reset()
    x = td["agents", "position"]
    g = torch.Generator().manual_seed(5)
    # the whole team drifts (a safe state); the nominals push the speed and input bounds
    v = torch.randn(x.shape[0], 1, 2, generator=g)
    v = (0.35 * v / v.norm(dim=-1, keepdim=True)).expand_as(x)
    u = (torch.randn(x.shape, generator=g) * 3 * cfg.u_max).to(low)
    sh = CBFShield.for_env(base, mode=mode)
    out = sh.filter(u, x, v, td["obstacle_position"])
    a = out.action
    assert a.dtype == torch.float32
    vn = as_np(v) + cfg.dt * as_np(a)
    assert np.linalg.norm(vn, axis=-1).max() <= cfg.v_max * (1 + 1e-6)
    un = np.linalg.norm(as_np(a), axis=-1)
    ustop = np.linalg.norm(as_np(v) / cfg.dt, axis=-1)
    assert (un <= np.maximum(cfg.u_max, ustop) * (1 + 1e-6)).all()
    worst, broken = sh.violations(a, x, v, td["obstacle_position"])
    assert worst.max().item() <= 1e-5 and not bool(broken.any())


# --- far from the origin ----------------------------------------------------------------------
def _disperse(cfg):
    def policy(td):
        x, v = td["agents", "position"], td["agents", "velocity"]
        xi = x + cfg.dt * v
        out = xi - xi.mean(-2, keepdim=True)
        td["agents", "action"] = 2.5 * cfg.u_max * out / out.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        return td
    return policy


def _converge(cfg):
    def policy(td):
        x, v = td["agents", "position"], td["agents", "velocity"]
        xi = x + cfg.dt * v
        d = xi.unsqueeze(2) - xi.unsqueeze(1)
        d2 = d.square().sum(-1) + torch.eye(cfg.n_agents, dtype=x.dtype) * 1e12
        j = d2.argmin(-1)
        to = torch.gather(xi, 1, j.unsqueeze(-1).expand_as(xi)) - xi
        td["agents", "action"] = 2.5 * cfg.u_max * to / to.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        return td
    return policy


@pytest.mark.parametrize("area", [1e3, 1e4, 1e5])
def test_float32_env_far_from_the_origin_is_refused(area):
    with pytest.raises(ConfigError, match="area_size"):
        CoverageEnv(scenario="a", area_size=area, dtype=torch.float32)


@pytest.mark.parametrize("area", [1e3, 1e4, 1e5])
@pytest.mark.parametrize(("mode", "edges", "policy"), [
    ("decentralized", "mst", _disperse), ("joint", "mst", _disperse),
    ("decentralized", "critical", _converge),
])
def test_float64_env_far_from_the_origin_keeps_the_guarantee(area, mode, edges, policy):
    base = CoverageEnv(scenario="a", num_envs=8, area_size=area, dtype=torch.float64, seed=7,
                       max_steps=10**6)
    cfg = base.config
    env = TransformedEnv(base, CBFShield.for_env(base, mode=mode, connectivity_edges=edges))
    td = env.rollout(60, policy(cfg), break_when_any_done=False)
    x = td["next", "agents", "position"]
    assert min_pair_distance(x).min() >= 2 * cfg.uav_radius
    assert min_obstacle_distance(x, td["next", "obstacle_position"]).min() >= cfg.obstacle_safe_distance
    assert connected(x, cfg.comm_radius).all()
    speed = np.linalg.norm(as_np(td["next", "agents", "velocity"]), axis=-1)
    assert speed.max() <= cfg.v_max * (1 + 1e-9)


# --- no backend stalls the step ---------------------------------------------------------------
@pytest.mark.parametrize("name", ["proxqp", "proxqp-batch"])
def test_proxqp_gives_up_on_a_degenerate_qp_within_its_iteration_budget(name):
    pytest.importorskip("proxsuite")
    from safe_coverage.shield.backends import get_backend
    from safe_coverage.shield.qp import QPProblem, QPStatus

    # two pairs of nearly parallel rows pinning x_0 = 1: ProxQP never meets eps_abs = 1e-9
    # and runs to max_iter (10 000 iterations took ~1 s per QP on a loaded core)
    B = 16
    G = torch.tensor([[1.0, 0], [-1.0, 0], [1.0, 1e-9], [-1.0, -1e-9]], dtype=torch.float64)
    h = torch.tensor([1.0, -1.0, 1.0, -1.0], dtype=torch.float64)
    u = torch.tensor([50.0, -30.0], dtype=torch.float64)
    prob = QPProblem.projection(u.expand(B, 2), G.expand(B, 4, 2), h.expand(B, 4))
    backend = get_backend(name, num_threads=1) if name == "proxqp-batch" else get_backend(name)
    # the budget is an iteration cap (a wall-clock assertion would be the load's, not the code's)
    assert backend.settings["max_iter"] <= 1_000
    sol = backend.solve(prob)
    assert bool((sol.status != int(QPStatus.SOLVED)).all())  # reported: the certificate acts

"""Robust margins for a bounded model error (`CBFShield(disturbance=Disturbance(...))`) and
the perturbed env that measures them (`PerturbedCoverageEnv`), judged on the env's true
state by `tests/_geometry.py`'s plain numpy referee."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from _geometry import as_np, connected, min_obstacle_distance, min_pair_distance, norms
from test_guarantees import _converge, _disperse
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from safe_coverage.envs import CoverageEnv
from safe_coverage.envs.config import ConfigError
from safe_coverage.envs.perturbed import PerturbedCoverageEnv
from safe_coverage.shield import (
    CBFShield,
    CollisionBuilder,
    ConstraintBuilder,
    Disturbance,
    DoubleIntegrator,
    VelocityLimit,
)


def _toward_obstacle(cfg):
    def policy(td):
        x, o = td["agents", "position"], td["obstacle_position"]
        e = o.unsqueeze(-3) - x.unsqueeze(-2)  # [B, N, K, 2]
        k = e.norm(dim=-1).argmin(-1)
        to = torch.gather(e, -2, k[..., None, None].expand(*k.shape, 1, 2)).squeeze(-2)
        td["agents", "action"] = 2.5 * cfg.u_max * to / to.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        return td
    return policy


def _violations(td, cfg) -> dict[str, int]:
    """Env-steps with a collision, an obstacle hit or a disconnected team (true state)."""
    x = td["next", "agents", "position"]
    return dict(
        collision=int((min_pair_distance(x) < 2 * cfg.uav_radius).sum()),
        obstacle=int((min_obstacle_distance(x, td["next", "obstacle_position"])
                      < cfg.obstacle_safe_distance).sum()),
        disconnected=int((~connected(x, cfg.comm_radius)).sum()),
    )


def _rollout(mode, policy, robust, *, scenario="a", envs=32, steps=80, seed=0, **noise):
    base = PerturbedCoverageEnv(scenario=scenario, num_envs=envs, seed=seed, max_steps=10**6,
                                **noise)
    dist = Disturbance(**base.disturbance_bound()) if robust else None
    env = TransformedEnv(base, CBFShield.for_env(base, mode=mode, disturbance=dist))
    with warnings.catch_warnings():
        # robust: no state is ever unsafe (the warning fails the test); plain: it may be
        warnings.simplefilter("error" if robust else "ignore", RuntimeWarning)
        td = env.rollout(steps, policy(base.config), break_when_any_done=False)
    return td, base.config


# --- the guarantee under a bounded disturbance ------------------------------------------------
NOISE = dict(position_noise=0.01, velocity_noise=0.01)


@pytest.mark.parametrize(("mode", "policy", "scenario", "noise", "envs", "key"), [
    ("joint", _converge, "a", NOISE, 16, "collision"),
    ("joint", _disperse, "a", NOISE, 16, "disconnected"),
    ("decentralized", _converge, "a", NOISE, 32, "collision"),
    ("decentralized", _disperse, "a", NOISE, 32, "disconnected"),
    ("decentralized", _toward_obstacle, "c", dict(position_noise=0.02), 32, "obstacle"),
    ("decentralized", _converge, "a", dict(NOISE, drag=0.05, actuation_delay=True), 32, "collision"),
    ("joint", _disperse, "a", dict(NOISE, actuation_delay=True), 16, "disconnected"),
])
def test_robust_shield_keeps_the_true_state_safe_where_the_plain_one_does_not(
    mode, policy, scenario, noise, envs, key
):
    td, cfg = _rollout(mode, policy, robust=True, scenario=scenario, envs=envs, **noise)
    assert _violations(td, cfg) == dict(collision=0, obstacle=0, disconnected=0)
    speed = norms(td["next", "agents", "velocity"])
    assert speed.max() <= cfg.v_max * (1 + 1e-6)
    plain, _ = _rollout(mode, policy, robust=False, scenario=scenario, envs=envs, **noise)
    assert _violations(plain, cfg)[key] > 0  # the same disturbance breaks the plain shield


def test_zero_disturbance_is_bit_identical():
    for mode in ("joint", "decentralized"):
        outs = []
        for env_cls, dist in ((CoverageEnv, None), (PerturbedCoverageEnv, Disturbance())):
            base = env_cls(scenario="c", num_envs=16, seed=5)
            env = TransformedEnv(base, CBFShield.for_env(base, mode=mode, disturbance=dist))
            torch.manual_seed(5)
            outs.append(env.rollout(30, break_when_any_done=False))
        a, b = outs
        for key in (("next", "agents", "action_safe"), ("next", "agents", "position"),
                    ("next", "agents", "velocity"), ("next", "shield_fallback")):
            assert torch.equal(a[key], b[key]), (mode, key)


def test_the_users_builders_are_not_changed():
    builders = [CollisionBuilder(0.2), VelocityLimit(1.0)]
    sh = CBFShield(builders, dynamics=DoubleIntegrator(0.5, 1.0, 2.0), n_agents=3,
                   disturbance=Disturbance(position=0.01, velocity=0.02))
    assert [b.error for b in builders] == [0.0, 0.0]
    # pairs: 2 (dp + dt dv); the speed: dv
    assert [b.error for b in sh.constraints] == pytest.approx([0.04, 0.02])


# --- the certificate uses the tightened margins; the stop action ------------------------------------
def _pair_state(gap: float, dtype=torch.float64):
    """Two UAVs at rest `2 R_m + 1e-3 + 2 dp + gap` apart (the tightened collision barrier
    of `for_env` plus `gap`), heading at each other."""
    return torch.tensor([[[5.0, 5.0], [5.0 + 0.4 + 1e-3 + 0.02 + gap, 5.0]]], dtype=dtype)


def test_stop_action_meets_the_robust_condition_outside_the_band_only():
    base = CoverageEnv(scenario="a", num_envs=1, n_agents=2, seed=0, spawn_size=1.0)
    dist = Disturbance(position=0.01, velocity=0.01)
    sh = CBFShield.for_env(base, mode="joint", disturbance=dist)
    col = next(b for b in sh.constraints if b.name == "collision")
    E, eta, r = col.error, col.eta, 2 * col.uav_radius
    # the band: the stop action meets the robust collision condition iff
    # eta h >= 2 E s + E^2, s = sqrt(r^2 + (1 - eta) h), h = D^2 - r^2: its edge in D is
    # D* = r + E / eta + O(E^2) (below: solved exactly by bisection)
    lo, hi = r, r + 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        h = mid * mid - r * r
        lo, hi = (lo, mid) if eta * h >= 2 * E * math.sqrt(r * r + (1 - eta) * h) + E * E else (mid, hi)
    d_star = hi
    assert d_star - r == pytest.approx(E / eta, rel=0.05)
    v = torch.zeros(1, 2, 2, dtype=torch.float64)
    stop = torch.zeros(1, 2, 2, dtype=torch.float64)
    for gap, inside in ((d_star - r - 1e-4, True), (d_star - r + 1e-4, False)):
        x = torch.tensor([[[5.0, 5.0], [5.0 + r + gap, 5.0]]], dtype=torch.float64)
        worst, _ = sh.violations(stop, x, v)
        assert (worst.item() > 0) == inside, gap
        # the QP recovers in the band: the pair separates, the robust condition holds
        toward = torch.tensor([[[2.0, 0.0], [-2.0, 0.0]]], dtype=torch.float64)
        out = sh.filter(toward, x, v)
        assert not bool(out.fallback.any())
        assert sh.violations(out.action, x, v)[0].item() == 0.0
        if inside:
            gap_next = (x[0, 1, 0] - x[0, 0, 0]) + 0.25 * (out.action[0, 1, 0] - out.action[0, 0, 0])
            assert gap_next.item() > x[0, 1, 0].item() - x[0, 0, 0].item()
    # the plain shield's answer (approach to the exact barrier) fails the robust check
    plain = CBFShield.for_env(base, mode="joint")
    x = _pair_state(0.05)
    u_plain = plain.filter(toward, x, v).action
    assert sh.violations(u_plain, x, v)[0].item() > 0
    assert plain.violations(u_plain, x, v)[0].item() == 0.0


def test_stop_action_keeps_the_tightened_speed_limit():
    base = CoverageEnv(scenario="a", num_envs=1, seed=0)
    sh = CBFShield.for_env(base, mode="decentralized",
                           disturbance=Disturbance(velocity=0.1, delay=True))
    vel = next(b for b in sh.constraints if b.name == "velocity")
    assert vel.speed == pytest.approx(1.0 - 0.2)  # v_max - 2 dv
    x = torch.tensor([[[4.0, 4.0], [6.0, 4.0], [4.0, 6.0], [6.0, 6.0]]], dtype=torch.float64)
    v = torch.full((1, 4, 2), 0.7 / math.sqrt(2), dtype=torch.float64)
    pending = -v / 0.5  # the pending action stops the agents: the predicted speed is 0
    out = sh.filter(torch.full_like(v, 5.0), x, v, pending=pending)
    assert not bool(out.fallback.any())
    v_next = v + 0.5 * pending + 0.5 * out.action
    assert norms(v_next).max() == pytest.approx(0.8, rel=0.1)  # as fast as allowed
    assert norms(v_next).max() <= 0.8 + 1e-9


# --- bad bounds are refused ---------------------------------------------------------------
@pytest.mark.parametrize(("kwargs", "field"), [
    (dict(position=-0.01), "Disturbance.position"),
    (dict(velocity=float("nan")), "Disturbance.velocity"),
    (dict(position=True), "Disturbance.position"),
    (dict(delay=1), "Disturbance.delay"),
])
def test_bad_disturbance_fields_are_refused(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Disturbance(**kwargs)


def test_bounds_the_shield_cannot_guarantee_are_refused():
    base = CoverageEnv(scenario="a", num_envs=1)
    with pytest.raises(ValueError, match="Disturbance.velocity"):
        CBFShield.for_env(base, disturbance=Disturbance(velocity=1.0))  # = v_max
    with pytest.raises(ValueError, match="Disturbance.velocity"):
        CBFShield.for_env(base, disturbance=Disturbance(velocity=0.6, delay=True))  # 2 dv > v_max
    # the start grid keeps spawn_margin = 0.2 m: 2 dp + 1e-3 must fit in it
    CBFShield.for_env(base, disturbance=Disturbance(position=0.09))
    with pytest.raises(ValueError, match="Disturbance.position.*spawn_margin"):
        CBFShield.for_env(base, disturbance=Disturbance(position=0.1))
    with pytest.raises(TypeError, match="Disturbance"):
        CBFShield.for_env(base, disturbance=dict(position=0.01))

    class NoFly(ConstraintBuilder):
        name = "no_fly"

    with pytest.raises(ValueError, match="'no_fly'.*no robust form"):
        CBFShield([NoFly()], dynamics=DoubleIntegrator(0.5, 1.0, 2.0), n_agents=2,
                  disturbance=Disturbance(position=0.01))


def test_delay_needs_the_pending_action():
    base = CoverageEnv(scenario="a", num_envs=2)  # reports no pending action
    sh = CBFShield.for_env(base, disturbance=Disturbance(delay=True))
    with pytest.raises(KeyError, match="pending_key"):
        _ = TransformedEnv(base, sh).observation_spec
    td = base.reset()
    with pytest.raises(ValueError, match="pending action"):
        sh.filter(torch.zeros(2, 4, 2), td["agents", "position"], td["agents", "velocity"])


# --- the perturbed env ---------------------------------------------------------------------
@pytest.mark.parametrize(("field", "value"), [
    ("position_noise", -1.0), ("velocity_noise", float("inf")), ("drag", 2.0),
    ("actuation_delay", "yes"),
])
def test_perturbed_env_refuses_bad_fields(field, value):
    with pytest.raises(ConfigError, match=f"PerturbedCoverageEnv.{field}"):
        PerturbedCoverageEnv(scenario="a", **{field: value})


def test_perturbed_env_noise_drag_and_delay():
    dp, dv, c, dt = 0.02, 0.03, 0.2, 0.5
    env = PerturbedCoverageEnv(scenario="a", num_envs=64, seed=1, position_noise=dp,
                               velocity_noise=dv, drag=c, actuation_delay=True, dtype=torch.float64)
    check_env_specs(env)
    td = env.reset()
    assert torch.equal(td["agents", "action_pending"], torch.zeros(64, 4, 2, dtype=torch.float64))
    g = torch.Generator().manual_seed(0)
    prev = torch.zeros(64, 4, 2, dtype=torch.float64)
    wx, wv = [], []
    for _ in range(20):
        u = (torch.rand(64, 4, 2, generator=g, dtype=torch.float64) * 2 - 1) * 0.1
        x, v = td["agents", "position"], td["agents", "velocity"]
        td["agents", "action"] = u
        nxt = env.step(td)["next"]
        wx.append(nxt["agents", "position"] - (x + dt * v))
        # the applied action is the previous step's (speeds stay far below v_max: no clip)
        wv.append(nxt["agents", "velocity"] - (v + dt * (prev - c * v)))
        assert torch.equal(nxt["agents", "action_pending"], u)
        prev, td = u, nxt
    wx, wv = norms(torch.stack(wx)), norms(torch.stack(wv))
    assert wx.max() <= dp * (1 + 1e-12) and wv.max() <= dv * (1 + 1e-12)
    # uniform in the disc: the mean squared radius is R^2 / 2
    assert (wx**2).mean() == pytest.approx(dp**2 / 2, rel=0.05)
    assert (wv**2).mean() == pytest.approx(dv**2 / 2, rel=0.05)
    assert env.disturbance_bound() == dict(position=dp, velocity=dv + dt * c * 1.0, delay=True)
    # seeded with the env's generator: the same seed gives the same rollout
    runs = []
    for seed in (3, 3, 4):
        torch.manual_seed(0)  # the random actions
        runs.append(PerturbedCoverageEnv(scenario="a", num_envs=8, seed=seed,
                                         position_noise=dp).rollout(5)["next", "agents", "position"])
    assert torch.equal(runs[0], runs[1]) and not torch.equal(runs[0], runs[2])


def test_perturbed_env_partial_reset_clears_the_pending_action():
    env = PerturbedCoverageEnv(scenario="a", num_envs=4, seed=0, actuation_delay=True)
    td = env.reset()
    td["agents", "action"] = torch.ones(4, 4, 2)
    td = env.step(td)["next"]
    td["_reset"] = torch.tensor([[True], [False], [True], [False]])
    out = env.reset(td)
    pending = as_np(out["agents", "action_pending"])
    assert np.all(pending[[0, 2]] == 0) and np.all(pending[[1, 3]] == 1)

"""The shield's safety judged by an independent referee (`_geometry`: numpy distances and a
breadth-first search), never by the builders' own barriers or margins.

Every setting drives the coverage env with a nominal policy that breaks exactly one of
the five conditions (collision, obstacle, connectivity, speed, input bound) and keeps the
other four. Each test asserts both sides:

- unshielded, the same policy from the same state breaks that condition (so the test
  can fail), and only that one;
- shielded, in both modes, with an honest backend and with a fake backend that reports
  ``SOLVED`` for the unconstrained minimiser (it ignores every row, so only the exact
  certificate stands between the nominal and the env), every condition holds on the
  true states: positions and velocities the env reports, the executed action
  ``("next", "agents", "action_safe")`` and the velocity ``v + dt u`` it commands (the
  env's own clipping never hides a violation).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from _geometry import connected, min_obstacle_distance, min_pair_distance, norms
from torchrl.envs import TransformedEnv

from safe_coverage.envs import CoverageEnv
from safe_coverage.shield import (
    CBFShield,
    CollisionBuilder,
    ConnectivityBuilder,
    DoubleIntegrator,
    InputBound,
    QPStatus,
    VelocityLimit,
)
from safe_coverage.shield.backends import QPBackend, RawSolution

D = torch.float64
B = 3  # envs per setting; each starts from a slightly different state


class IgnoresRows(QPBackend):
    """A lying backend: the unconstrained minimiser ``-P^{-1} q`` (the nominal action of
    the shield's projection QP), reported ``SOLVED``."""

    name = "ignores-rows"

    def _solve(self, problem):
        x = torch.linalg.solve(problem.P, -problem.q.unsqueeze(-1)).squeeze(-1)
        status = torch.full((problem.batch_size,), int(QPStatus.SOLVED), dtype=torch.int64)
        return RawSolution(x=x, status=status)


def _toward(v_cmd: torch.Tensor, v: torch.Tensor, dt: float, u_max: float) -> torch.Tensor:
    """Velocity tracking: ``u = (v_cmd - v) / dt`` scaled into ``||u|| <= u_max``. With
    ``||v_cmd||, ||v|| <= v_max`` the commanded ``v + dt u`` is a convex combination of
    ``v`` and ``v_cmd``, so the speed and input bounds both hold."""
    u = (v_cmd - v) / dt
    n = torch.linalg.vector_norm(u, dim=-1, keepdim=True)
    return u * (u_max / n.clamp_min(u_max))


def _unit(d: torch.Tensor) -> torch.Tensor:
    return d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-12)


# Each setting: env overrides, positions [N, 2], velocities [N, 2], a per-env shift of
# agent 0 along x, and the nominal policy (td, cfg) -> action [B, N, 2].
def _collide(td, cfg):  # every pair heads for each other at 0.8 m/s
    x, v = td["agents", "position"], td["agents", "velocity"]
    other = x.flip(-2)
    return _toward(0.8 * _unit(other - x), v, cfg.dt, cfg.u_max)


def _obstacle(td, cfg):  # the team flies +x at 0.8 m/s, agent 0 straight at the obstacle
    v = td["agents", "velocity"]
    return _toward(torch.tensor([0.8, 0.0], dtype=v.dtype).expand_as(v), v, cfg.dt, cfg.u_max)


def _disperse(td, cfg):  # the outer agents flee along x, the middle one holds
    v = td["agents", "velocity"]
    cmd = torch.tensor([[-0.8, 0.0], [0.0, 0.0], [0.8, 0.0]], dtype=v.dtype).expand_as(v)
    return _toward(cmd, v, cfg.dt, cfg.u_max)


def _overspeed(td, cfg):  # ||u|| = 1.8 <= u_max, but v + dt u reaches 1.5 m/s > v_max
    v = td["agents", "velocity"]
    return torch.tensor([1.8, 0.0], dtype=v.dtype).expand_as(v).clone()


def _overdrive(td, cfg):  # reverse the velocity: ||v + dt u|| = ||v||, ||u|| = 2||v||/dt
    v = td["agents", "velocity"]
    return -2.0 * v / cfg.dt


SETTINGS = {
    "collision": ({}, [[8.0, 10.0], [10.0, 10.0]], [[0.0, 0.0]] * 2, 0.3, _collide),
    "obstacle": ({"n_obstacles": 1, "obstacle_positions": ((13.0, 10.0),)},
                 [[10.0, 10.0], [10.0, 12.0]], [[0.0, 0.0]] * 2, 0.2, _obstacle),
    "connectivity": ({}, [[6.0, 10.0], [10.5, 10.0], [15.0, 10.0]], [[0.0, 0.0]] * 3, 0.3,
                     _disperse),
    "speed": ({}, [[8.0, 10.0], [10.0, 10.0]], [[0.6, 0.0]] * 2, 0.3, _overspeed),
    "input": ({}, [[8.0, 10.0], [10.0, 10.0]], [[0.6, 0.0], [0.0, 0.6]], 0.3, _overdrive),
}
T = 12


def _base_env(name):
    over, pos, vel, shift, _ = SETTINGS[name]
    env = CoverageEnv(num_envs=B, n_agents=len(pos), n_pois=2, seed=0, dtype=D, **over)
    env.reset()
    x = torch.tensor(pos, dtype=D).expand(B, -1, -1).clone()
    x[:, 0, 0] -= shift * torch.arange(B, dtype=D)
    v = torch.tensor(vel, dtype=D).expand(B, -1, -1).clone()
    return env, env.set_state(position=x, velocity=v)


def _run(name, mode=None, backend=None):
    """Roll the setting out; returns what the referee needs, as numpy arrays."""
    base, td0 = _base_env(name)
    cfg, policy_fn = base.config, SETTINGS[name][-1]
    env = base
    if mode is not None:
        env = TransformedEnv(base, CBFShield.for_env(base, mode=mode, backend=backend))

    def policy(td):
        td.set(("agents", "action"), policy_fn(td, cfg))
        return td

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a safe state is never reported unsafe
        ro = env.rollout(T, policy, auto_reset=False, tensordict=td0, break_when_any_done=False)
    executed = ro["next", "agents", "action_safe"] if mode is not None else ro["agents", "action"]
    x0 = td0["agents", "position"].unsqueeze(1)
    return {
        "positions": np.concatenate([x0.numpy(), ro["next", "agents", "position"].numpy()], 1),
        "obstacles": base.get_state()["obstacles"].unsqueeze(1).numpy(),
        "executed": executed.numpy(),
        "commanded_v": (ro["agents", "velocity"] + cfg.dt * executed).numpy(),
        "cfg": cfg,
        "intervened": ro["next", "agents", "shield_intervened"].any().item() if mode else False,
    }


def _violations(r) -> dict[str, bool]:
    """Which condition the referee finds broken anywhere in the rollout."""
    cfg, x = r["cfg"], r["positions"]
    obst = np.broadcast_to(r["obstacles"], (*x.shape[:2], *r["obstacles"].shape[2:]))
    tol = 1e-9
    return {
        "collision": bool((min_pair_distance(x) < 2 * cfg.uav_radius).any()),
        "obstacle": bool((min_obstacle_distance(x, obst) < cfg.obstacle_safe_distance).any()),
        "connectivity": bool((~connected(x, cfg.comm_radius)).any()),
        "speed": bool((norms(r["commanded_v"]) > cfg.v_max + tol).any()),
        "input": bool((norms(r["executed"]) > cfg.u_max + tol).any()),
    }


@pytest.mark.parametrize("name", list(SETTINGS))
def test_unshielded_setting_breaks_exactly_its_condition(name):
    """The referee sees the break without a shield, and only that one."""
    broken = _violations(_run(name))
    assert broken == {k: k == name for k in broken}, broken


@pytest.mark.parametrize("backend", ["torch", "ignores-rows"])
@pytest.mark.parametrize("mode", ["joint", "decentralized"])
@pytest.mark.parametrize("name", list(SETTINGS))
def test_shielded_setting_keeps_every_condition(name, mode, backend):
    """Shielded, nothing breaks, whatever the backend returns; the shield had to act."""
    r = _run(name, mode, IgnoresRows() if backend == "ignores-rows" else backend)
    assert not any(_violations(r).values()), _violations(r)
    assert r["intervened"]


@pytest.mark.parametrize("backend", ["torch", "ignores-rows"])
def test_joint_graph_check_holds_a_near_edge_beyond_lemma2(backend):
    """With ``v_max`` beyond Lemma 2's bound a *near* edge (no critical-edge row) can break
    in one step; joint mode's predicted-graph requirement alone keeps the pair within
    ``R_c`` (judged on ``xi_{k+1} = x + 2 dt v + dt^2 u``, the position after two steps)."""
    dt, rc = 0.5, 6.0
    dyn = DoubleIntegrator(dt=dt, v_max=4.0, u_max=8.0)
    with pytest.warns(UserWarning, match="Lemma 2"):
        sh = CBFShield(
            [CollisionBuilder(0.2), ConnectivityBuilder(rc, 3.0), VelocityLimit(4.0),
             InputBound(8.0)],
            dynamics=dyn, n_agents=2, mode="joint",
            backend=IgnoresRows() if backend == "ignores-rows" else backend,
        )
    gap = torch.tensor([2.9, 2.95, 2.99], dtype=D)
    x = torch.zeros(3, 2, 2, dtype=D)
    x[:, 1, 0] = gap
    v = torch.zeros_like(x)
    u = torch.tensor([[-8.0, 0.0], [8.0, 0.0]], dtype=D).expand(3, 2, 2).clone()
    after = lambda a: x + 2 * dt * v + dt * dt * a  # noqa: E731
    assert not connected(after(u), rc).any()  # unshielded: the pair leaves R_c
    out = sh.filter(u, x, v)
    assert connected(after(out.action), rc).all()
    assert (norms(v + dt * out.action) <= 4.0 + 1e-9).all()
    assert (norms(out.action) <= 8.0 + 1e-9).all()
    assert (min_pair_distance(after(out.action)) >= 0.4).all()
    assert out.intervened.all()

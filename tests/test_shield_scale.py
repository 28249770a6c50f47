"""The sparse shield at swarm size judged by the suite's independent referee (`_geometry`:
numpy distances over every pair and a breadth-first search, nothing from the package).

`CBFShield.for_env(..., pairs="exact")` on `swarm64` (64 UAVs, 80 obstacles, a lattice
start) inside a `TransformedEnv`, driven 20 steps by nominals that each break one
condition unshielded: converging on the team's centre (collisions), dispersing (the two
halves fly apart: connectivity) and seeking the nearest obstacle (obstacle hits).
Shielded, on the true states the env reports: no pair below `2 R_m`, no UAV within `R_o`
of an obstacle, the disc graph of radius `R_c` connected at every step,
`||v + dt u|| <= v_max` and `||u|| <= u_max`. The 256 and 1024 UAV runs are
`benchmarks/bench_scale.py --referee`.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from _geometry import connected, min_obstacle_distance, min_pair_distance, norms
from torchrl.envs import TransformedEnv

from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.shield import CBFShield

B, T = 2, 20


def _toward(target: torch.Tensor, x: torch.Tensor, v: torch.Tensor, cfg):
    """Velocity tracking at full speed towards `target [B, N, 2]`, scaled into the input
    bound (so only the barriers can break)."""
    d = target - x
    cmd = cfg.v_max * d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-9)
    u = (cmd - v) / cfg.dt
    n = torch.linalg.vector_norm(u, dim=-1, keepdim=True)
    return u * (cfg.u_max / n.clamp_min(cfg.u_max))


def _converge(td, cfg, obstacles):
    x = td["agents", "position"]
    return _toward(x.mean(-2, keepdim=True).expand_as(x), x, td["agents", "velocity"], cfg)


def _disperse(td, cfg, obstacles):
    """The two halves of the team (left and right of its centre) fly apart along x."""
    x = td["agents", "position"]
    side = torch.where(x[..., :1] < x[..., :1].mean(-2, keepdim=True), -1.0, 1.0)
    away = x + torch.cat([side, torch.zeros_like(side)], -1).to(x.dtype)
    return _toward(away, x, td["agents", "velocity"], cfg)


def _seek_obstacle(td, cfg, obstacles):
    x = td["agents", "position"]
    o = obstacles.to(x.dtype)
    d2 = (x.unsqueeze(-2) - o.unsqueeze(-3)).square().sum(-1)  # [B, N, K]
    near = o.gather(-2, d2.argmin(-1, keepdim=True).expand(*x.shape[:-1], 2))
    return _toward(near, x, td["agents", "velocity"], cfg)


NOMINALS = {"collision": _converge, "connectivity": _disperse, "obstacle": _seek_obstacle}


def _run(name: str, shielded: bool):
    cfg = make_config("swarm64")
    base = CoverageEnv(cfg, num_envs=B, seed=3)
    env = base
    if shielded:
        env = TransformedEnv(
            base,
            CBFShield.for_env(base, mode="decentralized", connectivity_edges="mst", pairs="exact"),
        )
    td = env.reset()
    obstacles = base.get_state()["obstacles"]
    nominal = NOMINALS[name]

    def policy(td):
        td.set(("agents", "action"), nominal(td, cfg, obstacles))
        return td

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a safe state is never reported unsafe
        ro = env.rollout(T, policy, auto_reset=False, tensordict=td, break_when_any_done=False)
    executed = ro["next", "agents", "action_safe"] if shielded else ro["agents", "action"]
    x = np.concatenate(
        [td["agents", "position"].unsqueeze(1).numpy(), ro["next", "agents", "position"].numpy()], 1
    )
    obst = np.broadcast_to(obstacles.unsqueeze(1).numpy(), (*x.shape[:2], *obstacles.shape[1:]))
    commanded = ro["agents", "velocity"] + cfg.dt * executed.to(ro["agents", "velocity"].dtype)
    tol = 1e-6  # the float32 state's rounding at 80 m
    broken = {
        "collision": bool((min_pair_distance(x) < 2 * cfg.uav_radius).any()),
        "obstacle": bool((min_obstacle_distance(x, obst) < cfg.obstacle_safe_distance).any()),
        "connectivity": bool((~connected(x, cfg.comm_radius)).any()),
        "speed": bool((norms(commanded) > cfg.v_max + tol).any()),
        "input": bool((norms(executed) > cfg.u_max + tol).any()),
    }
    finite = bool(torch.isfinite(executed).all())
    acted = bool(ro["next", "agents", "shield_intervened"].any()) if shielded else False
    return broken, finite, acted


@pytest.mark.parametrize("name", list(NOMINALS))
def test_swarm64_exact_pairs_keep_every_condition(name: str) -> None:
    """Unshielded the nominal breaks its condition (the test can fail); shielded with the
    exact cut, the referee finds nothing broken, no action is NaN."""
    unshielded, _, _ = _run(name, shielded=False)
    assert unshielded[name], unshielded
    broken, finite, acted = _run(name, shielded=True)
    assert finite and acted
    assert not any(broken.values()), broken

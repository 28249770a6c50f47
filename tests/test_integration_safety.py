"""End-to-end safety of the shielded coverage env at the edges of the safe set.

A policy that pushes the team apart (or together) at full acceleration for many steps
drives the shield to hold barriers at ~0, where float32 rounding of the env's state would
carry a pair across the env's own thresholds without the shield's safety margin. The
referee is independent (`_geometry`); every test also runs the same policy unshielded and
asserts that it breaks what the shield keeps.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _geometry import connected, min_pair_distance, min_pair_distance_between_steps, norms
from torchrl.envs import TransformedEnv

from safe_coverage.envs import CoverageEnv
from safe_coverage.shield import CBFShield


def _push_policy(direction: torch.Tensor):
    def policy(td):
        td.set(("agents", "action"), direction.expand_as(td.get(("agents", "velocity"))).clone())
        return td

    return policy


def _rollout(pos, push, steps, mode=None, backend="torch"):
    """``steps`` of the push from ``pos`` (at rest): positions ``[B, steps + 1, N, 2]``, the
    executed actions and the velocities they command."""
    B, N = pos.shape[0], pos.shape[1]
    base = CoverageEnv(num_envs=B, n_agents=N, seed=0, n_pois=2, max_steps=steps + 1)  # no reset
    base.reset()
    td0 = base.set_state(position=pos, velocity=torch.zeros(B, N, 2))
    env = base if mode is None else TransformedEnv(
        base, CBFShield.for_env(base, mode=mode, backend=backend))
    ro = env.rollout(steps, _push_policy(push), auto_reset=False, tensordict=td0,
                     break_when_any_done=False)
    executed = ro["agents", "action"] if mode is None else ro["next", "agents", "action_safe"]
    x = np.concatenate([pos.unsqueeze(1).numpy(), ro["next", "agents", "position"].numpy()], 1)
    return base.config, x, executed, ro["agents", "velocity"] + base.config.dt * executed


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
@pytest.mark.parametrize("backend", ["torch", "daqp"])
def test_stays_connected_when_pushed_apart_at_range_edge(mode, backend):
    torch.set_num_threads(1)
    r = 6.0
    pos = torch.tensor([[8.0, 10.0], [10.0, 10.0], [10.0 + r - 1e-6, 10.0]]).expand(4, 3, 2).clone()
    # UAV 2 flees along +x, UAV 0 along -x, UAV 1 sideways, at full acceleration
    push = torch.tensor([[-2.0, 0.0], [0.0, 2.0], [2.0, 0.0]])
    cfg, x, _, _ = _rollout(pos, push, 30)
    assert cfg.comm_radius == r and not connected(x, r).all()  # unshielded: the team splits
    cfg, x, u, v_cmd = _rollout(pos, push, 120, mode, backend)
    assert connected(x, cfg.comm_radius).all()
    assert (min_pair_distance(x) >= 2 * cfg.uav_radius).all()
    assert (norms(v_cmd) <= cfg.v_max + 1e-5).all()  # the commanded speed, not the env's clip
    assert (norms(u) <= cfg.u_max + 1e-5).all()


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_no_collision_when_pushed_together(mode):
    torch.set_num_threads(1)
    gap = torch.tensor([1.0, 2.0, 3.0])
    pos = torch.zeros(3, 2, 2) + 10.0
    pos[:, 1, 0] += gap
    push = torch.tensor([[2.0, 0.0], [-2.0, 0.0]])
    cfg, x, _, _ = _rollout(pos, push, 10)
    # unshielded, the pair flies through each other (between two steps)
    assert (min_pair_distance_between_steps(x[:, :-1], x[:, 1:]).min(-1) < 2 * cfg.uav_radius).all()
    cfg, x, u, v_cmd = _rollout(pos, push, 100, mode)
    assert (min_pair_distance(x) >= 2 * cfg.uav_radius).all()
    assert (min_pair_distance_between_steps(x[:, :-1], x[:, 1:]) >= 2 * cfg.uav_radius).all()
    assert connected(x, cfg.comm_radius).all()
    assert (norms(v_cmd) <= cfg.v_max + 1e-5).all() and (norms(u) <= cfg.u_max + 1e-5).all()
    # the pair ends close: the shield held the barrier, it did not just stop everything
    assert (min_pair_distance(x[:, -1]) < 2 * cfg.uav_radius + 0.1).all()

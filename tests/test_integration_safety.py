"""End-to-end safety of the shielded coverage env at the edges of the safe set.

A policy that pushes the team apart (or together) for many steps drives the shield to
hold barriers at ~0, where float32 rounding of the env's state would carry a pair across
the env's own thresholds without the shield's safety margin.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv

from safe_coverage.envs import CoverageEnv
from safe_coverage.shield import CBFShield


def _push_policy(direction: torch.Tensor):
    def policy(td):
        td.set(("agents", "action"), direction.expand_as(td.get(("agents", "velocity"))).clone())
        return td

    return policy


@pytest.mark.parametrize("mode", ["joint"])
@pytest.mark.parametrize("backend", ["torch", "daqp"])
def test_stays_connected_when_pushed_apart_at_range_edge(mode, backend):
    torch.set_num_threads(1)
    base = CoverageEnv(num_envs=4, n_agents=3, seed=0, n_pois=2)
    base.reset()
    r = base.config.comm_radius
    pos = torch.tensor([[8.0, 10.0], [10.0, 10.0], [10.0 + r - 1e-6, 10.0]]).expand(4, 3, 2)
    td0 = base.set_state(position=pos, velocity=torch.zeros(4, 3, 2))
    env = TransformedEnv(base, CBFShield.for_env(base, mode=mode, backend=backend))
    # UAV 2 flees along +x, UAV 0 along -x, UAV 1 sideways, at full acceleration
    push = torch.tensor([[-2.0, 0.0], [0.0, 2.0], [2.0, 0.0]])
    ro = env.rollout(120, _push_policy(push), auto_reset=False, tensordict=td0,
                     break_when_any_done=False)
    assert ro["next", "connected"].all()
    assert not ro["next", "collision"].any()
    assert (ro["next", "agents", "velocity"].norm(dim=-1) <= base.config.v_max + 1e-5).all()


def test_no_collision_when_pushed_together():
    torch.set_num_threads(1)
    base = CoverageEnv(num_envs=2, n_agents=2, seed=0, n_pois=2)
    base.reset()
    gap = 2 * base.config.uav_radius + 1e-6
    pos = torch.tensor([[10.0, 10.0], [10.0 + gap, 10.0]]).expand(2, 2, 2)
    td0 = base.set_state(position=pos, velocity=torch.zeros(2, 2, 2))
    env = TransformedEnv(base, CBFShield.for_env(base, mode="joint", backend="torch"))
    push = torch.tensor([[2.0, 0.0], [-2.0, 0.0]])
    ro = env.rollout(100, _push_policy(push), auto_reset=False, tensordict=td0,
                     break_when_any_done=False)
    assert not ro["next", "collision"].any()
    assert ro["next", "connected"].all()

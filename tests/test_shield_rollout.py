"""Long shielded rollouts of the coverage env with random actions (>= 1e5 env-steps each).

Joint mode guarantees every exact condition *and* the connected predicted graph;
decentralized mode guarantees the exact conditions (the graph only through the
critical-edge proxy of Lemma 2), so connectivity there is a measured property that
these seeds exercise. Both run single-threaded (intra-op threads on a shared 2-core
machine slow small batched ops down by an order of magnitude) and take ~15-35 s.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from torchrl.envs import TransformedEnv

from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.shield import CBFShield


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_random_actions_1e5_env_steps_safe(mode, one_thread):
    B, T = 1024, 100
    base = CoverageEnv(config=make_config("c"), num_envs=B, seed=11)  # 5 obstacles
    env = TransformedEnv(base, CBFShield.for_env(base, mode=mode))
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # never an unsafe state
        td = env.rollout(T, break_when_any_done=False)
    assert td.numel() * 1 >= 1e5 and td.shape == (B, T)
    assert not td.get(("next", "collision")).any()
    assert td.get(("next", "connected")).all()
    # the speed the executed action commands (the env's state is clipped: it cannot tell)
    u = td.get(("next", "agents", "action_safe"))
    speed = (td.get(("agents", "velocity")) + base.config.dt * u).norm(dim=-1)
    assert speed.max().item() <= base.config.v_max * (1 + 1e-6)
    assert u.norm(dim=-1).max().item() <= base.config.u_max * (1 + 1e-6)
    # the random policy is heavily corrected (so the test exercises the shield)
    assert td.get(("next", "agents", "shield_intervened")).float().mean() > 0.3
    nominal = td.get(("agents", "action"))
    assert (nominal.norm(dim=-1) > base.config.u_max).any()  # raw random actions exceed the bounds


def test_random_actions_unshielded_collide_and_disconnect(one_thread):
    """The counterpart of the test above: the same random actions without the shield
    collide and split the team (judged by the flags, themselves tested in test_env.py)."""
    base = CoverageEnv(config=make_config("c"), num_envs=256, seed=11)
    with torch.no_grad():
        td = base.rollout(100, break_when_any_done=False)
    assert td.get(("next", "collision")).any(-2).float().mean() > 0.2
    assert (~td.get(("next", "connected"))).any(-2).float().mean() > 0.2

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
    speed = td.get(("next", "agents", "velocity")).norm(dim=-1)
    assert speed.max().item() <= base.config.v_max * (1 + 1e-6)
    # the random policy is heavily corrected (so the test exercises the shield)
    assert td.get(("next", "agents", "shield_intervened")).float().mean() > 0.3
    nominal = td.get(("agents", "action"))
    assert (nominal.norm(dim=-1) > base.config.u_max).any()  # raw random actions exceed the bounds

"""`CoverageEnv`'s state plumbing: seeding without a seed and the true state read back
from an env output (what a planner hands to a simulation env's `set_state`)."""

from __future__ import annotations

import pytest
import torch

from safe_coverage.envs import CoverageEnv


def test_set_seed_none_draws_the_seed_from_torchs_global_stream():
    env = CoverageEnv(num_envs=2, seed=0)
    torch.manual_seed(5)
    want = int(torch.empty((), dtype=torch.int64).random_().item())
    torch.manual_seed(5)
    env.set_seed(None)
    assert env._generator.initial_seed() == want
    first = env.reset()["poi_position"]
    torch.manual_seed(5)
    env.set_seed(None)
    assert torch.equal(env.reset()["poi_position"], first), "reproducible under manual_seed"
    torch.manual_seed(6)
    env.set_seed(None)
    assert not torch.equal(env.reset()["poi_position"], first)
    env.set_seed(123)
    assert env._generator.initial_seed() == 123


@pytest.mark.parametrize("batch", [(3,), (2, 2)])
def test_state_from_tensordict_is_the_true_state(batch):
    n = 1
    for b in batch:
        n *= b
    env = CoverageEnv(num_envs=n, seed=1, n_obstacles=1)
    td = env.reset()
    state = CoverageEnv.state_from_tensordict(td.reshape(batch))
    assert state.batch_size == torch.Size(batch) and state["step"].shape == batch
    want = env.get_state().reshape(batch)
    assert set(state.keys()) == set(CoverageEnv.STATE_FIELDS)
    for k in CoverageEnv.STATE_FIELDS:
        assert torch.equal(state[k], want[k]), k
    action = torch.randn(n, env.config.n_agents, 2, generator=torch.Generator().manual_seed(0))
    nxt = env.step(td.set(("agents", "action"), action))["next"]
    after = CoverageEnv.state_from_tensordict(nxt)
    for k in CoverageEnv.STATE_FIELDS:
        assert torch.equal(after[k], env.get_state()[k]), k
    assert after["step"].tolist() == [1] * n


def test_state_from_tensordict_names_the_missing_keys():
    td = CoverageEnv(num_envs=2, seed=0).reset()
    del td["poi_coverage"]
    del td["agents", "velocity"]
    with pytest.raises(KeyError, match=r"missing key\(s\) \[\('agents', 'velocity'\), 'poi_coverage'\]"):
        CoverageEnv.state_from_tensordict(td)


def test_set_state_converts_checks_and_copies():
    env = CoverageEnv(num_envs=2, seed=0)
    env.reset()
    with pytest.raises(KeyError, match=r"unknown state field\(s\) \['bogus'\]; valid: "
                       r"\['coverage', 'obstacles', 'poi', 'position', 'step', 'velocity'\]"):
        env.set_state(bogus=torch.zeros(2))
    with pytest.raises(ValueError, match=r"state field 'position': expected shape \(2, 4, 2\), "
                       r"got \(2, 3, 2\)"):
        env.set_state(position=torch.zeros(2, 3, 2))
    pos = torch.tensor([[[1.0, 1.0], [2.0, 1.0], [1.0, 2.0], [2.0, 2.0]]] * 2, dtype=torch.float64)
    out = env.set_state(position=pos, step=[3.0, 5.0])
    state = env.get_state()
    assert state["position"].dtype == torch.float32 and torch.equal(state["position"], pos.float())
    assert state["step"].dtype == torch.int64 and state["step"].tolist() == [3, 5]
    pos.add_(1.0)
    assert env.get_state()["position"][0, 0].tolist() == [1.0, 1.0], "stored as a copy"
    for key in ("done", "terminated", "truncated"):
        assert out[key].dtype == torch.bool and out[key].shape == (2, 1) and not out[key].any()
    assert out.batch_size == torch.Size([2])
    want = env._observe(env._state["position"], env._state["velocity"])["agents"]
    assert torch.equal(out["agents", "observation"], want["observation"])

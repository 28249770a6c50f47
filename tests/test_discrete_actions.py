"""`DiscreteActions`: the discrete env's actions on the continuous env, for a shield."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv

from safe_coverage.envs import CoverageEnv, DiscreteActions, make_config


def test_indices_move_the_continuous_env_as_the_discrete_env_does():
    discrete = CoverageEnv(make_config("c", action_type="discrete"), num_envs=3, seed=4)
    base = CoverageEnv(make_config("c"), num_envs=3, seed=4)
    mapped = TransformedEnv(base, DiscreteActions(base.action_table))
    assert mapped.full_action_spec["agents", "action"] == discrete.full_action_spec["agents", "action"]
    a, b = discrete.reset(), mapped.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(6):
        idx = torch.randint(0, 9, (3, 4), generator=g)
        a = discrete.step(a.set(("agents", "action"), idx))
        b = mapped.step(b.set(("agents", "action"), idx.clone()))
        assert torch.equal(b["agents", "action"], idx)  # the root keeps the index
        for key in (("agents", "position"), ("agents", "velocity"), "poi_coverage"):
            torch.testing.assert_close(b["next"][key], a["next"][key])
        a, b = a["next"], b["next"]


def test_bad_tables_and_indices_are_refused():
    base = CoverageEnv(num_envs=2, seed=0)
    with pytest.raises(ValueError, match=r"\[n_actions, 2\]"):
        DiscreteActions(torch.zeros(9, 3))
    with pytest.raises(ValueError, match=r"\[n_actions, 2\]"):
        DiscreteActions(torch.full((9, 2), float("nan")))
    env = TransformedEnv(base, DiscreteActions(base.action_table))
    td = env.reset()
    with pytest.raises(ValueError, match=r"integer indices in \[0, 9\)"):
        env.step(td.set(("agents", "action"), torch.full((2, 4), 9)))
    with pytest.raises(ValueError, match="integer indices"):
        env.step(td.set(("agents", "action"), torch.zeros(2, 4)))
    discrete = CoverageEnv(make_config("a", action_type="discrete"), num_envs=2, seed=0)
    with pytest.raises(ValueError, match="continuous"):
        _ = TransformedEnv(discrete, DiscreteActions(base.action_table)).full_action_spec

"""`ShieldSpec`: the one vocabulary of the shield's options, and the one builder of the
shielded env (`shielded_env`) that the command line, training, experiments, deploy and
the lookahead planner go through."""

from __future__ import annotations

import types

import pytest
import torch
from torchrl.envs import TransformedEnv

import safe_coverage
from safe_coverage import shield as shield_pkg
from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.shield import (
    CBFShield,
    ConnectivityBuilder,
    Disturbance,
    ShieldSpec,
    shielded_env,
)


# ----------------------------------------------------------------------------- the spec
def test_the_spec_is_exported_and_validated_at_construction():
    assert safe_coverage.ShieldSpec is ShieldSpec and safe_coverage.shielded_env is shielded_env
    spec = ShieldSpec(mode="decentralized", eta={"collision": 0.3}, boundary=True)
    assert spec.rates() == {"collision": 0.3, "connectivity": 0.5, "obstacle": 0.5, "boundary": 0.5}
    assert spec.replace(sides=6).sides == 6 and spec.sides == 8  # a copy
    for kwargs, match in [
        (
            {"mode": "central"},
            r"^ShieldSpec.mode='central': accepted values: \['joint', 'decentralized'\]$",
        ),
        (
            {"connectivity_edges": "some"},
            r"ShieldSpec.connectivity_edges='some': accepted values: \['critical'",
        ),
        (
            {"connectivity_linearization": "secant"},
            r"ShieldSpec.connectivity_linearization='secant'.*'tangent'",
        ),
        ({"sides": 2}, r"ShieldSpec.sides=2: must be an integer >= 3"),
        ({"connectivity_chords": 0}, r"ShieldSpec.connectivity_chords=0: must be an integer >= 1"),
        ({"safety_margin": -1.0}, r"ShieldSpec.safety_margin=-1.0: must be a non-negative"),
        ({"intervention_penalty": -1}, r"ShieldSpec.intervention_penalty=-1"),
        ({"boundary": "yes"}, r"ShieldSpec.boundary='yes': must be True or False"),
        ({"backend": ""}, r"ShieldSpec.backend='': a registered backend name"),
        ({"time_limit_s": 0}, r"ShieldSpec.time_limit_s=0: .* of seconds, or None"),
        (
            {"eta": {"colision": 0.5}},
            r"unknown builder name\(s\) \['colision'\]; accepted: \['collision'",
        ),
        ({"eta": 1.5}, r"CollisionBuilder.eta=1.5: must be in \(0, 1\]"),
        ({"eta": {"connectivity": 0}}, r"ConnectivityBuilder.eta=0: must be in \(0, 1\]"),
    ]:
        with pytest.raises(ValueError, match=match):
            ShieldSpec(**kwargs)
    with pytest.raises(TypeError, match="ShieldSpec.disturbance=.*Disturbance or None"):
        ShieldSpec(disturbance={"position": 0.01})


def test_from_options_refuses_an_unknown_key_in_one_message_listing_the_accepted_ones():
    with pytest.raises(ValueError) as err:
        ShieldSpec.from_options({"edge_rule": "mst", "eta": 0.5}, where="my.yaml")
    assert str(err.value) == (
        f"my.yaml: unknown key(s) ['edge_rule']; accepted: {ShieldSpec.option_names()}"
    )
    assert "connectivity_edges" in ShieldSpec.option_names()
    with pytest.raises(
        ValueError, match=r"^x: unknown key\(s\) \['mode'\]; accepted: \['backend',"
    ):
        ShieldSpec.from_options({"mode": "joint"}, where="x", exclude=("mode",))
    with pytest.raises(ValueError, match=r"ShieldSpec.replace: unknown key\(s\) \['bogus'\]"):
        ShieldSpec().replace(bogus=1)
    with pytest.raises(ValueError, match=r"^cli=\{'sides': 1\}: ShieldSpec.sides=1"):
        ShieldSpec.from_options({"sides": 1}, where="cli")
    base = ShieldSpec(mode="decentralized")
    spec = ShieldSpec.from_options({"connectivity_edges": "mst"}, where="x", base=base)
    assert (spec.mode, spec.connectivity_edges) == ("decentralized", "mst")


# ------------------------------------------------------------- for_env and the spec route
def _random_inputs(env: CoverageEnv, seed: int = 0):
    td = env.reset()
    g = torch.Generator().manual_seed(seed)
    x, v = td["agents", "position"], td["agents", "velocity"]
    v = v + 0.4 * torch.randn(v.shape, generator=g, dtype=v.dtype)
    u = 3.0 * torch.randn(x.shape, generator=g, dtype=x.dtype)
    return u, x, v, td["obstacle_position"]


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_for_env_keywords_and_the_spec_give_the_same_shield(mode):
    env = CoverageEnv(make_config("c"), num_envs=8, seed=3)
    kw = dict(
        mode=mode,
        eta={"collision": 0.3},
        boundary=True,
        connectivity_edges="mst",
        intervention_penalty=0.5,
        disturbance=Disturbance(position=0.01),
    )
    by_kw = CBFShield.for_env(env, **kw)
    by_spec = CBFShield.from_spec(env, ShieldSpec(**kw))
    by_config = CBFShield.from_spec(env.config, ShieldSpec(**kw))  # no env needed
    u, x, v, obs = _random_inputs(env)
    out = by_kw.filter(u, x, v, obs)
    for other in (by_spec, by_config):
        assert [c.name for c in other.constraints] == [c.name for c in by_kw.constraints]
        assert other.intervention_penalty == 0.5
        twin = other.filter(u, x, v, obs)
        assert torch.equal(twin.action, out.action) and torch.equal(twin.fallback, out.fallback)
    with pytest.raises(TypeError, match="must be a ShieldSpec"):
        CBFShield.from_spec(env, kw)
    with pytest.raises(TypeError, match=r"\['eta'\] are ShieldSpec fields"):
        CBFShield.from_spec(env, ShieldSpec(), eta=0.3)


def test_a_local_team_shield_from_the_config_equals_the_duck_typed_one():
    """`from_spec(config, spec, n_agents=k)`: a team smaller than the config's, as the UAV
    controller needs, without an env."""
    cfg = make_config("lab")
    for k in (1, 2, cfg.n_agents):
        fake = types.SimpleNamespace(
            config=types.SimpleNamespace(**{**cfg.to_dict(), "n_agents": k})
        )
        old = CBFShield.for_env(fake, mode="decentralized")
        new = CBFShield.from_spec(cfg, ShieldSpec(mode="decentralized"), n_agents=k)
        assert new.n_agents == k
        g = torch.Generator().manual_seed(k)
        x = torch.rand(4, k, 2, generator=g, dtype=torch.float64) * 0.5 + torch.arange(k).view(
            1, k, 1
        )
        v, u = torch.zeros_like(x), torch.randn(4, k, 2, generator=g, dtype=torch.float64)
        obs = torch.full((4, cfg.n_obstacles, 2), 50.0, dtype=torch.float64)
        assert torch.equal(new.filter(u, x, v, obs).action, old.filter(u, x, v, obs).action)


def test_shielded_env_wraps_the_env():
    env = CoverageEnv(num_envs=2, seed=0)
    out = shielded_env(env, ShieldSpec(connectivity_edges="mst"))
    assert isinstance(out, TransformedEnv) and out.base_env is env
    conn = [c for c in out.transform.constraints if isinstance(c, ConnectivityBuilder)]
    assert conn[0].edges == "mst"
    assert out.rollout(2)["next", "agents", "action_safe"].shape == (2, 2, 4, 2)


# ------------------------------------------------------------------- every call site
@pytest.fixture
def spies(monkeypatch):
    """Record the specs `shielded_env` and `CBFShield.from_spec` are called with."""
    seen = {"env": [], "shield": []}
    real_env, real_spec = shield_pkg.shielded_env, CBFShield.from_spec.__func__

    def env_spy(env, spec, **keys):
        seen["env"].append(spec)
        return real_env(env, spec, **keys)

    def spec_spy(cls, env, spec, **kwargs):
        seen["shield"].append((spec, kwargs))
        return real_spec(cls, env, spec, **kwargs)

    monkeypatch.setattr(shield_pkg, "shielded_env", env_spy)
    for module in ("safe_coverage.experiments.table", "safe_coverage.policies.lookahead"):
        monkeypatch.setattr(f"{module}.shielded_env", env_spy)  # imported by name there
    monkeypatch.setattr(CBFShield, "from_spec", classmethod(spec_spy))
    return seen


def test_the_command_line_builds_its_shielded_env_with_the_builder(spies, tmp_path):
    from safe_coverage.cli import main

    assert (
        main(
            [
                "rollout",
                "--policy",
                "greedy",
                "--shield",
                "decentralized",
                "--connectivity-edges",
                "all",
                "--episodes",
                "1",
                "--max-steps",
                "2",
                "--out",
                str(tmp_path / "r"),
                "--quiet",
            ]
        )
        == 0
    )
    assert spies["env"] == [ShieldSpec(mode="decentralized", connectivity_edges="all")]


def test_training_builds_its_shielded_env_from_the_configs_spec(spies):
    from safe_coverage.training import load_config
    from safe_coverage.training.trainer import make_env

    cfg = load_config(
        "fast", {"num_envs": 2, "intervention_penalty": 0.25, "shield_options": {"eta": 0.7}}
    )
    env = make_env(cfg)
    assert spies["env"] == [cfg.shield_spec()]
    assert (cfg.shield_spec().mode, cfg.shield_spec().backend) == (
        cfg.shield_mode,
        cfg.shield_backend,
    )
    assert env.transform.intervention_penalty == 0.25 and env.transform.constraints[0].eta == 0.7
    with pytest.raises(
        ValueError, match=r"TrainConfig.shield_options: unknown key\(s\) \['mode'\]"
    ):
        load_config("fast", {"shield_options": {"mode": "joint"}})  # that is shield_mode


def test_the_table_builds_its_shielded_rows_with_the_builder(spies, monkeypatch):
    from safe_coverage.experiments import table
    from safe_coverage.policies.factory import controller_shield

    monkeypatch.setattr(table, "run_episodes", lambda env, policy: ({}, None))
    table.rollout_cell("greedy+shield", "a", episodes=1)
    assert spies["env"] == [ShieldSpec(**controller_shield())]
    table.rollout_cell("greedy", "a", episodes=1)
    assert len(spies["env"]) == 1  # unshielded: no shield


def test_the_planner_simulates_behind_the_builders_env(spies):
    from safe_coverage.policies.lookahead import LookaheadPlanner

    cfg = make_config("a")
    planner = LookaheadPlanner(cfg, horizon=1, replan_every=1, shield_options={"mode": "joint"})
    assert planner.shield_spec == ShieldSpec(mode="joint")
    assert [s for s, _ in spies["shield"]] == [planner.shield_spec]  # checked when built
    planner(CoverageEnv(cfg, num_envs=1, seed=0).reset())
    assert spies["env"] == [planner.shield_spec]
    spec = ShieldSpec(connectivity_edges="mst")
    assert LookaheadPlanner(cfg, horizon=1, shield_options=spec).shield_spec is spec


def test_the_uav_controller_builds_its_shield_from_a_spec_and_the_config(spies):
    from safe_coverage.algorithms import MADDPG
    from safe_coverage.deploy import UAVController
    from safe_coverage.training import TrainConfig
    from safe_coverage.training.trainer import make_env

    tcfg = TrainConfig(algo="maddpg", scenario="lab", hidden=8, progress_bar=False)
    policy = MADDPG.build(make_env(tcfg, num_envs=1), tcfg).policy
    cfg = make_config("lab")
    ctrl = UAVController(policy, 0, config=cfg, shield_options={"eta": 0.4})
    assert ctrl.shield_spec == ShieldSpec(mode="decentralized", eta=0.4)
    spec, kwargs = spies["shield"][-1]
    assert spec == ctrl.shield_spec and kwargs == {"n_agents": cfg.n_agents}
    assert ctrl.shield(2).n_agents == 2 and spies["shield"][-1][1] == {"n_agents": 2}

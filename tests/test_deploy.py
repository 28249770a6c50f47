"""Deployment: one UAV's actor, its local observation, the per-UAV controller, export,
and the closed loop of four controllers on the ``lab`` scenario."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv

from safe_coverage.algorithms import IQL, MADDPG
from safe_coverage.deploy import (
    AgentActor,
    DecentralizedTeam,
    UAVController,
    export_actor,
    load_exported_actor,
    local_information,
    local_observation,
    other_agents,
)
from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.evaluation import episode_metrics
from safe_coverage.shield import CBFShield
from safe_coverage.training import (
    TrainConfig,
    Trainer,
    load_checkpoint,
    load_config,
    make_env,
    save_checkpoint,
)

G = "agents"


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def build_policy(
    scenario: str = "lab",
    *,
    share_params: bool = False,
    output: str = "velocity",
    scale: float = 5.0,
    seed: int = 0,
    **env_overrides,
):
    """A small untrained MADDPG policy; ``scale`` enlarges the last layer so the actions
    are decisive (saturated, different per agent) and the shield has work to do."""
    cfg = TrainConfig(
        scenario=scenario,
        hidden=32,
        share_params=share_params,
        actor_output=output,
        progress_bar=False,
        seed=seed,
        env_overrides=env_overrides,
    )
    torch.manual_seed(seed)
    env = make_env(cfg, num_envs=1, seed=0)
    parts = MADDPG.build(env, cfg)
    with torch.no_grad():
        for key, p in parts.policy[0].module.params.flatten_keys(".").items():
            if key.startswith("4."):
                p.mul_(scale)
    return parts.policy, make_config(scenario, **env_overrides)


def random_state(env: CoverageEnv, gen: torch.Generator, spread: float) -> None:
    """Random positions in a box of side ``spread`` and random velocities (any safety)."""
    cfg = env.config
    B, N = env.batch_size[0], cfg.n_agents
    pos = torch.rand(B, N, 2, generator=gen) * spread
    vel = (torch.rand(B, N, 2, generator=gen) * 2 - 1) * cfg.v_max / 1.5
    cov = torch.rand(B, cfg.n_pois, generator=gen) * 2 * cfg.coverage_target
    env.set_state(position=pos, velocity=vel, coverage=cov)


# ----------------------------------------------------------------------------- actor
@pytest.mark.parametrize("share_params", [False, True])
@pytest.mark.parametrize("output", ["velocity", "acceleration"])
def test_agent_actor_reproduces_the_policy_per_agent(share_params, output):
    policy, cfg = build_policy(share_params=share_params, output=output)
    env = CoverageEnv(cfg, num_envs=16, seed=1)
    td = env.reset()
    random_state(env, torch.Generator().manual_seed(0), cfg.area_size)
    td = env.set_state()
    with torch.no_grad():
        ref = policy(td.clone())[G, "action"]
        actors = [AgentActor.from_policy(policy, i, cfg) for i in range(cfg.n_agents)]
        for i, actor in enumerate(actors):
            u = actor(td[G, "observation"][:, i], td[G, "velocity"][:, i])
            assert u.shape == (16, 2)
            torch.testing.assert_close(u, ref[:, i], atol=1e-6, rtol=0)
            assert actor.spec.agent == i and actor.spec.output == output
        # with per-agent parameters agent 0's weights do not act like agent 1's
        u01 = actors[0](td[G, "observation"][:, 1], td[G, "velocity"][:, 1])
        same = torch.allclose(u01, ref[:, 1], atol=1e-6)
        assert same == share_params


def test_agent_actor_rejects_other_policies():
    policy, cfg = build_policy()
    with pytest.raises(ValueError, match="agent=4"):
        AgentActor.from_policy(policy, 4)
    with pytest.raises(ValueError, match="inputs"):
        AgentActor.from_policy(policy, 0, make_config("a"))
    icfg = TrainConfig(algo="iql", scenario="lab", hidden=16, progress_bar=False)
    ienv = make_env(icfg, num_envs=1, seed=0)
    with pytest.raises(ValueError, match="MultiAgentMLP|TanhModule"):
        AgentActor.from_policy(IQL.build(ienv, icfg).policy, 0)


# ------------------------------------------------------------------ local observation
@pytest.mark.parametrize(
    "scenario,overrides",
    [
        ("lab", {}),
        ("lab", {"observation_frame": "relative", "poi_order": "nearest"}),
        ("c", {"observation_frame": "relative", "poi_order": "nearest"}),
        ("c", {"normalize_observations": False}),
        ("a", {"observe_agent_id": True, "observation_frame": "relative", "poi_order": "nearest"}),
    ],
)
def test_local_observation_is_the_envs_observation(scenario, overrides):
    """From local information alone, bit for bit, including split teams and hidden obstacles."""
    cfg = make_config(scenario, **overrides)
    env = CoverageEnv(cfg, num_envs=24, seed=2)
    env.reset()
    gen = torch.Generator().manual_seed(3)
    n_split = 0
    for spread in (0.5 * cfg.comm_radius, 1.5 * cfg.comm_radius, cfg.area_size):
        random_state(env, gen, spread)
        td = env.set_state()
        for b in range(td.shape[0]):
            s = td[b]
            for i in range(cfg.n_agents):
                info = local_information(
                    cfg,
                    i,
                    s[G, "position"],
                    s[G, "velocity"],
                    s["obstacle_position"],
                    s["poi_position"],
                    s["poi_coverage"],
                )
                known = torch.isfinite(info.neighbour_positions).all(-1)
                n_split += int((~known).any())
                obs = local_observation(
                    cfg,
                    i,
                    info.own_position,
                    info.own_velocity,
                    info.neighbour_positions,
                    info.neighbour_velocities,
                    known,
                    info.obstacles,
                    info.poi_positions,
                    info.poi_remaining,
                )
                assert torch.equal(obs, s[G, "observation"][i]), (spread, b, i)
    assert n_split > 0, "no state with an unknown neighbour was tested"


# ------------------------------------------------------------------------- controller
def lab_controllers(policy, cfg, backend="torch"):
    return [UAVController(policy, i, config=cfg, backend=backend) for i in range(cfg.n_agents)]


def test_bad_shield_options_are_refused_when_the_controller_is_built():
    """Not at the first step in flight: an unknown key, a bad value, a bad backend."""
    policy, cfg = build_policy()
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['bogus'\]; accepted: .*'eta'"):
        UAVController(policy, 0, config=cfg, shield_options={"bogus": 1})
    with pytest.raises(ValueError, match="shield_options=.*refused"):
        UAVController(policy, 0, config=cfg, shield_options={"connectivity_edges": "some"})
    with pytest.raises(ValueError, match="backend='nope' refused"):
        UAVController(policy, 0, config=cfg, backend="nope")


def test_controller_step_outputs_and_input_errors():
    policy, cfg = build_policy()
    ctrl = UAVController(policy, 2, config=cfg)
    env = CoverageEnv(cfg, seed=0)
    s = env.reset()[0]
    info = local_information(
        cfg,
        2,
        s[G, "position"],
        s[G, "velocity"],
        s["obstacle_position"],
        s["poi_position"],
        s["poi_coverage"],
    )
    out = ctrl.step(**info.as_kwargs())
    assert out.acceleration.shape == (2,) and out.velocity_setpoint.shape == (2,)
    assert out.observation.shape == (ctrl.layout.dim,)
    torch.testing.assert_close(out.velocity_setpoint, info.own_velocity + cfg.dt * out.acceleration)
    assert isinstance(out.intervened, bool) and isinstance(out.fallback, bool)
    assert out.info["team"] == [0, 1, 2, 3]
    # plain numpy / lists work and give the same answer
    np_out = ctrl.step(*(np.asarray(v) for v in info.as_kwargs().values()))
    torch.testing.assert_close(np_out.acceleration, out.acceleration)
    kw = info.as_kwargs()
    with pytest.raises(ValueError, match=r"neighbour_positions must have shape \(3, 2\)"):
        ctrl.step(**{**kw, "neighbour_positions": torch.zeros(4, 2)})
    with pytest.raises(ValueError, match=r"poi_remaining must have shape \(10,\)"):
        ctrl.step(**{**kw, "poi_remaining": torch.zeros(9)})
    with pytest.raises(ValueError, match=r"obstacles must have shape \(0, 2\)"):
        ctrl.step(**{**kw, "obstacles": torch.zeros(1, 2)})
    with pytest.raises(ValueError, match="own_velocity contains NaN"):
        ctrl.step(**{**kw, "own_velocity": torch.tensor([float("nan"), 0.0])})
    with pytest.raises(TypeError, match="own_position is not a numeric array"):
        ctrl.step(**{**kw, "own_position": "here"})
    nbr = kw["neighbour_positions"].clone()
    nbr[1] = float("nan")
    with pytest.raises(ValueError, match=r"agent\(s\) \[1\] as known"):
        ctrl.step(
            **{**kw, "neighbour_positions": nbr}, neighbour_known=torch.ones(3, dtype=torch.bool)
        )
    with pytest.raises(ValueError, match="agent=4"):
        UAVController(policy, 4, config=cfg)
    with pytest.raises(ValueError, match="config"):
        UAVController(policy, 0)


def test_isolated_uav_stops_safely_on_its_own():
    """A UAV that hears nobody shields alone (a local team of one) and keeps its bounds."""
    policy, cfg = build_policy()
    ctrl = UAVController(policy, 0, config=cfg)
    nan = torch.full((3, 2), float("nan"))
    v = torch.tensor([0.15, -0.1])
    out = ctrl.step(
        torch.tensor([2.0, 2.0]), v, nan, nan, None, torch.rand(10, 2) * 4, torch.full((10,), 4.0)
    )
    assert out.info["team"] == [0]
    assert float(out.velocity_setpoint.norm()) <= cfg.v_max * (1 + 1e-6)
    assert float(out.acceleration.norm()) <= cfg.u_max * (1 + 1e-6)
    # its observation says: nobody known
    parts = ctrl.layout.split(out.observation)
    assert not parts["other_known"].any() and not parts["other_position"].any()


def test_controller_from_a_checkpoint_path(tmp_path):
    tiny = {
        "num_envs": 2,
        "hidden": 32,
        "scenario": "lab",
        "share_params": False,
        "progress_bar": False,
        "logdir": str(tmp_path / "run"),
        "shield_backend": "torch",
    }
    trainer = Trainer(load_config("fast", tiny))
    path = trainer.save("last.pt")
    env_cfg = trainer.env_config
    env = CoverageEnv(env_cfg, seed=4)
    s = env.reset()[0]
    for i in (0, 3):
        info = local_information(
            env_cfg,
            i,
            s[G, "position"],
            s[G, "velocity"],
            s["obstacle_position"],
            s["poi_position"],
            s["poi_coverage"],
        )
        from_path = UAVController(path, i)
        direct = UAVController(trainer.parts.policy, i, config=env_cfg, backend="torch")
        assert from_path.config == env_cfg and from_path.backend == "torch"
        a, b = from_path.step(**info.as_kwargs()), direct.step(**info.as_kwargs())
        torch.testing.assert_close(a.nominal, b.nominal, atol=0, rtol=0)
        torch.testing.assert_close(a.acceleration, b.acceleration, atol=0, rtol=0)
    with pytest.raises(FileNotFoundError):
        load_exported_actor(tmp_path / "missing.pt2")
    # a checkpoint whose stored env config no longer matches its scenario preset warns
    data = load_checkpoint(path)
    data["env_config"]["comm_radius"] = 2.0
    stale = save_checkpoint(tmp_path / "stale.pt", data)
    with pytest.warns(UserWarning, match="comm_radius"):
        UAVController(stale, 0)


# ------------------------------------------------------------------------------ export
@pytest.mark.parametrize("fmt", ["export", "torchscript"])
def test_export_roundtrip_gives_the_same_actions(fmt, tmp_path):
    policy, cfg = build_policy(share_params=False)
    actor = AgentActor.from_policy(policy, 1, cfg)
    path = export_actor(actor, tmp_path / f"uav1.{fmt}", config=cfg, format=fmt)
    loaded = load_exported_actor(path)
    assert loaded.format == fmt and loaded.spec == actor.spec
    assert loaded.config() == cfg
    assert loaded.metadata["layout"]["poi"] == [16, 46]  # lab: 2+2+0+6+6, then 3M = 30
    gen = torch.Generator().manual_seed(0)
    for b in (1, 5, 64):
        o = torch.randn(b, actor.spec.obs_dim, generator=gen)
        v = torch.randn(b, 2, generator=gen) * 0.1
        with torch.no_grad():
            torch.testing.assert_close(loaded(o, v), actor(o, v), atol=1e-6, rtol=0)
    # a controller built from the file alone acts like the one built from the policy
    env = CoverageEnv(cfg, seed=5)
    s = env.reset()[0]
    info = local_information(
        cfg,
        1,
        s[G, "position"],
        s[G, "velocity"],
        s["obstacle_position"],
        s["poi_position"],
        s["poi_coverage"],
    ).as_kwargs()
    a = UAVController(path, 1, backend="torch").step(**info)
    b = UAVController(policy, 1, config=cfg, backend="torch").step(**info)
    torch.testing.assert_close(a.acceleration, b.acceleration, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="per-agent weights"):
        UAVController(path, 0)
    # the shield options stored with the actor rebuild the training shield
    opts = {"connectivity_edges": "mst"}
    path2 = export_actor(actor, tmp_path / f"uav1_mst.{fmt}", config=cfg, shield_options=opts, format=fmt)
    ctrl = UAVController(path2, 1, backend="torch")
    assert ctrl.shield_options == opts
    assert ctrl.shield(4).constraints[1].edges == "mst"
    assert UAVController(path, 1, backend="torch").shield(4).constraints[1].edges == "critical"


def test_export_rejects_bad_input(tmp_path):
    policy, cfg = build_policy()
    actor = AgentActor.from_policy(policy, 0, cfg)
    with pytest.raises(ValueError, match="format='onnx'"):
        export_actor(actor, tmp_path / "a", format="onnx")
    junk = tmp_path / "junk.pt2"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not an export_actor file"):
        load_exported_actor(junk)


# ------------------------------------------------------------------------- closed loop
EPISODES = 3  # one env per episode, different layouts (env seed 0)


def test_four_controllers_fly_the_lab_scenario_safely():
    """Four controllers, each on its own local information, fly full ``lab`` episodes.

    Checked at every step: the observation each controller built is the env's; the
    executed actions equal the team-level decentralized shield's; every exact barrier
    condition holds jointly; no collision; velocity setpoints within v_max; and, measured
    (decentralized mode does not guarantee it), the team stays connected. The same
    policy behind the centralized joint shield flies the same layouts for comparison.
    """
    policy, cfg = build_policy("lab", scale=5.0)
    team = DecentralizedTeam(lab_controllers(policy, cfg))
    env = CoverageEnv(cfg, num_envs=EPISODES, seed=0)
    with torch.no_grad():
        td = env.rollout(cfg.max_steps, team, break_when_any_done=False)
    assert td.shape == (EPISODES, cfg.max_steps)
    x, v, u = td[G, "position"], td[G, "velocity"], td[G, "action"]
    assert torch.equal(td[G, "local_observation"], td[G, "observation"])
    dec_ref = CBFShield.for_env(env, mode="decentralized", backend="torch")
    ref = dec_ref.filter(td[G, "nominal_action"], x, v, td["obstacle_position"])
    assert torch.equal(ref.action, u)
    assert torch.equal(ref.intervened, td[G, "shield_intervened"])
    viol, _ = dec_ref.violations(u, x, v, td["obstacle_position"])
    # exact in float64; the actions are float32 (the env's dtype), whose rounding moves a
    # barrier by ~1e-7 (m^2), which the shield's float32 unsafe_tol (1e-4) absorbs
    assert float(viol.max()) <= 1e-6
    assert not bool(td["next", "collision"].any())
    assert float(td[G, "velocity_setpoint"].norm(dim=-1).max()) <= cfg.v_max * (1 + 1e-6)
    assert float(td["next", G, "velocity"].norm(dim=-1).max()) <= cfg.v_max * (1 + 1e-6)
    # measured on the true positions, not guaranteed (docs/deployment.md); deterministic
    # for these layouts
    assert bool(td["next", "connected"].all())
    assert float(td[G, "shield_intervened"].float().mean()) > 0.05, "the shield never acted"

    jenv = TransformedEnv(
        CoverageEnv(cfg, num_envs=EPISODES, seed=0),
        CBFShield.for_env(env, mode="joint", backend="torch"),
    )
    with torch.no_grad():
        tdj = jenv.rollout(cfg.max_steps, policy, break_when_any_done=False)
    assert torch.equal(tdj[:, 0][G, "position"], x[:, 0])  # the same layouts
    assert not bool(tdj["next", "collision"].any()) and bool(tdj["next", "connected"].all())
    keys = (
        "coverage_rate",
        "connectivity_episode",
        "collision_episode",
        "shield_intervention_rate",
        "shield_correction",
    )
    for mode, rollout in (("decentralized controllers", td), ("joint shield", tdj)):
        m = episode_metrics(rollout, cfg.coverage_target)
        print(f"lab, {EPISODES} episodes, {mode}:", {k: round(float(m[k].mean()), 4) for k in keys})


def test_other_agents_slots():
    assert other_agents(4, 0) == [1, 2, 3]
    assert other_agents(3, 2) == [0, 1]

"""The algorithm registry, shielded MAPPO / IPPO and the warm start (init_policy_from)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_coverage.algorithms import (
    ALGORITHMS,
    IPPO,
    MADDPG,
    MAPPO,
    MARLSP,
    algorithm_names,
    get_algorithm,
    register_algorithm,
)
from safe_coverage.algorithms.ppo import LOG_PROB_KEY
from safe_coverage.training import (
    TrainConfigError,
    Trainer,
    load_checkpoint,
    load_config,
    load_trained,
)
from safe_coverage.training.trainer import SAFE_KEY

PPO_TINY = {
    "num_envs": 8, "frames_per_batch": 128, "total_frames": 256, "minibatch_size": 64,
    "ppo_epochs": 2, "hidden": 32, "eval_every_frames": 256, "eval_episodes": 2,
    "checkpoint_every_frames": 128, "progress_bar": False, "env_overrides": {"max_steps": 16},
    "collector": "sync", "shield_backend": "torch",
}


def ppo_tiny(algo: str, tmp_path, **kw):
    tiny = dict(PPO_TINY)
    if kw.get("ppo_shield") is False:  # an unshielded run reads no shield field
        tiny.pop("shield_backend")
    return load_config("ppo", {**tiny, "algo": algo, "logdir": str(tmp_path / algo), **kw})


def collecting(trainer: Trainer) -> list:
    """Spy on the trainer's ``process_batch``: a copy of every collected batch."""
    collected = []
    orig = trainer.process_batch

    def spy(batch):
        collected.append(batch.clone())
        return orig(batch)

    trainer.process_batch = spy
    return collected


def fixed_inputs(trainer: Trainer, n: int = 5) -> TensorDict:
    g = torch.Generator().manual_seed(3)
    obs_dim = trainer.env.full_observation_spec_unbatched["agents", "observation"].shape[-1]
    return TensorDict({"agents": TensorDict({
        "observation": torch.rand(n, 4, obs_dim, generator=g),
        "velocity": torch.rand(n, 4, 2, generator=g) - 0.5}, batch_size=[n, 4])}, batch_size=[n])


def act(policy, inputs: TensorDict) -> torch.Tensor:
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(inputs.clone())["agents", "action"]


# ------------------------------------------------------------------------------ registry
def test_unknown_algorithm_lists_the_registered_names():
    with pytest.raises(ValueError, match="available: .*'mappo'.*'marlsp'"):
        get_algorithm("ppo")
    with pytest.raises(TrainConfigError, match=r"TrainConfig.algo='ppo'.*'ippo'.*'mappo'"):
        load_config("fast", {"algo": "ppo"})
    assert {"marlsp", "maddpg", "iql", "mappo", "ippo"} <= set(algorithm_names())


def test_a_registered_algorithm_is_accepted_by_train_config(monkeypatch):
    monkeypatch.setattr("safe_coverage.algorithms.base.ALGORITHMS", dict(ALGORITHMS))

    @register_algorithm
    class TD3Like(MADDPG):
        name = "td3-like"

    cfg = load_config("fast", {"algo": "td3-like"})
    assert cfg.algo == "td3-like" and get_algorithm("td3-like") is TD3Like
    assert "td3-like" in algorithm_names()
    with pytest.raises(ValueError, match="already"):
        register_algorithm(type("Other", (MADDPG,), {"name": "td3-like"}))
    with pytest.raises(ValueError, match="Algorithm subclass"):
        register_algorithm(object)


def test_capability_flags():
    assert MARLSP.uses_shield and not MADDPG.uses_shield and MARLSP.has_centralized_critic()
    assert MAPPO.on_policy() and IPPO.on_policy() and not MARLSP.on_policy()
    assert MAPPO.has_centralized_critic() and not IPPO.has_centralized_critic()
    for cls in (MAPPO, IPPO):
        assert cls.supports_continuous_actions() and not cls.supports_discrete_actions()
    assert not get_algorithm("iql").supports_continuous_actions()


def test_ppo_config_is_validated(tmp_path):
    with pytest.raises(TrainConfigError, match="minibatch_size.*frames_per_batch"):
        ppo_tiny("mappo", tmp_path, minibatch_size=256)
    with pytest.raises(TrainConfigError, match="critic_input='local'.*ippo"):
        ppo_tiny("mappo", tmp_path, critic_input="local")
    with pytest.raises(TrainConfigError, match="critic_input='state'.*mappo"):
        ppo_tiny("ippo", tmp_path, critic_input="state")
    for name, value in (("clip_epsilon", 0.0), ("gae_lambda", 1.5), ("entropy_coef", -1.0),
                        ("ppo_epochs", 0)):
        with pytest.raises(TrainConfigError, match=f"TrainConfig.{name}"):
            ppo_tiny("mappo", tmp_path, **{name: value})


# ------------------------------------------------------------------------------ MAPPO / IPPO
@pytest.mark.parametrize("algo,critic_input", [("mappo", "observations"), ("mappo", "state"),
                                               ("ippo", "local")])
def test_ppo_tiny_run_is_shielded_safe_and_changes_the_policy(algo, critic_input, tmp_path):
    cfg = ppo_tiny(algo, tmp_path, critic_input=critic_input)
    tr = Trainer(cfg)
    collected = collecting(tr)
    inputs = fixed_inputs(tr)
    before = act(tr.parts.policy, inputs)
    out = tr.train()
    assert out["counters"]["frames"] == 256 and len(collected) == 2
    # 2 batches x 2 epochs x (128 // 64) minibatches
    assert out["counters"]["updates"] == 8
    last = out["last"]
    assert all(torch.isfinite(torch.tensor(v)) for k, v in last.items() if k.startswith("loss/"))
    assert {"loss/loss_objective", "loss/loss_critic", "loss/kl_approx"} <= set(last)
    assert not torch.allclose(act(tr.parts.policy, inputs), before)
    for batch in collected:  # the shield acted on every step: safe and connected throughout
        assert SAFE_KEY in batch.keys(include_nested=True)
        assert batch["next", "agents", "shield_intervened"].any()
        assert not batch["next", "collision"].any() and batch["next", "connected"].all()
    # on-policy: the buffer holds the last batch only
    assert len(tr.buffer) == cfg.frames_per_batch


def test_ppo_critic_loss_falls_on_the_collected_batch(tmp_path):
    tr = Trainer(ppo_tiny("mappo", tmp_path, total_frames=128, lr_critic=3e-3))
    tr.train()
    data = tr.buffer[:]
    loss = tr.parts.loss
    opt = torch.optim.Adam(loss.critic_network_params.flatten_keys().values(), lr=3e-3)
    first = float(loss(data.clone())["loss_critic"].detach())
    for _ in range(40):
        out = loss(data.clone())
        opt.zero_grad()
        out["loss_critic"].backward()
        opt.step()
    assert float(loss(data.clone())["loss_critic"].detach()) < 0.5 * first


def test_ppo_ratio_uses_the_nominal_actions_log_prob(tmp_path):
    """The stored log-probability is the sampled nominal action's; the loss's ratio reads
    ("agents", "action") = that nominal action, so before any update it is exactly 1,
    while the safe action the shield executed would give another ratio."""
    tr = Trainer(ppo_tiny("mappo", tmp_path, sigma_init=0.5))
    collected = collecting(tr)
    collector = tr.make_collector(128)
    try:
        tr.algorithm.store(tr.buffer, tr.process_batch(next(iter(collector))))
    finally:
        collector.shutdown()
    batch, data = collected[0], tr.buffer[:]
    nominal = batch["agents", "action"].reshape(data["agents", "action"].shape)
    safe = batch[SAFE_KEY].reshape(nominal.shape)
    assert torch.equal(data["agents", "action"], nominal)
    assert (safe - nominal).norm(dim=-1).max() > 1e-2  # the shield changed some actions
    actor = tr.parts.exploration_policy
    with torch.no_grad():
        dist = actor.get_dist(data.clone())
        torch.testing.assert_close(dist.log_prob(nominal), data[LOG_PROB_KEY])
        assert not torch.allclose(dist.log_prob(safe), data[LOG_PROB_KEY])
        out = tr.parts.loss(data.clone())
        assert abs(float(out["kl_approx"])) < 1e-6 and float(out["clip_fraction"]) == 0.0
        swapped = data.clone()
        swapped["agents", "action"] = safe
        assert abs(float(tr.parts.loss(swapped)["kl_approx"])) > 1e-3


def test_ppo_deterministic_policy_is_the_gaussian_mean(tmp_path):
    tr = Trainer(ppo_tiny("ippo", tmp_path, actor_output="acceleration"))
    inputs = fixed_inputs(tr)
    with torch.no_grad():
        loc = tr.parts.exploration_policy.get_dist(inputs.clone()).mean
    torch.testing.assert_close(act(tr.parts.policy, inputs), loc)
    # the env's action bounds: a tanh mean stays inside them
    assert act(tr.parts.policy, inputs).abs().max() <= tr.env_config.u_max


def test_ppo_save_resume_and_load_trained(tmp_path):
    Trainer(ppo_tiny("mappo", tmp_path, total_frames=128)).train()
    ck1 = load_checkpoint(tmp_path / "mappo" / "checkpoints" / "last.pt")
    tr = Trainer(ppo_tiny("mappo", tmp_path, total_frames=256))
    c = tr.train(resume=True)["counters"]
    assert c["frames"] == 256 and c["iterations"] == ck1["counters"]["iterations"] + 1
    assert c["updates"] == ck1["counters"]["updates"] + 4
    scale = tr.parts.exploration_module.state_independent_scale
    assert not torch.equal(scale.detach(), ck1["exploration"]["state_independent_scale"])
    trained = load_trained(tmp_path / "mappo" / "checkpoints" / "final.pt")
    inputs = fixed_inputs(tr)
    torch.testing.assert_close(act(trained.policy, inputs), act(tr.parts.policy, inputs))
    assert trained.config.algo == "mappo"
    env = trained.make_env(num_envs=2, seed=1)
    assert type(env.transform).__name__ == "CBFShield"  # evaluated behind the shield too


def test_ppo_runs_unshielded_on_request(tmp_path):
    from torchrl.envs import TransformedEnv

    tr = Trainer(ppo_tiny("ippo", tmp_path, ppo_shield=False, total_frames=128))
    assert not isinstance(tr.env, TransformedEnv)
    tr.train()


# ------------------------------------------------------------------------------ warm start
def test_init_policy_from_loads_the_policy_weights(tmp_path):
    src = tmp_path / "src"
    cfg = load_config("fast", {"algo": "maddpg", "hidden": 32, "num_envs": 4,
                               "frames_per_batch": 64, "total_frames": 64,
                               "init_random_frames": 0, "batch_size": 32, "eval_episodes": 2,
                               "progress_bar": False, "logdir": str(src),
                               "env_overrides": {"max_steps": 16}})
    Trainer(cfg).train()
    ck = src / "checkpoints" / "final.pt"
    # a MADDPG policy warm-starts MAPPO's mean (the same actor modules)
    warm = Trainer(ppo_tiny("mappo", tmp_path, init_policy_from=str(ck), seed=5))
    cold = Trainer(ppo_tiny("mappo", tmp_path, seed=5))
    inputs = fixed_inputs(warm)
    source = load_trained(ck).policy
    torch.testing.assert_close(act(warm.parts.policy, inputs), act(source, inputs))
    assert not torch.allclose(act(cold.parts.policy, inputs), act(source, inputs))
    with pytest.raises(TrainConfigError, match=r"TrainConfig.init_policy_from=.*does not fit.*'hidden': 32"):
        Trainer(ppo_tiny("mappo", tmp_path, hidden=48, init_policy_from=str(ck)))
    with pytest.raises(TrainConfigError, match="TrainConfig.init_policy_from=.*does not exist"):
        Trainer(ppo_tiny("mappo", tmp_path, init_policy_from=str(tmp_path / "missing.pt")))


def test_cli_trains_and_ships_mappo_and_the_uav_controller_runs_it(tmp_path):
    import json

    from safe_coverage.cli import main
    from safe_coverage.deploy import UAVController

    logdir = tmp_path / "cli"
    items = [f"{k}={v}" for k, v in PPO_TINY.items() if k not in ("env_overrides", "total_frames")]
    assert main(["train", "--algo", "mappo", "--preset", "ppo", "--scenario", "a", "--logdir",
                 str(logdir), "--quiet", "--set", *items, "total_frames=128",
                 "env.max_steps=16"]) == 0
    ship = tmp_path / "ship"
    assert main(["ship", str(logdir), "--out", str(ship), "--episodes", "2", "--quiet"]) == 0
    prov = json.loads((ship / "mappo_a.json").read_text())
    assert prov["algo"] == "mappo" and prov["frames"] == 128
    assert prov["eval_2_episodes_seed0"]["collision"]["mean"] == 0.0
    ctrl = UAVController(ship / "mappo_a.pt", agent=1)
    env = load_trained(ship / "mappo_a.pt").make_env(num_envs=1, seed=0)
    td = env.reset()
    out = ctrl.step(td["agents", "position"][0, 1], td["agents", "velocity"][0, 1],
                    td["agents", "position"][0, [0, 2, 3]], td["agents", "velocity"][0, [0, 2, 3]],
                    None, td["poi_position"][0], 4.0 - td["poi_coverage"][0])
    assert out.acceleration.shape == (2,) and torch.isfinite(out.acceleration).all()

from __future__ import annotations

import json

import pytest
import torch

from safe_coverage import CoverageEnv
from safe_coverage.cli import main
from safe_coverage.training import (
    CheckpointError,
    TrainConfig,
    TrainConfigError,
    Trainer,
    load_checkpoint,
    load_config,
    make_env,
    parse_override_items,
)
from safe_coverage.training.trainer import SAFE_KEY

TINY = {
    "num_envs": 4, "frames_per_batch": 64, "total_frames": 256, "init_random_frames": 64,
    "batch_size": 32, "updates_per_batch": 2, "hidden": 32, "buffer_size": 2048,
    "eval_every_frames": 256, "eval_episodes": 2, "checkpoint_every_frames": 128,
    "progress_bar": False, "env_overrides": {"max_steps": 20}, "collector": "sync",
}


def tiny(algo: str, tmp_path, **kw):
    return load_config("fast", {**TINY, "algo": algo, "logdir": str(tmp_path / algo), **kw})


def train_collecting(cfg):
    """Train ``cfg``; return the trainer and a copy of every collected batch."""
    tr = Trainer(cfg)
    collected = []
    orig = tr.process_batch

    def spy(batch):
        collected.append(batch.clone())
        return orig(batch)

    tr.process_batch = spy
    tr.train()
    return tr, collected


@pytest.mark.parametrize("algo", ["maddpg", "iql", "marlsp"])
def test_tiny_run_finite_losses_logs_and_checkpoint(algo, tmp_path):
    cfg = tiny(algo, tmp_path)
    out = Trainer(cfg).train()
    last = out["last"]
    losses = [v for k, v in last.items() if k.startswith("loss/")]
    assert losses and all(torch.isfinite(torch.tensor(losses)))
    assert "eval/coverage_rate" in last and 0 <= last["eval/coverage_rate"] <= 1
    assert out["counters"]["frames"] == 256
    logdir = tmp_path / algo
    assert json.loads((logdir / "config.json").read_text())["train"]["algo"] == algo
    assert list(logdir.rglob("events.out.tfevents*")), "TensorBoard events missing"
    assert list(logdir.rglob("*.csv")), "CSV logs missing"
    ck = load_checkpoint(logdir / "checkpoints" / "final.pt")  # weights_only=True inside
    assert ck["counters"]["frames"] == 256 and ck["config"]["algo"] == algo


def test_shielded_iql_learns_indices_through_the_shield_and_stays_safe(tmp_path):
    """iql_shield: the continuous env behind the shield, discrete indices on top; the
    buffer holds the chosen indices, every step is connected and collision-free, and the
    shipped-style reload rebuilds the same env."""
    from safe_coverage.envs import DiscreteActions
    from safe_coverage.training import make_env
    from safe_coverage.training.loading import load_trained

    cfg = tiny("iql", tmp_path, iql_shield=True)
    tr = Trainer(cfg)
    out = tr.train()
    env = make_env(cfg)
    assert isinstance(env.transform[-1], DiscreteActions)
    assert env.base_env.config.action_type == "continuous"
    batch = tr.buffer.sample()
    assert not batch["agents", "action"].is_floating_point()  # the policy's index, kept
    td = env.rollout(3, tr.parts.exploration_policy, break_when_any_done=False)
    assert not td["agents", "action"].is_floating_point()
    assert td["next", "agents", "action_safe"].shape == (*td["agents", "action"].shape, 2)
    assert out["counters"]["frames"] == 256
    hist = [h for h in out["history"] if "train/connectivity_episode" in h]
    assert hist and all(h["train/connectivity_episode"] == 1 and h["train/collision_episode"] == 0
                        for h in hist)
    trained = load_trained(tmp_path / "iql" / "checkpoints" / "final.pt")
    ev = trained.make_env(num_envs=3, seed=1)
    td = ev.rollout(20, trained.policy, break_when_any_done=False)
    assert bool(td["next", "connected"].all()) and not bool(td["next", "collision"].any())
    # the paper's baseline is unchanged: the discrete env, no shield
    plain = make_env(tiny("iql", tmp_path / "plain"))
    assert plain.config.action_type == "discrete" and not hasattr(plain, "transform")
    # Table I puts no paper values beside it (the paper's IQL is unshielded) and says why
    from safe_coverage.experiments import evaluate_cell, write_table

    cell = evaluate_cell("iql", "a", checkpoint=tmp_path / "iql" / "checkpoints" / "final.pt",
                         episodes=2, seed=3, env_overrides={"max_steps": 20})
    assert not cell.paper_setting and cell.note.endswith(", behind the shield")
    write_table([cell], tmp_path / "table")
    row = json.loads((tmp_path / "table" / "table1.json").read_text())["rows"][0]
    assert row["paper_coverage"] is None and row["connectivity"] == 1.0


@pytest.mark.parametrize("critic_input", ["observations", "state", "local"])
def test_critic_loss_falls_on_fixed_batch(critic_input, tmp_path):
    cfg = tiny("maddpg", tmp_path, total_frames=128, lr_critic=3e-3, critic_input=critic_input)
    tr = Trainer(cfg)
    tr.train()
    batch = tr.buffer.sample()
    p = tr.parts
    first = None
    for _ in range(60):
        loss = p.loss(batch).get("loss_value")
        first = float(loss) if first is None else first
        p.optimizers["critic"].zero_grad()
        loss.backward()
        p.optimizers["critic"].step()
    assert float(p.loss(batch).get("loss_value")) < 0.5 * first


def test_state_critic_reads_the_true_state(tmp_path):
    """critic_input="state": the buffer keeps the state at t and t+1, and the critic's
    value depends on a PoI's coverage (which a nearest-first observation reorders)."""
    from safe_coverage.algorithms.maddpg import STATE_KEYS

    cfg = tiny("marlsp", tmp_path, total_frames=64, critic_input="state",
               env_overrides={"max_steps": 20, "n_obstacles": 2})
    tr = Trainer(cfg)
    tr.train()
    sample = tr.buffer.sample()
    for key in STATE_KEYS:
        key = key if isinstance(key, tuple) else (key,)
        assert key in sample.keys(True) and ("next", *key) in sample.keys(True), key
    critic = tr.parts.loss.value_network
    q = critic(sample.clone())["agents", "state_action_value"]
    assert q.shape == (cfg.batch_size, 4, 1) and torch.isfinite(q).all()
    other = sample.clone()
    other["poi_coverage"] = other["poi_coverage"] + 1.0
    assert not torch.allclose(critic(other)["agents", "state_action_value"], q)
    with pytest.raises(TrainConfigError, match="critic_input"):
        tiny("maddpg", tmp_path, critic_input="global")


def test_marlsp_stores_both_tuples_and_shield_is_active(tmp_path):
    cfg = tiny("marlsp", tmp_path, total_frames=64, critic_actions="both", init_random_frames=64)
    tr, collected = train_collecting(cfg)
    batch = collected[0]
    # the warm-up's random actions went through the shield: it reports on every step
    assert SAFE_KEY in batch.keys(include_nested=True)
    assert batch["next", "agents", "shield_intervened"].any()
    assert not batch["next", "collision"].any() and batch["next", "connected"].all()
    # both tuples of Algorithm 1: each transition twice, nominal then safe action
    n = batch.numel()
    assert len(tr.buffer) == 2 * n
    stored = tr.buffer[:]["agents", "action"]
    nominal = batch["agents", "action"].reshape(n, *batch["agents", "action"].shape[2:])
    safe = batch[SAFE_KEY].reshape(n, *batch[SAFE_KEY].shape[2:])
    assert torch.equal(stored[:n], nominal) and torch.equal(stored[n:], safe)
    assert not torch.equal(nominal, safe)  # the shield changed some random actions


def test_async_collector_trains_through_the_shield(tmp_path):
    """collector="async": the worker's batches are shielded and both tuples reach the buffer."""
    cfg = tiny("marlsp", tmp_path, collector="async", total_frames=192, init_random_frames=64)
    tr, collected = train_collecting(cfg)
    assert tr.counters["frames"] == 192 and len(collected) == 3
    n = collected[0].numel()
    assert len(tr.buffer) == 2 * 3 * n  # the nominal and the safe tuple of every transition
    for b in collected:
        assert b["next", "agents", "shield_intervened"].any()
        assert b["next", "connected"].all() and not b["next", "collision"].any()


def test_async_collector_resumes_counters(tmp_path):
    """--resume with collector="async": counters, weights and the noise scale continue."""
    Trainer(tiny("maddpg", tmp_path, collector="async", total_frames=128)).train()
    ck1 = load_checkpoint(tmp_path / "maddpg" / "checkpoints" / "last.pt")
    tr = Trainer(tiny("maddpg", tmp_path, collector="async", total_frames=256))
    c = tr.train(resume=True)["counters"]
    assert c["frames"] == 256 and c["iterations"] == ck1["counters"]["iterations"] + 2
    assert c["updates"] == ck1["counters"]["updates"] + 2 * tr.cfg.updates_per_batch
    sigma = float(tr.parts.exploration_module.sigma)
    assert sigma < float(ck1["exploration"]["sigma"])  # annealed on from the saved value


def test_async_collector_acts_with_the_trainers_weights(tmp_path):
    """The worker runs the trainer's policy (zero noise: its deterministic actions), and a
    change of the trainer's weights reaches it within two batches."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    cfg = tiny("marlsp", tmp_path, collector="async", sigma_init=0.0, sigma_end=0.0,
               init_random_frames=0)
    tr = Trainer(cfg)
    policy = tr.parts.policy

    def acts_like_policy(batch):
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            obs = batch.select(("agents", "observation"), ("agents", "velocity")).clone()
            act = policy(obs)["agents", "action"]
        return torch.allclose(act, batch["agents", "action"], atol=1e-5)

    collector = tr.make_collector(6 * cfg.frames_per_batch)
    try:
        batches = iter(collector)
        assert acts_like_policy(next(batches))
        with torch.no_grad():
            for q in policy.parameters():
                q.mul_(0.5)
        collector.update_policy_weights_()
        next(batches), next(batches)  # at most these were started with the old weights
        assert acts_like_policy(next(batches))
    finally:
        collector.shutdown()


@pytest.mark.parametrize("algo", ["marlsp", "iql"])
def test_n_step_transitions(algo, tmp_path):
    """n_steps=3: discounted reward sums, the observation k steps on, gamma**k bootstrap,
    cut at episode ends; MARLSP's safe tuple keeps the action executed at t."""
    cfg = tiny(algo, tmp_path, n_steps=3, total_frames=64, init_random_frames=64,
               frames_per_batch=64, env_overrides={"max_steps": 5})
    tr, collected = train_collecting(cfg)
    batch = collected[0]  # [4 envs, 16 steps], episodes of 5 steps
    n = batch.numel()
    stored = tr.buffer[:n]
    g, s = cfg.gamma, cfg.reward_scale
    r = batch["next", "agents", "reward"]
    k = stored["agents", "steps_to_next_obs"].reshape(4, 16, *r.shape[2:])
    done = batch["next", "done"].squeeze(-1)
    assert set(k.unique().tolist()) <= {1, 2, 3} and (k == 3).any() and (k < 3).any()
    kk = k[..., 0, 0]
    rew = stored["next", "agents", "reward"].reshape(r.shape)
    obs = stored["next", "agents", "observation"].reshape(batch["next", "agents", "observation"].shape)
    for e in range(4):
        for t in range(16):
            m = int(kk[e, t])
            # the window stops at the first done or at the end of the batch
            end = t
            while end < t + 2 and end < 15 and not done[e, end]:
                end += 1
            assert m == end - t + 1, (e, t)
            expect = sum(g**i * r[e, t + i] for i in range(m)) * s
            torch.testing.assert_close(rew[e, t], expect)
            torch.testing.assert_close(obs[e, t], batch["next", "agents", "observation"][e, t + m - 1])
    if algo == "marlsp":
        safe = tr.buffer[n:2 * n]["agents", "action"]
        assert torch.equal(safe, batch[SAFE_KEY].reshape(safe.shape))
    # the TD target reads k: changing it changes the loss
    sample = tr.buffer[: 2 * 16]
    base = float(tr.parts.loss(sample.clone()).get("loss_value" if algo == "marlsp" else "loss"))
    sample.set(("agents", "steps_to_next_obs"), sample["agents", "steps_to_next_obs"] * 0 + 50)
    other = float(tr.parts.loss(sample).get("loss_value" if algo == "marlsp" else "loss"))
    assert base != other


def test_time_budget_stops_with_an_evaluation_and_checkpoint(tmp_path):
    cfg = tiny("maddpg", tmp_path, total_frames=100_000, time_budget_s=1e-3)
    out = Trainer(cfg).train()
    assert out["counters"]["frames"] == cfg.frames_per_batch  # stopped after one batch
    assert "eval/coverage_rate" in out["last"]
    assert load_checkpoint(tmp_path / "maddpg" / "checkpoints" / "final.pt")["counters"]["frames"] == 64


def _flat_state(obj) -> list[torch.Tensor]:
    """Every tensor of a (nested) state dict, in a fixed order."""
    if isinstance(obj, torch.Tensor):
        return [obj]
    if isinstance(obj, dict):
        return [t for k in sorted(obj, key=str) for t in _flat_state(obj[k])]
    if isinstance(obj, (list, tuple)):
        return [t for v in obj for t in _flat_state(v)]
    return []


def _assert_same_state(a, b, what):
    ta, tb = _flat_state(a), _flat_state(b)
    assert len(ta) == len(tb) and ta, what
    for x, y in zip(ta, tb):
        assert torch.equal(x, y), what


@pytest.mark.parametrize("algo", ["maddpg", "iql"])
def test_resume_mid_episode_continues_bit_for_bit(algo, tmp_path):
    """256 frames straight == 128 frames, a checkpoint taken mid-episode, --resume, 128
    more: the same weights, critic and targets, optimiser moments, exploration state,
    replay buffer and counters, bit for bit."""
    kw = {"save_replay_buffer": True, "eval_every_frames": 10**9}
    straight = Trainer(tiny(algo, tmp_path / "straight", **kw))
    straight.train()
    Trainer(tiny(algo, tmp_path / "resumed", total_frames=128, **kw)).train()
    ck = load_checkpoint(tmp_path / "resumed" / algo / "checkpoints" / "last.pt")
    assert ck["counters"]["frames"] == 128
    steps = ck["rollout"]["env_state"]["step"]
    assert (steps > 0).all(), "the checkpoint must fall inside the episodes (the hard case)"
    resumed = Trainer(tiny(algo, tmp_path / "resumed", **kw))
    resumed.train(resume=True)
    a, b = straight.parts, resumed.parts
    assert straight.counters == resumed.counters
    _assert_same_state(a.policy.state_dict(), b.policy.state_dict(), "policy")
    _assert_same_state(a.loss.state_dict(), b.loss.state_dict(), "critic and target networks")
    _assert_same_state(a.exploration_module.state_dict(), b.exploration_module.state_dict(),
                       "exploration")
    for name in a.optimizers:
        _assert_same_state(a.optimizers[name].state_dict(), b.optimizers[name].state_dict(),
                           f"optimizer {name}")
    assert len(straight.buffer) == len(resumed.buffer)
    _assert_same_state(straight.buffer[:].to_dict(), resumed.buffer[:].to_dict(), "replay buffer")
    _assert_same_state(Trainer._base(straight.env).get_state().to_dict(),
                       Trainer._base(resumed.env).get_state().to_dict(), "env state")


def test_fresh_trainer_loads_every_part_of_a_checkpoint(tmp_path):
    """``Trainer.load`` restores the weights, critic, targets, optimisers, exploration
    state and counters of a different trainer's checkpoint (not its own)."""
    cfg = tiny("maddpg", tmp_path, total_frames=128)
    src = Trainer(cfg)
    src.train()
    dst = Trainer(tiny("maddpg", tmp_path, total_frames=256, seed=1))
    dst.load(tmp_path / "maddpg" / "checkpoints" / "last.pt")
    assert dst.counters == src.counters
    _assert_same_state(dst.parts.policy.state_dict(), src.parts.policy.state_dict(), "policy")
    _assert_same_state(dst.parts.loss.state_dict(), src.parts.loss.state_dict(), "loss")
    _assert_same_state(dst.parts.exploration_module.state_dict(),
                       src.parts.exploration_module.state_dict(), "exploration")
    for name, opt in src.parts.optimizers.items():
        _assert_same_state(dst.parts.optimizers[name].state_dict(), opt.state_dict(), name)


def test_corrupt_and_mismatched_checkpoints_fail_clearly(tmp_path):
    cfg = tiny("maddpg", tmp_path, total_frames=64)
    Trainer(cfg).train()
    path = tmp_path / "maddpg" / "checkpoints" / "last.pt"
    with pytest.raises(CheckpointError, match="hidden"):
        Trainer(tiny("maddpg", tmp_path, hidden=16)).load(path)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_bad_config_keys_fail_clearly(tmp_path):
    with pytest.raises(TrainConfigError, match="valid keys"):
        load_config("fast", {"batchsize": 3})
    with pytest.raises(TrainConfigError, match="available"):
        load_config("nope")
    with pytest.raises(TrainConfigError, match="critic_actions"):
        load_config("fast", {"critic_actions": "neither"})
    with pytest.raises(TrainConfigError, match="frames_per_batch"):
        load_config("fast", {"num_envs": 3, "frames_per_batch": 64})
    with pytest.raises(TrainConfigError, match="n_steps"):
        load_config("fast", {"n_steps": 0})
    with pytest.raises(TrainConfigError, match="time_budget_s"):
        load_config("fast", {"time_budget_s": -5})
    assert parse_override_items(["batch_size=8", "env.observation_frame=absolute"]) == {
        "batch_size": 8, "env_overrides": {"observation_frame": "absolute"}}
    yaml_file = tmp_path / "mine.yaml"
    yaml_file.write_text("algo: iql\nhidden: 8\n")
    assert load_config(str(yaml_file)).hidden == 8
    with pytest.raises(TrainConfigError, match="shield_options.*accepted.*connectivity_edges"):
        load_config("fast", {"shield_options": {"edge_rule": "mst"}})


def test_shield_options_reach_the_training_and_evaluation_shield():
    from safe_coverage.shield import ConnectivityBuilder
    from safe_coverage.training.trainer import make_env

    over = parse_override_items(["shield.connectivity_edges=mst", "shield.eta=0.8"])
    assert over == {"shield_options": {"connectivity_edges": "mst", "eta": 0.8}}
    cfg = load_config("fast", {**over, "num_envs": 2})
    conn = [c for c in make_env(cfg).transform.constraints if isinstance(c, ConnectivityBuilder)]
    assert conn[0].edges == "mst" and conn[0].eta == 0.8
    # the resolved config (what evaluation and the UAV controller rebuild) keeps them
    assert TrainConfig(**cfg.to_dict()).shield_options == cfg.shield_options
    # compile: a CBFShield keyword that for_env passes on
    comp = load_config("fast", {**parse_override_items(["shield.compile=true"]), "num_envs": 2})
    assert make_env(comp).transform.compile


def test_paper_preset_matches_the_paper():
    cfg = load_config("paper")
    assert (cfg.hidden, cfg.depth, cfg.batch_size, cfg.gamma) == (512, 2, 1024, 0.95)
    assert (cfg.buffer_size, cfg.tau, cfg.target_update_interval) == (1024 * 60, 0.75, 100)


@pytest.mark.parametrize("preset", ["fast", "paper"])
def test_marlsp_presets_train_with_a_connectivity_reward_inside_the_safe_set(preset):
    """The paper's buffer eta reads as acting inside the safe set: the MARLSP presets take
    R^con on the graph of radius R_c - 0.5 (on R_c itself it never fires behind the shield),
    and the nominal tuple carries the executed outcome."""
    cfg = load_config(preset)
    env = make_env(cfg, num_envs=1)
    base = env.base_env if hasattr(env, "base_env") else env
    assert base.config.connectivity_radius_buffer == 0.5
    assert cfg.nominal_outcome == "executed"


def test_cli_train_and_resume(tmp_path, capsys):
    logdir = tmp_path / "cli"
    args = ["train", "--algo", "maddpg", "--scenario", "d", "--logdir", str(logdir), "--quiet",
            "--set"] + [f"{k}={v}" for k, v in TINY.items() if k != "env_overrides"] + [
            "total_frames=128", "env.max_steps=20"]
    assert main(args) == 0
    summary = json.loads((logdir / "summary.json").read_text())
    assert summary["counters"]["frames"] == 128
    args = [a if a != "total_frames=128" else "total_frames=192" for a in args]
    assert main(args + ["--resume"]) == 0
    summary = json.loads((logdir / "summary.json").read_text())
    assert summary["counters"]["frames"] == 192
    assert summary["command"].startswith("safe-coverage train --algo maddpg")
    # ship: the slim policy and its provenance, evaluated on the run's own scenario
    ship = tmp_path / "ship"
    assert main(["ship", str(logdir), "--out", str(ship), "--episodes", "2", "--note", "tiny"]) == 0
    said = capsys.readouterr().out.strip().splitlines()
    assert len(said) == 2 and said[0].startswith("maddpg_d: 192 frames; 2 episodes of seed 0: coverage")
    prov = json.loads((ship / "maddpg_d.json").read_text())
    # the command as it ran, with this machine's path of the run folder replaced by its name
    assert prov["command"] == summary["command"].replace(str(logdir), logdir.name)
    assert prov["frames"] == 192
    assert prov["config"]["scenario"] == "d" and prov["note"] == "tiny"
    assert set(prov["eval_2_episodes_seed0"]) == {"coverage", "steps", "connectivity", "collision"}
    assert load_checkpoint(ship / "maddpg_d.pt")["provenance"]["seed"] == 0
    assert main(["ship", str(tmp_path / "nowhere")]) == 2  # one line on stderr, exit 2


def test_slim_checkpoint_loads_as_trained_policy(tmp_path):
    from safe_coverage.training import load_trained
    from safe_coverage.training.checkpoint import slim_checkpoint

    cfg = tiny("maddpg", tmp_path, total_frames=64)
    tr = Trainer(cfg)
    tr.train()
    src = tmp_path / "maddpg" / "checkpoints" / "final.pt"
    dst = slim_checkpoint(src, tmp_path / "ship" / "maddpg_a.pt", command="safe-coverage train ...")
    assert dst.stat().st_size < src.stat().st_size / 2
    trained = load_trained(dst)
    assert trained.checkpoint["provenance"]["command"].startswith("safe-coverage train")
    env = trained.make_env(num_envs=3, seed=4)
    td = env.reset()
    with torch.no_grad():
        a = trained.policy(td.clone())["agents", "action"]
        b = tr.parts.policy(td.clone())["agents", "action"]
    assert torch.allclose(a, b)


@pytest.mark.parametrize("algo", ["maddpg", "iql"])
def test_load_trained_acts_with_the_saved_weights(algo, tmp_path):
    """``load_trained`` of a full and of a slim checkpoint: the policy's parameters are the
    stored ones and its actions on fixed inputs are the training policy's, bit for bit,
    where a freshly initialised policy acts differently."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from safe_coverage.training import load_trained
    from safe_coverage.training.checkpoint import slim_checkpoint

    tr = Trainer(tiny(algo, tmp_path, total_frames=128))
    tr.train()
    full = tmp_path / algo / "checkpoints" / "final.pt"
    slim = slim_checkpoint(full, tmp_path / "ship" / f"{algo}_a.pt")
    fresh = Trainer(tiny(algo, tmp_path / "fresh", total_frames=64, seed=5)).parts.policy
    g = torch.Generator().manual_seed(0)
    for path in (full, slim):
        trained = load_trained(path)
        stored = trained.checkpoint["policy"]
        assert stored and trained.policy.state_dict().keys() == stored.keys()
        for k, v in trained.policy.state_dict().items():
            assert torch.equal(v, stored[k]), k
        td = trained.make_env(num_envs=6, seed=3).reset()
        obs = td["agents", "observation"]
        td["agents", "observation"] = obs + torch.randn(obs.shape, generator=g, dtype=obs.dtype)

        def act(policy, td=td):
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                return policy(td.clone())["agents", "action"]

        assert torch.equal(act(trained.policy), act(tr.parts.policy))
        assert not torch.equal(act(trained.policy), act(fresh))


def test_demo_runs_the_shipped_marlsp_policy(tmp_path):
    from safe_coverage.experiments import shipped_checkpoint

    ck = shipped_checkpoint("marlsp", "a")
    assert ck is not None, "the MARLSP checkpoint for scenario (a) must ship in the package"
    meta = json.loads(ck.with_suffix(".json").read_text())
    assert meta["command"].startswith("safe-coverage train --algo marlsp") and meta["seed"] == 0
    out = tmp_path / "demo"
    assert main(["demo", "--episodes", "2", "--out", str(out)]) == 0
    res = json.loads((out / "metrics.json").read_text())
    assert res["metrics"]["collision_episode"]["mean"] == 0.0
    assert res["metrics"]["connectivity_episode"]["mean"] == 1.0
    assert res["checkpoint"] == "safe_coverage/checkpoints/marlsp_a.pt"  # no machine path
    assert (out / "trajectory.gif").stat().st_size > 0


SHIPPED = [("marlsp", s) for s in ("a", "b", "c", "d", "lab")] + [
    (a, s) for a in ("maddpg", "iql") for s in ("a", "b", "c", "d")]


@pytest.mark.parametrize("algo,scenario", SHIPPED)
def test_shipped_checkpoints_have_provenance_and_load(algo, scenario):
    """Every shipped policy: small, its command/seed/commit/config recorded, loads for its
    own scenario; the MARLSP ones keep a short shielded rollout safe."""
    from safe_coverage.evaluation import run_episodes
    from safe_coverage.experiments import shipped_checkpoint
    from safe_coverage.training import load_trained

    ck = shipped_checkpoint(algo, scenario)
    assert ck is not None, f"{algo}_{scenario}.pt is not shipped"
    assert ck.stat().st_size < 1_000_000
    meta = json.loads(ck.with_suffix(".json").read_text())
    assert meta["command"].startswith(f"safe-coverage train --algo {algo} --scenario {scenario}")
    assert meta["seed"] == 0 and len(meta["git_commit_of_training_code"]) == 40
    assert meta["config"]["algo"] == algo and meta["config"]["scenario"] == scenario
    trained = load_trained(ck)
    for k, v in trained.policy.state_dict().items():  # the stored weights, not an initialisation
        assert torch.equal(v, trained.checkpoint["policy"][k]), k
    if algo == "marlsp":
        env = trained.make_env(num_envs=2, seed=1)
        with torch.no_grad():
            metrics, _ = run_episodes(env, trained.policy, max_steps=10)
        assert not metrics["collision_episode"].any() and metrics["connectivity_episode"].all()


def test_a_second_run_into_a_used_logdir_is_refused_and_leaves_it_as_it_was(tmp_path):
    """Trainer.train() never writes over another run: a logdir holding config.json or
    checkpoints/ is refused unless resume=True (which continues it)."""
    cfg = tiny("maddpg", tmp_path, total_frames=128)
    Trainer(cfg).train()
    run = tmp_path / "maddpg"
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    with pytest.raises(FileExistsError, match="already holds a run"):
        Trainer(cfg).train()
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    c = Trainer(tiny("maddpg", tmp_path, total_frames=192)).train(resume=True)["counters"]
    assert c["frames"] == 192


def test_a_budget_that_is_not_whole_batches_runs_whole_batches_without_torchrls_warning(tmp_path):
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        c = Trainer(tiny("maddpg", tmp_path, total_frames=100)).train()["counters"]
    assert c["frames"] == 128  # two batches of 64, as the collector always ran
    assert not [w for w in caught if "divisible" in str(w.message)]


def test_marlsp_predicted_nominal_tuple_carries_the_nominal_step(tmp_path):
    """nominal_outcome="predicted": the nominal tuple holds the nominal action's own step
    (the env's step from the same state, penalties included), one-step; the safe tuple
    the executed n-step one, unchanged."""
    cfg = tiny("marlsp", tmp_path, total_frames=64, critic_actions="both",
               init_random_frames=64, nominal_outcome="predicted")
    assert cfg.n_steps > 1  # the fast preset's n-step targets
    tr, collected = train_collecting(cfg)
    batch = collected[0]
    n = batch.numel()
    stored = tr.buffer[:]
    nominal, safe_tuple = stored[:n], stored[n:]
    flat = batch.reshape(-1)
    # an unshielded env stepped from each collected state with its nominal action
    ref = CoverageEnv(tr.env.base_env.config, num_envs=n)
    ref.set_state(**CoverageEnv.state_from_tensordict(flat))
    step = ref.step(flat.select(("agents", "action")).clone())["next"]
    scale = cfg.reward_scale
    assert torch.allclose(nominal["next", "agents", "reward"], step["agents", "reward"] * scale)
    assert torch.equal(nominal["next", "agents", "observation"], step["agents", "observation"])
    assert torch.equal(nominal["next", "terminated"], step["terminated"])
    assert (nominal["agents", "steps_to_next_obs"] == 1).all()
    assert torch.equal(nominal["agents", "action"], flat["agents", "action"])
    # the nominal steps the shield corrected collide or disconnect more often: the
    # predicted tuple is not the executed one
    assert not torch.equal(nominal["next", "agents", "observation"],
                           safe_tuple["next", "agents", "observation"])
    assert torch.equal(safe_tuple["agents", "action"], flat[SAFE_KEY])
    with pytest.raises(TrainConfigError, match="nominal_outcome"):
        tiny("marlsp", tmp_path, nominal_outcome="guessed")


def test_progress_bar_counts_the_budget_that_ends_the_run(tmp_path, capsys):
    """With time_budget_s the bar runs over seconds of that budget (frames in its text),
    not over total_frames, which the budget may never reach; without, over frames."""
    budget = Trainer(tiny("maddpg", tmp_path, time_budget_s=60, progress_bar=True))
    bar = budget._progress_bar()
    assert bar.unit == "s" and bar.total == 60
    bar.close()
    frames = Trainer(tiny("maddpg", tmp_path / "f", progress_bar=True, time_budget_s=None))
    bar = frames._progress_bar()
    assert bar.unit == "it" and bar.total == frames.cfg.total_frames
    bar.close()
    out = Trainer(tiny("maddpg", tmp_path / "run", time_budget_s=60, progress_bar=True)).train()
    assert out["counters"]["frames"] == 256
    err = capsys.readouterr().err
    assert "/60 s" in err and "frames=256/256" in err

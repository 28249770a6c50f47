"""The learned rule selector (`algo: selector`): choice, labels, loss, training and loading."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_coverage.algorithms import get_algorithm
from safe_coverage.algorithms.selector import RuleSelectorLoss
from safe_coverage.training import TrainConfig, TrainConfigError, load_config, make_env

TINY = {"num_envs": 4, "frames_per_batch": 32, "batch_size": 8, "updates_per_batch": 4,
        "hidden": 32, "progress_bar": False, "expert_options": {"horizon": 3, "replan_every": 2}}


def _parts(**fields):
    """The selector preset at tiny sizes: its config, training env and algorithm."""
    d = load_config("selector").to_dict()
    d.update(TINY, **fields)
    cfg = TrainConfig(**d)
    env = make_env(cfg)
    return cfg, env, get_algorithm("selector")(env, cfg)


@pytest.mark.parametrize("features", ["observation", "rules"])
def test_each_env_follows_the_rule_its_scores_rank_first(features, monkeypatch):
    _, env, algo = _parts(selector_features=features)
    sel = algo.parts.policy
    td = env.reset()
    R = len(sel.candidates)
    want = torch.tensor([0, R - 1, 4, 4])
    scores = torch.nn.functional.one_hot(want, R).float()
    monkeypatch.setattr(sel, "rule_scores", lambda td: scores)
    out = sel(td.clone())
    assert out["rule_choice"].tolist() == want.tolist()
    for b, r in enumerate(want.tolist()):
        v, u = sel.candidates[r].command(td[b:b + 1])
        assert torch.allclose(out["agents", "action"][b], u[0]), (b, r)
        assert torch.allclose(out["agents", "velocity_command"][b], v[0]), (b, r)


def test_rules_differ_so_the_choice_matters():
    # the test above would pass with one rule for all if the rules agreed on this state
    _, env, algo = _parts()
    td = env.reset()
    u = torch.stack([c.command(td)[1] for c in algo.parts.policy.candidates])
    assert (u - u[0]).abs().amax() > 1e-3


@pytest.mark.parametrize("beta", [0.0, 1.0])
def test_mixture_labels_at_the_planners_replans_and_executes_expert_or_learner(beta):
    cfg, env, algo = _parts(expert_mix_init=beta, expert_mix_end=beta)
    mix = algo.parts.exploration_policy
    td = env.reset()
    labelled = []
    for _ in range(4):
        learner_u = algo.parts.policy(td.clone())["agents", "action"]
        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            out = mix(td.clone())
        labelled.append(out["expert_labelled"].all().item())
        if out["expert_labelled"].all():
            assert torch.equal(out["expert_rule_scores"], mix.expert.last_scores)
        if beta == 0.0:
            assert torch.allclose(out["agents", "action"], learner_u)
        td = env.step(out)["next"]
    assert labelled == [True, False, True, False]  # replan_every = 2
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = mix(td.clone())
    assert "expert_rule_scores" not in det.keys()


def test_planner_acts_with_beta_one():
    cfg, env, algo = _parts(expert_mix_init=1.0, expert_mix_end=1.0)
    from safe_coverage.policies import make_controller

    twin = make_controller("lookahead", env.base_env.config, **cfg.expert_options,
                           shield_options={"mode": cfg.shield_mode, "backend": cfg.shield_backend,
                                           **cfg.shield_options})
    td = env.reset()
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        out = algo.parts.exploration_policy(td.clone())
    _, u = twin.command(td.clone())
    assert torch.allclose(out["agents", "action"], u)


@pytest.mark.parametrize("features", ["observation", "rules"])
def test_process_batch_keeps_only_labelled_states(features):
    _, env, algo = _parts(selector_features=features)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        batch = env.rollout(6, algo.parts.exploration_policy, break_when_any_done=False)
    data = algo.process_batch(batch)
    assert data.batch_size == torch.Size([4 * 3])  # steps 0, 2, 4 of 4 envs
    want = {("agents", "observation"), "expert_rule_scores"}
    assert set(data.keys(True, True)) == want | ({"rule_features"} if features == "rules" else set())
    assert torch.equal(data["expert_rule_scores"].reshape(4, 3, -1),
                       batch["expert_rule_scores"][:, ::2])


@pytest.mark.parametrize("features", ["observation", "rules"])
def test_loss_regresses_centred_scores_and_counts_agreement(features):
    _, env, algo = _parts(selector_features=features)
    sel = algo.parts.policy
    loss = RuleSelectorLoss(sel)
    td = sel(env.reset())
    q = sel.rule_scores(td).detach()
    offset = torch.arange(4.0).unsqueeze(-1) * 7  # what no rule choice changes
    j = torch.randn(q.shape, generator=torch.Generator().manual_seed(0))
    td["expert_rule_scores"] = j
    plain = loss(td)["loss_selector"].item()
    jc = j - j.mean(-1, keepdim=True)
    assert plain == pytest.approx((q - jc).square().mean().item(), rel=1e-6)
    td["expert_rule_scores"] = j + offset
    assert loss(td)["loss_selector"].item() == pytest.approx(plain, rel=1e-6)
    # the planner ranks the rules as the selector does: full agreement; reversed: none
    td["expert_rule_scores"] = q + offset
    assert loss(td)["loss_agreement"].item() == 1.0
    td["expert_rule_scores"] = -q
    assert loss(td)["loss_agreement"].item() == 0.0
    # centred targets equal to the prediction: zero loss
    td["expert_rule_scores"] = q - q.mean(-1, keepdim=True) + offset
    # (q - (q - mean q)) cancels in float32: an error of ~1e-7 |q| on a small mean q
    assert loss(td)["loss_selector"].item() == pytest.approx(
        q.mean(-1).square().mean().item(), rel=1e-3)


@pytest.mark.parametrize("features", ["observation", "rules"])
def test_updates_fit_the_labels_then_save_and_load(features, tmp_path):
    from safe_coverage.training import Trainer, load_trained

    tr = Trainer(TrainConfig(**{**load_config("selector").to_dict(), **TINY,
                                "selector_features": features,
                                "total_frames": 64, "eval_every_frames": 64, "eval_episodes": 2,
                                "logdir": str(tmp_path / "run")}))
    algo = tr.algorithm
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        batch = tr.env.rollout(8, algo.parts.exploration_policy, break_when_any_done=False)
    buf = algo.make_buffer()
    algo.store(buf, algo.process_batch(batch))
    before = algo.parts.loss(buf[:])["loss_selector"].item()
    counters = {"updates": 0}
    for _ in range(30):
        algo.update(buf, counters)
    assert counters["updates"] == 30 * 4
    assert algo.parts.loss(buf[:])["loss_selector"].item() < 0.5 * before
    path = tr.save("last.pt")
    loaded = load_trained(path)
    td = tr.env.reset()
    assert torch.equal(loaded.policy(td.clone())["agents", "action"],
                       algo.parts.policy(td.clone())["agents", "action"])


def test_a_tiny_run_is_safe_and_logs_agreement(tmp_path):
    from safe_coverage.training import Trainer

    cfg = TrainConfig(**{**load_config("selector").to_dict(), **TINY, "total_frames": 64,
                         "eval_every_frames": 64, "eval_episodes": 2,
                         "logdir": str(tmp_path / "run")})
    out = Trainer(cfg).train()
    last = out["last"]
    assert 0.0 <= last["loss/loss_agreement"] <= 1.0
    assert last["eval/collision_step_rate"] == 0.0
    assert last["eval/connectivity_step_rate"] == 1.0


def test_config_errors_name_the_field():
    with pytest.raises(TrainConfigError, match="expert"):
        load_config("selector", {"expert": "greedy"})
    with pytest.raises(TrainConfigError, match="expert_options"):
        load_config("selector", {"expert_options": {"candidates": []}})
    with pytest.raises(TrainConfigError, match="expert_mix_end"):
        load_config("selector", {"expert_mix_end": -0.1})


def test_rule_features_by_hand():
    _, env, algo = _parts(selector_features="rules")
    sel = algo.parts.policy
    L = env.base_env.config.comm_radius
    x = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])
    t = x + torch.tensor([3.0, 4.0])  # every UAV's target 5 m away, the same shape
    targets = torch.stack([t, x], 1)  # rule 0: move, rule 1: stay
    has = torch.tensor([[[True, True, True, False], [True] * 4]])
    phi = sel.rule_features(x, targets, has)
    assert phi.shape == (1, 2, sel.n_rule_features)
    N = 4
    rel, dist = phi[0, 0, :2 * N], phi[0, 0, 2 * N:3 * N]
    pair, shift, flags = phi[0, 0, 3 * N:3 * N + 6], phi[0, 0, 3 * N + 6], phi[0, 0, 3 * N + 7:]
    assert torch.allclose(rel, torch.tensor([3.0, 4.0] * N) / L)
    assert torch.allclose(dist, torch.full((N,), 5.0 / L))
    want_pair = torch.tensor([1.0, 1.0, 2 ** 0.5, 2 ** 0.5, 1.0, 1.0]) / L  # (0,1) (0,2) (0,3) (1,2) (1,3) (2,3)
    assert torch.allclose(pair, want_pair)
    assert shift.item() == pytest.approx(5.0 / L)
    assert flags.tolist() == [1.0, 1.0, 1.0, 0.0]
    assert torch.allclose(phi[0, 1, :3 * N], torch.zeros(3 * N))


def test_a_run_per_feature_mode_loads_with_its_own_mode(tmp_path):
    from safe_coverage.training import CheckpointError, Trainer, load_trained

    tr = Trainer(TrainConfig(**{**load_config("selector").to_dict(), **TINY,
                                "selector_features": "rules", "logdir": str(tmp_path / "r")}))
    path = tr.save("last.pt")
    assert load_trained(path).policy.features == "rules"
    with pytest.raises(CheckpointError, match="policy weights do not fit"):
        load_trained(path, selector_features="observation")


def test_prior_is_the_running_mean_of_centred_labels():
    _, _, algo = _parts()
    sel = algo.parts.policy
    g = torch.Generator().manual_seed(1)
    a, b = torch.rand(5, 9, generator=g) * 10, torch.rand(7, 9, generator=g) * 10
    sel.update_prior(a)
    sel.update_prior(b)
    both = torch.cat([a, b]).double()
    assert torch.allclose(sel.rule_prior, (both - both.mean(-1, keepdim=True)).mean(0))
    assert sel.prior_count.item() == 12
    assert sel.default_rule() == int(sel.rule_prior.argmax())


def test_switch_margin_keeps_the_default_rule_unless_the_gain_is_larger():
    _, _, algo = _parts(selector_margin=1.0)
    sel = algo.parts.policy
    q = torch.zeros(3, 9)
    q[0, 2] = 0.5  # gain 0.5 over the default rule 4: stay
    q[1, 2] = 1.5  # gain 1.5: switch
    q[2, 4], q[2, 2] = 3.0, 3.9  # best beats the default by 0.9: stay
    assert sel.choose(q).tolist() == [2, 2, 2]  # no labels seen yet: plain argmax
    prior = torch.zeros(1, 9)
    prior[0, 4] = 1.0
    sel.update_prior(prior)
    assert sel.default_rule() == 4
    assert sel.choose(q).tolist() == [4, 2, 4]
    sel.switch_margin = 0.0
    assert sel.choose(q).tolist() == [2, 2, 2]


def test_store_feeds_the_prior_and_the_checkpoint_keeps_it(tmp_path):
    from safe_coverage.training import Trainer, load_trained

    tr = Trainer(TrainConfig(**{**load_config("selector").to_dict(), **TINY,
                                "logdir": str(tmp_path / "run")}))
    algo = tr.algorithm
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        batch = tr.env.rollout(4, algo.parts.exploration_policy, break_when_any_done=False)
    data = algo.process_batch(batch)
    algo.store(algo.make_buffer(), data)
    j = data["expert_rule_scores"].double()
    assert torch.allclose(algo.parts.policy.rule_prior, (j - j.mean(-1, keepdim=True)).mean(0))
    loaded = load_trained(tr.save("last.pt")).policy
    assert torch.equal(loaded.rule_prior, algo.parts.policy.rule_prior)
    assert loaded.switch_margin == algo.parts.policy.switch_margin == 1.0
    with pytest.raises(TrainConfigError, match="selector_margin"):
        load_config("selector", {"selector_margin": -1})


def test_the_shipped_selector_reproduces_its_recorded_evaluation():
    import json

    from safe_coverage.evaluation import aggregate, run_episodes
    from safe_coverage.experiments import shipped_checkpoint
    from safe_coverage.training import load_trained

    path = shipped_checkpoint("selector", "a")
    record = json.loads(path.with_suffix(".json").read_text())["eval_100_episodes_seed777"]
    trained = load_trained(path)
    env = trained.make_env(num_envs=100, seed=777)
    env.set_seed(777)
    metrics, _ = run_episodes(env, trained.policy, deterministic=True)
    got = aggregate(metrics)
    assert got["coverage_rate"]["mean"] == pytest.approx(record["coverage"]["mean"], abs=1e-9)
    assert got["collision_step_rate"]["mean"] == 0.0
    assert got["connectivity_step_rate"]["mean"] == 1.0

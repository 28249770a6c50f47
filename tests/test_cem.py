"""Learned assignment costs (`algo: cem`): features, policy, population, search, training."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_coverage.algorithms import get_algorithm
from safe_coverage.algorithms.cem import (
    FEATURES,
    LATE_SCALE,
    CEMPopulation,
    CostAssignmentPolicy,
)
from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.policies.assignment import (
    MOTION_SCALE,
    GreedyAssignmentPolicy,
    HungarianAssignmentPolicy,
)
from safe_coverage.training import TrainConfig, TrainConfigError, Trainer, load_config, make_env
from safe_coverage.training.loading import load_trained

TINY = {"num_envs": 8, "cem_population": 4, "cem_elite_frac": 0.5, "frames_per_batch": 8 * 80,
        "progress_bar": False, "eval_episodes": 4, "eval_every_frames": 640,
        "checkpoint_every_frames": 640}


def _cfg(**fields) -> TrainConfig:
    d = load_config("cem").to_dict()
    d.update(TINY, **fields)
    return TrainConfig(**d)


def _state(env: CoverageEnv, pos, vel, poi, cov):
    """A hand-made state of a one-env coverage env; returns its reset-like tensordict."""
    f = torch.float32
    td = env.reset()
    env.set_state(position=torch.tensor([pos], dtype=f), velocity=torch.tensor([vel], dtype=f),
                  poi=torch.tensor([poi], dtype=f), coverage=torch.tensor([cov], dtype=f))
    td.update(env.set_state())
    return td


def _inputs(td):
    """The policy's inputs in `td`: positions, velocities, PoIs, coverage."""
    return (td["agents", "position"], td["agents", "velocity"], td["poi_position"],
            td["poi_coverage"])


def _features_of(policy: CostAssignmentPolicy, td):
    """`policy.feature_tensor` on the state in `td`."""
    X, V, P, C = _inputs(td)
    return policy.feature_tensor(X, V, P, C, torch.cdist(X, P))


def _two_uavs_four_pois():
    """A one-env config of 2 UAVs and 4 PoIs, with a hand-made state `(x, v, p)`."""
    cfg = make_config("a", n_agents=2, n_pois=4)
    x, v = [[0.0, 0.0], [4.0, 0.0]], [[1.0, 0.0], [0.0, 0.0]]
    p = [[0.0, 3.0], [4.0, 4.0], [10.0, 0.0], [6.0, 6.0]]
    return cfg, CoverageEnv(cfg, num_envs=1, seed=0), x, v, p


def test_every_feature_matches_its_definition_on_a_hand_made_state():
    cfg = make_config("a", n_agents=2, n_pois=3)
    env = CoverageEnv(cfg, num_envs=1, seed=0)
    x = [[0.0, 0.0], [4.0, 0.0]]
    v = [[1.0, 0.0], [0.0, 0.0]]
    p = [[0.0, 3.0], [4.0, 4.0], [10.0, 0.0]]
    cov = [0.0, 1.0, cfg.coverage_target]  # the third PoI is covered
    td = _state(env, x, v, p, cov)
    pi = CostAssignmentPolicy(cfg, features=tuple(FEATURES))
    F = _features_of(pi, td)[0]  # [N, M, K]
    k = {name: i for i, name in enumerate(FEATURES)}
    rc, dt, cs = cfg.comm_radius, cfg.dt, cfg.coverage_target
    # centroid (2, 0): PoI 0 at distance sqrt(13), PoI 1 at sqrt(20)
    assert F[0, 0, k["cohesion"]] == pytest.approx(math.sqrt(13), rel=1e-5)
    assert F[1, 1, k["cohesion_sq"]] == pytest.approx(20 / rc, rel=1e-5)
    assert F[0, 1, k["need"]] == pytest.approx(rc * (cs - 1.0) / cs, rel=1e-5)
    assert F[0, 2, k["need"]] == pytest.approx(0.0, abs=1e-6)
    # PoI 0's nearest other uncovered PoI is PoI 1 at sqrt(17) (PoI 2 is covered)
    assert F[0, 0, k["isolation"]] == pytest.approx(min(2 * rc, math.sqrt(17)), rel=1e-5)
    # the farthest UAV from PoI 0 is UAV 1 at 5 m
    assert F[0, 0, k["spread"]] == pytest.approx(5.0, rel=1e-5)
    # UAV 0 flies +x: PoI 1 at (4, 4) lies 45 degrees off its motion
    assert F[0, 1, k["heading"]] == pytest.approx(-dt * 1.0 * math.cos(math.pi / 4), rel=1e-5)
    assert F[1, 1, k["heading"]] == pytest.approx(0.0, abs=1e-6)
    # for UAV 0, the nearest other UAV to PoI 1 is UAV 1, 4 m away
    assert F[0, 1, k["crowding"]] == pytest.approx(4.0, rel=1e-5)
    assert F[1, 0, k["distance_sq"]] == pytest.approx(25 / rc, rel=1e-5)
    # the tour from the centroid (2, 0): PoI 0 (sqrt 13), then PoI 1 (sqrt 17 further)
    assert F[1, 0, k["tour"]] == pytest.approx(math.sqrt(13), rel=1e-5)
    assert F[0, 1, k["tour"]] == pytest.approx(math.sqrt(13) + math.sqrt(17), rel=1e-5)
    assert F[0, 2, k["tour"]] == 0.0  # covered: finite, and its cost is inf anyway
    assert torch.isfinite(F).all()


def test_a_progress_gated_feature_is_the_feature_times_the_covered_fraction():
    """`NAME_progress` = (fraction of PoIs covered) x `NAME`, per env; zero at the start."""
    cfg, env, x, v, p = _two_uavs_four_pois()
    cs = cfg.coverage_target
    names = ("cohesion", "need_progress", "cohesion_progress", "isolation_progress")
    pi = CostAssignmentPolicy(cfg, features=names)
    ref = CostAssignmentPolicy(cfg, features=("cohesion", "need", "isolation"))
    for cov, rho in (([0.0, 1.0, 0.0, 0.0], 0.0), ([0.0, 1.0, cs, 0.0], 0.25),
                     ([cs, 1.0, cs, cs + 1.0], 0.75)):
        F, R = (_features_of(policy, _state(env, x, v, p, cov)) for policy in (pi, ref))
        torch.testing.assert_close(F[..., 0], R[..., 0])
        torch.testing.assert_close(F[..., 1], rho * R[..., 1])
        torch.testing.assert_close(F[..., 2], rho * R[..., 0])
        torch.testing.assert_close(F[..., 3], rho * R[..., 2])
        assert rho == 0.0 or F[..., 2].abs().max() > 0


def test_a_near_gated_feature_switches_on_an_uncovered_poi_within_rc_of_the_centroid():
    """`NAME_near` = `NAME` while some uncovered PoI is within R_c of the team centroid,
    0 while all of them are farther (a covered PoI nearby does not count)."""
    cfg = make_config("a", n_agents=2, n_pois=3)
    env = CoverageEnv(cfg, num_envs=1, seed=0)
    rc, cs = cfg.comm_radius, cfg.coverage_target
    x, v = [[0.0, 0.0], [4.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]  # centroid (2, 0)
    p = [[2.0, rc - 0.5], [2.0 + rc + 0.5, 0.0], [2.0, -(rc + 1.0)]]  # in, out, out
    pi = CostAssignmentPolicy(cfg, features=("cohesion", "cohesion_near", "need_near"))
    ref = CostAssignmentPolicy(cfg, features=("cohesion", "need"))
    for cov, nu in (([0.0, 0.0, 0.0], 1.0), ([cs, 0.0, 0.0], 0.0), ([cs, 0.0, cs], 0.0),
                    ([0.0, cs, cs], 1.0)):
        F, R = (_features_of(policy, _state(env, x, v, p, cov)) for policy in (pi, ref))
        torch.testing.assert_close(F[..., 0], R[..., 0])
        torch.testing.assert_close(F[..., 1], nu * R[..., 0])
        torch.testing.assert_close(F[..., 2], nu * R[..., 1])
    assert pi.features == ("cohesion", "cohesion_near", "need_near")
    with pytest.raises(ValueError, match="'_near'"):
        CostAssignmentPolicy(cfg, features=("cohesion", "consensus_near"))


def test_a_late_feature_switches_on_at_the_searched_threshold_per_env():
    """`NAME_late` = `NAME` once the covered fraction reaches theta = clip(w / LATE_SCALE,
    0, 1) and 0 before; with per-env weights, each env uses its own threshold."""
    cfg, env, x, v, p = _two_uavs_four_pois()
    cs = cfg.coverage_target
    names = ("cohesion", "cohesion_late", "need_late", "late_threshold")
    pi = CostAssignmentPolicy(cfg, features=names, weights=[1.0, -1.0, 2.0, 0.5 * LATE_SCALE])
    ref = CostAssignmentPolicy(cfg, features=("cohesion", "need"))
    assert float(pi.threshold()) == 0.5
    assert len(pi.cost_features) == 3  # the threshold weighs no feature
    for cov, on in (([0.0, 1.0, 0.0, 0.0], 0.0), ([cs, 1.0, 0.0, 0.0], 0.0),
                    ([cs, 1.0, cs, 0.0], 1.0), ([cs, 1.0, cs, cs + 1.0], 1.0)):
        td = _state(env, x, v, p, cov)
        F, R = _features_of(pi, td), _features_of(ref, td)
        torch.testing.assert_close(F[..., 0], R[..., 0])
        torch.testing.assert_close(F[..., 1], on * R[..., 0])
        torch.testing.assert_close(F[..., 2], on * R[..., 1])
        # the cost the threshold leads to: cohesion's weight 1 before, 0 after
        X, V, P, C = _inputs(td)
        D = torch.cdist(X, P)
        expected = D + (1 - on) * R[..., 0] + on * 2.0 * R[..., 1]
        got = pi.learned_cost(X, V, P, C, D)
        finite = torch.isfinite(got)
        torch.testing.assert_close(got[finite], expected[finite])
    # per env: two copies of a state with half the PoIs covered, thresholds 0.2 and 0.9
    td = _state(env, x, v, p, [cs, 1.0, cs, 0.0])
    X, V, P, C = (torch.cat([t] * 2) for t in _inputs(td))
    W = torch.tensor([[1.0, -1.0, 2.0, 2.0], [1.0, -1.0, 2.0, 9.0]], dtype=torch.float64)
    torch.testing.assert_close(pi.threshold(W), torch.tensor([0.2, 0.9], dtype=torch.float64))
    F = pi.feature_tensor(X, V, P, C, torch.cdist(X, P), pi.threshold(W))
    assert F[0, ..., 1].abs().max() > 0 and F[1, ..., 1].abs().max() == 0
    # clipped to [0, 1]
    W = torch.tensor([[0.0, 0.0, 0.0, -3.0], [0.0, 0.0, 0.0, 25.0]], dtype=torch.float64)
    torch.testing.assert_close(pi.threshold(W), torch.tensor([0.0, 1.0], dtype=torch.float64))
    for bad in (("cohesion", "cohesion_late"), ("cohesion", "late_threshold"),
                ("late_threshold", "centroid_pull")):
        with pytest.raises(ValueError, match="'late_threshold' exactly when"):
            CostAssignmentPolicy(cfg, features=bad)


def test_late_features_validate_train_and_load(tmp_path):
    feats = ("cohesion", "cohesion_late", "late_threshold")
    trainer, trained = _train_and_load(tmp_path, cem_features=feats,
                                       cem_init={"cohesion": 10.0, "late_threshold": 5.0})
    assert trained.policy.features == feats
    assert torch.equal(trained.policy.weights, trainer.parts.policy.weights)
    assert trained.policy.threshold() == trainer.parts.policy.threshold()
    with pytest.raises(TrainConfigError, match="cem_features.*'late_threshold' exactly when"):
        _cfg(cem_features=("cohesion", "cohesion_late"))


def _train_and_load(tmp_path, **fields):
    """One generation of a tiny run with `fields`; the trainer and its loaded final policy."""
    trainer = Trainer(_cfg(total_frames=640, logdir=str(tmp_path / "run"), **fields))
    trainer.train()
    return trainer, load_trained(tmp_path / "run" / "checkpoints" / "final.pt")


def test_progress_gated_features_validate_train_and_load(tmp_path):
    trainer, trained = _train_and_load(tmp_path, cem_features=("cohesion", "cohesion_progress"),
                                       cem_init={"cohesion_progress": 5.0})
    assert trained.policy.features == ("cohesion", "cohesion_progress")
    assert torch.equal(trained.policy.weights, trainer.parts.policy.weights)
    with pytest.raises(TrainConfigError, match="suffix '_progress'"):
        _cfg(cem_features=("cohesion", "wind_progress"))
    with pytest.raises(ValueError, match="suffix"):
        CostAssignmentPolicy(make_config("a"), features=("cohesion*later",))


def test_the_motion_terms_bend_the_heading_as_defined():
    """UAV i flies along e_i + s sum_k w_k m_k(i) at min(v_max, d_i / dt)."""
    cfg = make_config("a", n_agents=3, n_pois=3)
    env = CoverageEnv(cfg, num_envs=1, seed=0)
    x = [[0.0, 0.0], [6.0, 0.0], [0.0, 6.0]]  # centroid (2, 2)
    p = [[0.0, -5.0], [6.0, 5.0], [5.0, 6.0]]  # each UAV's nearest PoI: 5 m down, up, right
    td = _state(env, x, [[0.0, 0.0]] * 3, p, [0.0, 0.0, 0.0])
    X = td["agents", "position"]
    plain = CostAssignmentPolicy(cfg, features=("cohesion",), weights=[0.0])
    names = ("cohesion", "centroid_pull", "consensus")
    v0, _ = plain.command(td)
    e = torch.tensor([[0.0, -1.0], [0.0, 1.0], [1.0, 0.0]])
    torch.testing.assert_close(v0[0], e * cfg.v_max)  # the targets: 5 m away, full speed
    # zero motion weights: the plain rule
    pi = CostAssignmentPolicy(cfg, features=names, weights=[0.0, 0.0, 0.0])
    torch.testing.assert_close(pi.command(td)[0], v0)
    centroid = (torch.tensor([2.0, 2.0]) - X[0]) / cfg.comm_radius
    consensus = e.mean(0) - e
    for w_c, w_v in ((3.0, 0.0), (0.0, 4.0), (2.0, 7.0)):
        pi = CostAssignmentPolicy(cfg, features=names, weights=[0.0, w_c, w_v])
        u = e + MOTION_SCALE * (w_c * centroid + w_v * consensus)
        want = u / u.norm(dim=-1, keepdim=True) * cfg.v_max
        torch.testing.assert_close(pi.command(td)[0][0], want)
    # per-env weights (a population) bend each env by its own member
    env2 = CoverageEnv(cfg, num_envs=2, seed=0)
    td2 = env2.reset()
    pi = CostAssignmentPolicy(cfg, features=names, weights=[0.0, 0.0, 0.0])
    w = torch.tensor([[0.0, 0.0, 0.0], [0.0, 5.0, 5.0]], dtype=torch.float64)
    both = pi.command_with(td2.clone(), w)[0]
    torch.testing.assert_close(both[0], plain.command(td2[:1].clone())[0][0])
    alone = CostAssignmentPolicy(cfg, features=names, weights=[0.0, 5.0, 5.0])
    torch.testing.assert_close(both[1], alone.command(td2[1:].clone())[0][0])
    # the hand-made rules take the same terms as options: the same commands
    for ref in (GreedyAssignmentPolicy, HungarianAssignmentPolicy):
        rule = ref(cfg, cohesion=0.0, centroid_pull=2.0, consensus=7.0)
        learned = CostAssignmentPolicy(cfg, features=names, weights=[0.0, 2.0, 7.0],
                                       matching="greedy" if ref is GreedyAssignmentPolicy
                                       else "hungarian")
        torch.testing.assert_close(rule.command(td)[0], learned.command(td)[0])


def test_a_bend_that_cancels_the_heading_stops_the_uav_without_nan():
    cfg = make_config("a", n_agents=2, n_pois=2)
    env = CoverageEnv(cfg, num_envs=1, seed=0)
    # UAV 0 at the left, its PoI 6 m further left; centroid_pull of weight 1 / (s * 1/2)
    # exactly cancels its heading (UAV 1's PoI lies across its pull: it still flies)
    td = _state(env, [[0.0, 0.0], [6.0, 0.0]], [[0.0, 0.0]] * 2, [[-6.0, 0.0], [6.0, 6.0]],
                [0.0, 0.0])
    w = 1.0 / (MOTION_SCALE * 3.0 / cfg.comm_radius)
    pi = CostAssignmentPolicy(cfg, features=("cohesion", "centroid_pull"), weights=[0.0, w])
    v, u = pi.command(td)
    assert torch.isfinite(v).all() and torch.isfinite(u).all()
    assert v[0, 0].norm() < 1e-5 and v[0, 1].norm() > 0.5


def test_motion_terms_validate_train_and_load(tmp_path):
    trainer, trained = _train_and_load(tmp_path,
                                       cem_features=("cohesion", "centroid_pull", "consensus"),
                                       cem_init={"cohesion": 10.0, "consensus": 3.0})
    assert trained.policy.motion_terms == ("centroid_pull", "consensus")
    assert torch.equal(trained.policy.weights, trainer.parts.policy.weights)
    with pytest.raises(TrainConfigError, match="at least one cost feature"):
        _cfg(cem_features=("centroid_pull",), cem_init={})
    with pytest.raises(TrainConfigError, match="motion terms"):
        _cfg(cem_features=("cohesion", "consensus_progress"))
    with pytest.raises(ValueError, match="at least one cost feature"):
        CostAssignmentPolicy(make_config("a"), features=("consensus",))


@pytest.mark.parametrize("matching,ref", [("hungarian", HungarianAssignmentPolicy),
                                          ("greedy", GreedyAssignmentPolicy)])
def test_the_cohesion_feature_alone_is_the_hand_made_rule(matching, ref):
    env = CoverageEnv(make_config("b"), num_envs=16, seed=3)
    td = env.reset()
    for w in (0.0, 10.0, 40.0):
        pi = CostAssignmentPolicy(env.config, features=("cohesion",), matching=matching,
                                  weights=[w])
        want = ref(env.config, cohesion=w)(td.clone())["agents", "action"]
        assert torch.allclose(pi(td.clone())["agents", "action"], want, atol=1e-6)


def test_other_weights_change_the_assignment():
    env = CoverageEnv(make_config("a"), num_envs=16, seed=3)
    td = env.reset()
    base = CostAssignmentPolicy(env.config, features=("cohesion", "spread"), weights=[10, 0])
    other = CostAssignmentPolicy(env.config, features=("cohesion", "spread"), weights=[10, 5])
    a, b = base(td.clone())["agents", "action"], other(td.clone())["agents", "action"]
    assert (a - b).abs().amax() > 1e-3


def test_each_block_of_envs_acts_with_its_member_and_the_mean_acts_deterministically():
    env = CoverageEnv(make_config("a"), num_envs=8, seed=1)
    td = env.reset()
    pi = CostAssignmentPolicy(env.config, features=("cohesion", "spread"), weights=[10, 0])
    pop = CEMPopulation(pi, population=4, std_init=3.0)
    assert torch.equal(pop.members[0], pi.weights)
    assert (pop.members[1:] - pi.weights).abs().amax() > 0
    with set_exploration_type(ExplorationType.RANDOM):
        out = pop(td.clone())["agents", "action"]
    for b in range(8):
        want = pi.act(td[b:b + 1].clone(), pop.members[b // 2].unsqueeze(0))["agents", "action"]
        assert torch.allclose(out[b], want[0], atol=1e-6), b
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = pop(td.clone())["agents", "action"]
    assert torch.allclose(det, pi(td.clone())["agents", "action"])


def test_the_update_moves_the_mean_to_the_elites_and_floors_the_std():
    env = CoverageEnv(make_config("a"), num_envs=4, seed=1)
    pi = CostAssignmentPolicy(env.config, features=("cohesion", "need"), weights=[0, 0])
    pop = CEMPopulation(pi, population=4, std_init=1.0)
    pop.members.copy_(torch.tensor([[0.0, 0.0], [1.0, 2.0], [3.0, 2.0], [9.0, 9.0]]))
    logs = pop.update(torch.tensor([0.1, 0.9, 0.8, 0.2], dtype=torch.float64), elite_frac=0.5,
                      smoothing=0.0, std_min=0.5)
    assert pi.weights.tolist() == pytest.approx([2.0, 2.0])  # members 1 and 2
    assert pop.std.tolist() == pytest.approx([math.sqrt(2), 0.5])  # std [1.414, 0] floored
    assert logs["fitness_best"] == pytest.approx(0.9)
    assert logs["fitness_of_mean"] == pytest.approx(0.1)
    assert (logs["w_cohesion"], logs["w_need"]) == pytest.approx((2.0, 2.0))
    assert torch.equal(pop.members[0], pi.weights) and int(pop.generation) == 1


def test_each_member_is_scored_by_the_mean_fitness_of_its_own_block_of_envs():
    """Env `b` acts with member `b // (B / P)`: the update ranks member `m` by the mean
    over envs `m * B/P ... (m + 1) * B/P - 1`, not over every P-th env."""
    cfg = _cfg()  # 8 envs, 4 members: blocks of 2
    algo = get_algorithm("cem")(make_env(cfg), cfg)
    seen = {}

    def spy(fitness, *args):
        seen["f"] = fitness
        return {}

    algo.parts.exploration_module.update = spy
    buffer = algo.make_buffer()
    per_env = torch.tensor([1.0, 3.0, 10.0, 20.0, 0.0, 0.0, 5.0, 7.0])
    algo.store(buffer, TensorDict({"fitness": per_env}, batch_size=[8]))
    algo.update(buffer, {"updates": 0})
    assert seen["f"].tolist() == [2.0, 15.0, 0.0, 6.0]


def test_the_search_finds_the_optimum_of_a_known_fitness():
    torch.manual_seed(0)
    env = CoverageEnv(make_config("a"), num_envs=4, seed=1)
    pi = CostAssignmentPolicy(env.config, features=("cohesion", "need", "heading"))
    pop = CEMPopulation(pi, population=32, std_init=3.0)
    target = torch.tensor([4.0, -2.0, 1.5], dtype=torch.float64)
    for _ in range(40):
        fitness = -(pop.members - target).square().sum(-1)
        pop.update(fitness, elite_frac=0.25, smoothing=0.3, std_min=0.01)
    assert torch.allclose(pi.weights, target, atol=0.05)


def test_training_pairs_the_layouts_of_every_member_block():
    cfg = _cfg()
    env = make_env(cfg)
    get_algorithm("cem")(env, cfg)
    td = env.reset()
    poi = td["poi_position"]
    per = cfg.num_envs // cfg.cem_population
    for m in range(cfg.cem_population):
        assert torch.equal(poi[m * per:(m + 1) * per], poi[:per]), m
        assert torch.equal(td["agents", "position"][m * per:(m + 1) * per],
                           td["agents", "position"][:per]), m
    assert not torch.equal(poi[0], poi[1])  # layouts differ inside a block
    # an env reset alone (its episode ended) keeps its own draw
    mask = torch.zeros(cfg.num_envs, 1, dtype=torch.bool)
    mask[per] = True
    env.reset(td.empty().set("_reset", mask))
    now = env.base_env.get_state()["poi"]
    assert not torch.equal(now[per], poi[0])
    assert torch.equal(now[per + 1], poi[1]) and torch.equal(now[0], poi[0])


def test_a_tiny_run_searches_logs_and_loads_its_mean(tmp_path):
    cfg = _cfg(total_frames=3 * 640, logdir=str(tmp_path / "run"))
    trainer = Trainer(cfg)
    out = trainer.train()
    assert trainer.counters["updates"] == 3  # one generation per batch
    assert trainer.counters["frames"] == 3 * 640
    hist = [h for h in out["history"] if "loss/fitness_best" in h]
    assert len(hist) == 3
    for h in hist:
        assert h["loss/fitness_best"] >= h["loss/fitness_mean"]
        assert h["train/collision_episode"] == 0 and h["train/connectivity_episode"] == 1
    trained = load_trained(tmp_path / "run" / "checkpoints" / "final.pt")
    assert torch.equal(trained.policy.weights, trainer.parts.policy.weights)
    assert not torch.equal(trainer.parts.policy.weights,
                           torch.tensor([cfg.cem_init.get(f, 0.0) for f in cfg.cem_features],
                                        dtype=torch.float64))


@pytest.mark.parametrize("field,value,match", [
    ("frames_per_batch", 8 * 40, "num_envs \\* max_steps = 640"),
    ("cem_population", 3, "divides num_envs = 8"),
    ("cem_features", ("cohesion", "wind"), "distinct names"),
    ("cem_features", ("cohesion", "cohesion"), "distinct names"),
    ("cem_init", {"wind": 1.0}, "names of cem_features"),
    ("cem_init", {"cohesion": float("nan")}, "finite"),
    ("cem_elite_frac", 0.1, "at least 2 elites"),
    ("cem_smoothing", 1.0, "\\[0, 1\\)"),
    ("cem_std_min", 5.0, "cem_std_init"),
    ("collector", "multi_sync", "use 'sync'"),
    ("cem_matching", "auction", "expected one of"),
])
def test_bad_settings_are_refused_naming_the_field(field, value, match):
    with pytest.raises(TrainConfigError, match=match) as err:
        _cfg(**{field: value})
    assert f"TrainConfig.{field}=" in str(err.value)


def test_the_velocity_free_rule_interface_is_refused_not_run_with_another_cost():
    env = CoverageEnv(num_envs=2, seed=0)
    td = env.reset()
    pi = CostAssignmentPolicy(env.config, features=("cohesion", "heading"), weights=[10.0, 5.0])
    x, poi, cov = td["agents", "position"], td["poi_position"], td["poi_coverage"]
    for call in (pi.cost, pi.targets, pi.velocity_command):
        with pytest.raises(TypeError, match="needs the UAVs' velocities"):
            call(x, poi, cov)
    assert torch.isfinite(pi.command(td)[1]).all()


def test_the_policy_refuses_bad_arguments():
    cfg = make_config("a")
    with pytest.raises(ValueError, match="distinct names"):
        CostAssignmentPolicy(cfg, features=("wind",))
    with pytest.raises(ValueError, match="one per feature"):
        CostAssignmentPolicy(cfg, features=("cohesion",), weights=[1.0, 2.0])
    with pytest.raises(ValueError, match="accepted values"):
        CostAssignmentPolicy(cfg, features=("cohesion",), matching="auction")


def test_the_shipped_policy_reproduces_its_recorded_evaluation():
    import json

    from safe_coverage.experiments import shipped_checkpoint
    from safe_coverage.experiments.table import rollout_cell

    path = shipped_checkpoint("cem", "b")
    record = json.loads(path.with_suffix(".json").read_text())
    want = record["eval_100_episodes_seed777"]
    metrics, _, _ = rollout_cell("cem", "b", episodes=100, seed=777, checkpoint=path)
    assert metrics["coverage_rate"].mean().item() == pytest.approx(want["coverage"]["mean"], abs=1e-9)
    assert metrics["steps"].mean().item() == pytest.approx(want["steps"]["mean"], abs=1e-9)
    assert metrics["collision_episode"].max().item() == 0
    assert metrics["connectivity_episode"].min().item() == 1


def test_a_resumed_search_continues_bit_for_bit(tmp_path):
    """3 generations straight == 2, a checkpoint, --resume, 1 more: the same mean, std,
    population and counters."""
    straight = Trainer(_cfg(total_frames=3 * 640, logdir=str(tmp_path / "straight")))
    straight.train()
    Trainer(_cfg(total_frames=2 * 640, logdir=str(tmp_path / "resumed"))).train()
    resumed = Trainer(_cfg(total_frames=3 * 640, logdir=str(tmp_path / "resumed")))
    resumed.train(resume=True)
    assert straight.counters == resumed.counters
    a, b = straight.parts.exploration_module, resumed.parts.exploration_module
    for name in ("std", "members", "generation"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert torch.equal(straight.parts.policy.weights, resumed.parts.policy.weights)

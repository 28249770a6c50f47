"""Hand-made controllers (assignment rules, lookahead planner), env state copies, DAgger."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_coverage import CBFShield, CoverageEnv
from safe_coverage.envs import make_config
from safe_coverage.policies import (
    GreedyAssignmentPolicy,
    HungarianAssignmentPolicy,
    LookaheadPlanner,
    controller_names,
    make_controller,
)
from safe_coverage.policies.assignment import tour_lengths

CFG = make_config("a")


def _td(x, poi, cov=None, v=None):
    """A one-env tensordict with the true-state keys the controllers read."""
    x = torch.tensor(x, dtype=torch.float32).unsqueeze(0)
    poi = torch.tensor(poi, dtype=torch.float32).unsqueeze(0)
    env = CoverageEnv(CFG.replace(n_agents=x.shape[1], n_pois=poi.shape[1]), num_envs=1, seed=0)
    env.reset()
    state = {"position": x, "poi": poi,
             "coverage": torch.zeros(1, poi.shape[1]) if cov is None else torch.tensor([cov]),
             "velocity": torch.zeros_like(x) if v is None else torch.tensor([v])}
    return env, env.set_state(**state)


# A greedy trap: UAV 1 is nearest to PoI 0, so greedy gives it PoI 0 and sends UAV 0
# far to PoI 1 (0.9 + 3.05); the optimum is UAV 0 -> PoI 0, UAV 1 -> PoI 1 (1.1 + 1.05).
TRAP_X = [[5.0, 10.0], [7.0, 10.0]]
TRAP_POI = [[6.1, 10.0], [8.05, 10.0]]


def test_greedy_takes_the_cheapest_pair_first_and_hungarian_the_optimum():
    _, td = _td(TRAP_X, TRAP_POI)
    for cls, want in ((GreedyAssignmentPolicy, [1, 0]), (HungarianAssignmentPolicy, [0, 1])):
        pol = cls(CFG.replace(n_agents=2, n_pois=2), cohesion=0.0)
        x, poi, cov = td["agents", "position"], td["poi_position"], td["poi_coverage"]
        assert pol.assign(pol.cost(x, poi, cov)).tolist() == [want], cls.__name__


def test_hungarian_matches_brute_force_on_random_instances():
    g = torch.Generator().manual_seed(0)
    cfg = CFG.replace(n_agents=3, n_pois=5)
    pol = HungarianAssignmentPolicy(cfg, cohesion=2.0)
    x = torch.rand(16, 3, 2, generator=g) * 20
    poi = torch.rand(16, 5, 2, generator=g) * 20
    cov = torch.where(torch.rand(16, 5, generator=g) < 0.3, 10.0, 0.0)  # some covered
    cost = pol.cost(x, poi, cov)
    idx = pol.assign(cost)
    for b in range(16):
        free = [j for j in range(5) if cov[b, j] < cfg.coverage_target]
        k = min(3, len(free))
        best = min(
            sum(cost[b, i, j] for i, j in zip(rows, cols))
            for rows in itertools.combinations(range(3), k)
            for cols in itertools.permutations(free, k)
        )
        got = sum(cost[b, i, idx[b, i]] for i in range(3) if idx[b, i] >= 0)
        assert abs(float(got) - float(best)) < 1e-4
        assigned = [int(j) for j in idx[b] if j >= 0]
        assert len(assigned) == len(set(assigned)) == k
        assert all(j in free for j in assigned)


def test_greedy_never_gives_a_poi_twice_and_skips_covered_ones():
    g = torch.Generator().manual_seed(1)
    cfg = CFG.replace(n_agents=4, n_pois=6)
    pol = GreedyAssignmentPolicy(cfg, cohesion=10.0)
    x, poi = torch.rand(32, 4, 2, generator=g) * 20, torch.rand(32, 6, 2, generator=g) * 20
    cov = torch.where(torch.rand(32, 6, generator=g) < 0.5, 10.0, 0.0)
    idx = pol.assign(pol.cost(x, poi, cov))
    for b in range(32):
        free = {j for j in range(6) if cov[b, j] < cfg.coverage_target}
        got = [int(j) for j in idx[b] if j >= 0]
        assert len(got) == len(set(got)) == min(4, len(free))
        assert set(got) <= free


def test_velocity_command_arrives_and_stops_when_everything_is_covered():
    cfg = CFG.replace(n_agents=2, n_pois=1)
    pol = GreedyAssignmentPolicy(cfg, cohesion=0.0)
    x = torch.tensor([[[1.0, 1.0], [1.0, 15.0]]])
    near = torch.tensor([[[1.2, 1.0]]])  # 0.2 m from UAV 0: it arrives in one step
    v = pol.velocity_command(x, near, torch.zeros(1, 1))
    assert torch.allclose(v[0, 0], torch.tensor([0.2 / cfg.dt, 0.0]), atol=1e-6)
    # UAV 1 has no PoI of its own: it heads for the nearest uncovered one at v_max
    assert torch.allclose(v[0, 1].norm(), torch.tensor(cfg.v_max), atol=1e-6)
    v = pol.velocity_command(x, near, torch.full((1, 1), 99.0))
    assert torch.equal(v, torch.zeros_like(v))
    # a stop command is tracked by the stop action u = -v / dt
    vel = torch.tensor([[[0.3, 0.0], [0.0, -0.4]]])
    td = TensorDict({("agents", "position"): x, ("agents", "velocity"): vel,
                     "poi_position": near, "poi_coverage": torch.full((1, 1), 99.0)},
                    batch_size=[1])
    assert torch.allclose(pol.command(td)[1], -vel / cfg.dt)


def test_controller_registry_and_option_errors():
    assert {"gradient", "greedy", "hungarian", "lookahead"} <= set(controller_names())
    assert make_controller("greedy", CFG, cohesion=3.0).cohesion == 3.0
    with pytest.raises(ValueError, match="unknown controller 'gredy'.*greedy"):
        make_controller("gredy", CFG)
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['foo'\].*cohesion"):
        make_controller("hungarian", CFG, foo=1)
    with pytest.raises(ValueError, match="cohesion"):
        GreedyAssignmentPolicy(CFG, cohesion=-1.0)
    assert make_controller("greedy", CFG, consensus=3.0).motion_terms == ("consensus",)
    with pytest.raises(ValueError, match="consensus=nan: must be a finite number"):
        GreedyAssignmentPolicy(CFG, consensus=float("nan"))
    with pytest.raises(ValueError, match="centroid_pull='x': must be a finite number"):
        HungarianAssignmentPolicy(CFG, centroid_pull="x")
    with pytest.raises(ValueError, match="horizon"):
        LookaheadPlanner(CFG, horizon=0)


def _path_lengths_are_a_path(start, poi, uncovered, lengths):
    """Every env's uncovered PoIs in the order of `lengths` form a path from `start`
    whose legs add up to `lengths`; returns the paths' total lengths `[B]`."""
    totals = []
    for b in range(poi.shape[0]):
        js = [j for j in uncovered[b].nonzero().flatten().tolist()]
        js.sort(key=lambda j: float(lengths[b, j]))
        prev, run = start[b], 0.0
        for j in js:
            run += float((poi[b, j] - prev).norm())
            assert float(lengths[b, j]) == pytest.approx(run, rel=1e-5, abs=1e-5)
            prev = poi[b, j]
        assert torch.isinf(lengths[b][~uncovered[b]]).all()
        totals.append(run)
    return torch.tensor(totals)


def test_tour_lengths_is_a_path_and_2opt_undoes_a_nearest_neighbour_detour():
    # nearest neighbour from the origin: (1,0), (4,3), (4,-4), (-4,3), 22.87 m; reversing
    # its middle gives (1,0), (4,-4), (4,3), (-4,3): 1 + 5 + 7 + 8 = 21 m, the best path
    start = torch.zeros(1, 2, dtype=torch.float64)
    poi = torch.tensor([[[4.0, 3.0], [4.0, -4.0], [-4.0, 3.0], [1.0, 0.0]]], dtype=torch.float64)
    every = torch.ones(1, 4, dtype=torch.bool)
    out = tour_lengths(start, poi, every)
    assert out.dtype == torch.float64
    assert out.tolist() == [[13.0, 6.0, 21.0, 1.0]]
    nearest = tour_lengths(start, poi, every, max_rounds=0)
    assert torch.allclose(nearest, torch.tensor([[1 + 18 ** 0.5, 8 + 18 ** 0.5, 8 + 18 ** 0.5 + 113 ** 0.5, 1.0]],
                                                dtype=torch.float64))
    # covered PoIs are skipped; nothing uncovered -> every entry inf
    assert tour_lengths(start, poi, torch.tensor([[False, True, False, True]])).tolist() == \
        [[float("inf"), 6.0, float("inf"), 1.0]]
    assert torch.isinf(tour_lengths(start, poi, torch.zeros(1, 4, dtype=torch.bool))).all()


def test_tour_lengths_batched_is_each_env_alone_and_never_longer_than_nearest_neighbour():
    g = torch.Generator().manual_seed(3)
    B, M = 12, 9
    start, poi = torch.rand(B, 2, generator=g) * 20, torch.rand(B, M, 2, generator=g) * 20
    unc = torch.rand(B, M, generator=g) > 0.3
    out = tour_lengths(start, poi, unc)
    for b in range(B):  # envs that stop improving early leave the batch: same result alone
        assert torch.equal(out[b], tour_lengths(start[b:b + 1], poi[b:b + 1], unc[b:b + 1])[0])
    two_opt = _path_lengths_are_a_path(start, poi, unc, out)
    nearest = _path_lengths_are_a_path(start, poi, unc, tour_lengths(start, poi, unc, max_rounds=0))
    assert (two_opt <= nearest + 1e-5).all() and (two_opt < nearest - 1e-3).any()
    # 2-opt's promise: no reversal of a stretch of the returned path shortens it
    for b in range(B):
        js = sorted(unc[b].nonzero().flatten().tolist(), key=lambda j: float(out[b, j]))
        pts = torch.cat([start[b:b + 1], poi[b, js]])
        for i, j in itertools.combinations(range(1, len(pts)), 2):
            flipped = torch.cat([pts[:i], pts[i:j + 1].flip(0), pts[j + 1:]])
            assert (flipped[1:] - flipped[:-1]).norm(dim=-1).sum() >= two_opt[b] - 1e-4


def test_the_tour_term_adds_its_weight_times_the_tour_length():
    env, td = _td([[0.0, 0.0], [2.0, 0.0]], [[1.0, 3.0], [-3.0, 0.0], [9.0, 0.0]],
                  cov=[0.0, 0.0, CFG.coverage_target])
    x, poi, cov = td["agents", "position"], td["poi_position"], td["poi_coverage"]
    plain = HungarianAssignmentPolicy(env.config, cohesion=2.0)
    toured = make_controller("hungarian", env.config, cohesion=2.0, tour=1.5)
    assert toured.tour == 1.5 and plain.tour == 0.0
    length = tour_lengths(x.mean(-2), poi, cov < CFG.coverage_target)
    c0, c1 = plain.cost(x, poi, cov), toured.cost(x, poi, cov)
    assert torch.isinf(c1[..., 2]).all() and torch.isinf(c0[..., 2]).all()
    assert torch.allclose(c1[..., :2], c0[..., :2] + 1.5 * length[:, None, :2])
    for bad in (-1.0, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ValueError, match=r"tour=.*: must be a finite number >= 0"):
            GreedyAssignmentPolicy(CFG, tour=bad)


def test_env_state_copy_into_a_larger_batch_replays_the_same_future():
    env = CoverageEnv(CFG, num_envs=3, seed=4)
    td = env.reset()
    R = 2
    sim = CoverageEnv(CFG, num_envs=3 * R, seed=99)
    sim.set_state(**env.get_state().repeat_interleave(R, 0))
    assert torch.equal(CoverageEnv.state_from_tensordict(td)["poi"], env.get_state()["poi"])
    pol = GreedyAssignmentPolicy(CFG)
    for _ in range(5):
        u = pol(td)["agents", "action"]
        td = env.step(td.set(("agents", "action"), u))["next"]
        sim.step(TensorDict({("agents", "action"): u.repeat_interleave(R, 0)}, batch_size=[3 * R]))
    for k in ("position", "velocity", "coverage", "step"):
        assert torch.equal(sim.get_state()[k], env.get_state()[k].repeat_interleave(R, 0)), k


def test_lookahead_scores_are_the_candidates_simulated_one_by_one():
    cfg = CFG
    opts = {"mode": "joint", "backend": "torch", "connectivity_edges": "mst"}
    cands = [GreedyAssignmentPolicy(cfg, cohesion=0.0), GreedyAssignmentPolicy(cfg, cohesion=20.0)]
    planner = LookaheadPlanner(cfg, candidates=cands, horizon=6, shield_options=opts)
    env = CoverageEnv(cfg, num_envs=2, seed=5)
    td = env.reset()
    scores = planner.scores(td)
    for r, c in enumerate(cands):
        one = CoverageEnv(cfg, num_envs=2, seed=0)
        one.reset()
        one.set_state(**env.get_state())
        shielded = TransformedEnv(one, CBFShield.for_env(one, mode="joint", backend="torch",
                                                         connectivity_edges="mst"))
        s = shielded.base_env.set_state(**env.get_state())
        for _ in range(6):
            s = shielded.step(c(s))["next"]
        cov = s["poi_coverage"]
        want = (cov >= cfg.coverage_target).sum(-1) - 1e-3 * (cfg.coverage_target - cov).clamp_min(0).sum(-1)
        assert torch.allclose(scores[:, r], want.to(scores.dtype), atol=1e-4), r
    # the planner executes the best-scoring rule's action at a re-plan step
    v_cmd, u = planner.command(td)
    best = scores.argmax(-1)
    for b in range(2):
        assert torch.allclose(u[b], cands[int(best[b])].command(td)[1][b])


class _Idle(GreedyAssignmentPolicy):
    """A rule that holds still: it covers only the PoIs within sensing range, slowly."""

    def velocity_command(self, x, poi, coverage):
        return torch.zeros_like(x)


def test_a_rule_that_finishes_earlier_scores_the_early_finish_bonus():
    """Both rules cover every PoI inside the horizon; the one that finishes at k_r scores
    M + (H - k_r) / H, so the faster one wins though it is not the first candidate."""
    cfg, H = make_config("a"), 10
    env = CoverageEnv(cfg, num_envs=1, seed=0)
    x = env.reset()["agents", "position"]
    M, N = cfg.n_pois, x.shape[1]
    poi = torch.stack([x[0, j % N] + torch.tensor([2.3, 0.1 * (j // N)], dtype=x.dtype)
                       for j in range(M)])[None]  # every PoI just inside a UAV's sensing range
    state = {"position": x, "velocity": torch.zeros_like(x), "poi": poi,
             "coverage": torch.zeros(1, M, dtype=x.dtype)}
    cands = [_Idle(cfg), GreedyAssignmentPolicy(cfg, cohesion=0.0)]
    finished = []
    for c in cands:
        one = CoverageEnv(cfg, num_envs=1, seed=0)
        one.reset()
        td = one.set_state(**state)
        for k in range(1, H + 1):
            td = one.step(c(td))["next"]
            if bool((td["poi_coverage"] >= cfg.coverage_target).all()):
                finished.append(k)
                break
    assert len(finished) == 2 and finished[1] < finished[0] < H  # greedy is faster
    planner = LookaheadPlanner(cfg, candidates=cands, horizon=H)
    td = env.set_state(**state)
    scores = planner.scores(td)
    want = torch.tensor([[M + (H - k) / H for k in finished]], dtype=scores.dtype)
    torch.testing.assert_close(scores, want)
    assert torch.equal(planner.command(td)[1], cands[1].command(td)[1])


def test_an_episode_horizon_scores_each_env_to_the_end_of_its_own_episode():
    """horizon='episode': env b is simulated max_steps - step_count_b steps, so its scores
    equal a fixed horizon of that length; at step 0 they equal horizon = max_steps."""
    cfg = CFG.replace(max_steps=9)
    cands = [GreedyAssignmentPolicy(cfg, cohesion=0.0), HungarianAssignmentPolicy(cfg, cohesion=20.0)]
    env = CoverageEnv(cfg, num_envs=3, seed=7)
    td = env.reset()
    episode = LookaheadPlanner(cfg, candidates=cands, horizon="episode")
    torch.testing.assert_close(episode.scores(td),
                               LookaheadPlanner(cfg, candidates=cands, horizon=9).scores(td))
    pol = GreedyAssignmentPolicy(cfg)
    for _ in range(2):
        td = env.step(pol(td))["next"]
    td.set("step_count", torch.tensor([[2], [5], [8]]))  # three envs at different steps
    got = episode.scores(td)
    for b, left in enumerate((7, 4, 1)):
        want = LookaheadPlanner(cfg, candidates=cands, horizon=left).scores(td)[b]
        torch.testing.assert_close(got[b], want)
    with pytest.raises(ValueError, match="positive integer or 'episode'"):
        LookaheadPlanner(cfg, horizon="forever")
    with pytest.raises(ValueError, match="replan_every='episode'"):
        LookaheadPlanner(cfg, replan_every="episode")


def test_first_plan_runs_the_first_candidate_until_the_first_re_plan():
    cfg = make_config("a")
    env = CoverageEnv(cfg, num_envs=3, seed=2)
    cands = [GreedyAssignmentPolicy(cfg, cohesion=0.0), HungarianAssignmentPolicy(cfg, cohesion=40.0)]
    planner = LookaheadPlanner(cfg, candidates=cands, horizon=3, replan_every=4, first_plan=5)
    td = env.reset()
    planned = []
    for t in range(14):
        u = planner.command(td)[1]
        planned.append(planner.last_scores is not None)
        if t < 5:
            assert torch.equal(u, cands[0].command(td)[1])
        td = env.step(td.set(("agents", "action"), u)).get("next")
    assert [t for t, p in enumerate(planned) if p] == [5, 9, 13]
    for bad in (-1, cfg.max_steps, 2.5):
        with pytest.raises(ValueError, match=rf"first_plan={bad}: must be an integer in \[0, max_steps = 80\)"):
            LookaheadPlanner(cfg, first_plan=bad)


def test_candidate_specs_build_the_rules_they_name():
    from safe_coverage.experiments import shipped_checkpoint
    from safe_coverage.policies.candidates import default_candidates, make_candidates
    from safe_coverage.training import load_trained

    cfg = make_config("b")
    path = shipped_checkpoint("cem", "b")
    rules = make_candidates(["default", "greedy", {"hungarian": {"cohesion": 0, "tour": 2}},
                             str(path)], cfg)
    nine = default_candidates(cfg)
    assert len(rules) == len(nine) + 3
    for got, want in zip(rules, nine):
        assert (type(got), got.cohesion, got.tour) == (type(want), want.cohesion, want.tour)
    assert (type(rules[9]), rules[9].cohesion) == (GreedyAssignmentPolicy, 10.0)
    assert (type(rules[10]), rules[10].cohesion, rules[10].tour) == (HungarianAssignmentPolicy, 0.0, 2.0)
    # the checkpoint's learned rule, bound to the planner's config, acts as it does alone
    learned = load_trained(path).policy
    assert rules[11].config is cfg and torch.equal(rules[11].weights, learned.weights)
    env = TransformedEnv(CoverageEnv(cfg, num_envs=3, seed=4),
                         CBFShield.for_env(CoverageEnv(cfg, num_envs=3, seed=4), mode="joint"))
    td = env.reset()
    for _ in range(5):
        td = env.step(learned(td)).get("next")
    assert torch.equal(rules[11].command(td)[1], learned.command(td)[1])
    planner = LookaheadPlanner(cfg, candidates=[path], horizon=3, replan_every=3)
    assert torch.equal(planner.command(td)[1], learned.command(td)[1])


@pytest.mark.parametrize("specs,match", [
    ([], "at least one"),
    ("greedy", "a list of candidate specs"),
    (["gredy"], "'gredy' is not a candidate spec.*'greedy', 'hungarian'"),
    ([{"hungarian": {"cohesio": 1}}], r"unknown option\(s\) \['cohesio'\] of 'hungarian'; accepted: \['cohesion'"),
    ([{"hungarian": 3}], "must be a mapping"),
    ([{"hungarian": {"cohesion": -1}}], r"candidates: \{'hungarian': \{'cohesion': -1\}\}: cohesion=-1: must be"),
    ([{"hungarian": {}, "greedy": {}}], "is not a candidate spec"),
    (["missing_cem.pt"], "checkpoint missing_cem.pt does not exist"),
    ([7], "7 is not a candidate spec"),
])
def test_candidate_specs_refuse_what_they_cannot_build(specs, match):
    with pytest.raises(ValueError, match=match):
        LookaheadPlanner(CFG, candidates=specs)


def test_a_registered_assignment_rule_is_a_candidate_by_name(monkeypatch):
    from safe_coverage.policies import CONTROLLERS, GradientCoveragePolicy

    class Nearest(HungarianAssignmentPolicy):
        pass

    monkeypatch.setitem(CONTROLLERS, "nearest", Nearest)
    rules = LookaheadPlanner(CFG, candidates=["nearest", {"nearest": {"cohesion": 0}}]).candidates
    assert [type(r) for r in rules] == [Nearest, Nearest] and rules[1].cohesion == 0.0
    assert GradientCoveragePolicy in CONTROLLERS.values()  # registered, but not an assignment rule
    with pytest.raises(ValueError, match="'gradient' is not a candidate spec"):
        LookaheadPlanner(CFG, candidates=["gradient"])


def test_a_candidate_checkpoint_must_hold_an_assignment_rule():
    from safe_coverage.experiments import shipped_checkpoint

    with pytest.raises(ValueError, match="marlsp_a.pt holds a .*not an assignment rule"):
        LookaheadPlanner(CFG, candidates=[shipped_checkpoint("marlsp", "a")])


def test_a_planner_shield_option_replaces_the_rows_shield_and_is_checked_when_built():
    from safe_coverage.policies.factory import controller_for_name, controller_shield

    cfg = make_config("a")
    assert controller_for_name("lookahead+shield", cfg, "a").shield_options == controller_shield()
    assert controller_for_name("lookahead", cfg, "a").shield_options is None
    own = {"mode": "decentralized", "backend": "torch"}
    assert controller_for_name("lookahead+shield", cfg, "a", {"lookahead": {"shield_options": own}}).shield_options == own
    with pytest.raises(ValueError, match=r"shield_options: unknown key\(s\) \['bogus'\]"):
        LookaheadPlanner(cfg, shield_options={"bogus": 1})
    with pytest.raises(ValueError, match="shield_options=.*backend.*nope"):
        LookaheadPlanner(cfg, shield_options={"backend": "nope"})


def test_learned_candidates_resolve_to_each_scenarios_checkpoint():
    from safe_coverage.experiments import shipped_checkpoint
    from safe_coverage.policies.factory import controller_options_for

    opts = {"candidates": ["cem", "runs/cem_{scenario}.pt", "default", {"greedy": {"cohesion": 0}}],
            "replan_every": 20}
    for sc in "abcd":
        got = controller_options_for("lookahead", sc, opts)
        assert got == {"candidates": [shipped_checkpoint("cem", sc), f"runs/cem_{sc}.pt", "default",
                                      {"greedy": {"cohesion": 0}}], "replan_every": 20}
    assert opts["candidates"][0] == "cem"  # the caller's options stay as given
    assert controller_options_for("greedy", "a", {"cohesion": 3}) == {"cohesion": 3}
    with pytest.raises(ValueError, match=r"no mappo checkpoint is shipped for \(b\)"):
        controller_options_for("lookahead", "b", {"candidates": ["mappo"]})
    with pytest.raises(ValueError, match="'cemx' is not a candidate.*cem"):
        controller_options_for("lookahead", "a", {"candidates": ["cemx"]})


def test_shielded_controller_rows_are_safe_and_timed():
    from safe_coverage.experiments.table import rollout_cell
    from safe_coverage.policies.factory import controller_variants as rows

    assert "greedy+shield" in rows() and "greedy" in rows()
    metrics, rollout, _ = rollout_cell("greedy+shield", "a", episodes=4, seed=3)
    assert bool(rollout["next", "connected"].all())
    assert not bool(rollout["next", "collision"].any())
    assert (metrics["wall_s_per_episode"] > 0).all()
    unshielded, _, _ = rollout_cell("greedy", "a", episodes=4, seed=3)
    assert unshielded["connectivity_episode"].mean() < 1.0  # the shield is what keeps it connected


# ---------------------------------------------------------------- DAgger
def _dagger_cfg(**fields):
    """The dagger preset with the greedy expert (no planner options) and tiny sizes."""
    from safe_coverage.training import TrainConfig, load_config

    d = load_config("dagger").to_dict()
    d.update({"num_envs": 4, "frames_per_batch": 64, "expert": "greedy", "expert_options": {},
              "batch_size": 32, "progress_bar": False}, **fields)
    return TrainConfig(**d)


def _dagger_parts(mix_init, mix_end=None):
    from safe_coverage.algorithms import get_algorithm
    from safe_coverage.training import make_env

    cfg = _dagger_cfg(expert_mix_init=mix_init,
                      expert_mix_end=mix_init if mix_end is None else mix_end)
    env = make_env(cfg)
    return cfg, env, get_algorithm("dagger")(env, cfg)


@pytest.mark.parametrize("beta", [0.0, 1.0])
def test_dagger_mixture_executes_expert_or_learner_and_always_labels(beta):
    cfg, env, algo = _dagger_parts(beta)
    td = env.reset()
    expert = GreedyAssignmentPolicy(env.base_env.config, cohesion=10.0)
    v_star, u_star = expert.command(td)
    with set_exploration_type(ExplorationType.RANDOM):
        out = algo.parts.exploration_policy(td.clone())
    learner = algo.parts.policy(td.clone())["agents", "action"]
    assert torch.allclose(out["agents", "expert_velocity_command"], v_star)
    assert torch.allclose(out["agents", "action"], u_star if beta == 1.0 else learner)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = algo.parts.exploration_policy(td.clone())
    assert torch.allclose(det["agents", "action"], learner)


def test_dagger_regression_reduces_the_imitation_loss_and_loads_into_marlsp(tmp_path):
    from safe_coverage.algorithms import get_algorithm
    from safe_coverage.training import Trainer, load_config, make_env

    cfg, env, algo = _dagger_parts(1.0)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        batch = env.rollout(16, algo.parts.exploration_policy, break_when_any_done=False)
    buf = algo.make_buffer()
    algo.store(buf, algo.process_batch(batch))
    counters = {"updates": 0}
    first = algo.parts.loss(buf.sample()).get("loss_imitation").item()
    for _ in range(10):
        algo.update(buf, counters)
    assert counters["updates"] == 10 * cfg.updates_per_batch
    after = algo.parts.loss(buf[:]).get("loss_imitation").item()
    assert after < first
    # the learner is MARLSP's actor: its weights initialise a MARLSP run
    tr = Trainer(_dagger_cfg(logdir=str(tmp_path / "d")))
    tr.parts.policy.load_state_dict(algo.parts.policy.state_dict())
    path = tr.save("last.pt")
    marlsp_cfg = load_config("fast", {"num_envs": 4, "frames_per_batch": 64,
                                      "init_policy_from": str(path),
                                      "logdir": str(tmp_path / "m"), "progress_bar": False})
    m = Trainer(marlsp_cfg)
    td = make_env(marlsp_cfg).reset()
    a = m.parts.policy(td.clone())["agents", "action"]
    b = algo.parts.policy(td.clone())["agents", "action"]
    assert get_algorithm("marlsp").uses_shield
    assert torch.allclose(a, b)


def test_dagger_config_errors_name_the_field():
    from safe_coverage.training import TrainConfigError, load_config

    with pytest.raises(TrainConfigError, match="expert.*accepted"):
        load_config("dagger", {"expert": "oracle"})
    with pytest.raises(TrainConfigError, match="expert_mix_init"):
        load_config("dagger", {"expert_mix_init": 1.5})
    with pytest.raises(TrainConfigError, match="actor_output"):
        load_config("dagger", {"actor_output": "acceleration"})


def test_mapping_overrides_merge_with_the_preset_and_are_named_in_errors():
    from safe_coverage.training import TrainConfigError, load_config
    from safe_coverage.training.config import parse_override_items

    cfg = load_config("dagger", parse_override_items(["expert.horizon=20"]))
    assert cfg.expert_options == {"horizon": 20, "replan_every": 8}  # merged, not replaced
    with pytest.raises(TrainConfigError, match="shield_options is a mapping"):
        parse_override_items(["shield_options=3"])
    with pytest.raises(TrainConfigError, match=r"accepted: \['env\.', 'expert\.', 'shield\.'\]"):
        parse_override_items(["foo.x=3"])

"""The assignment rules at swarm sizes: greedy's matching is the sequential one, exactly."""

from __future__ import annotations

import pytest
import torch

import safe_coverage.policies.matching as matching
from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.policies import (
    GreedyAssignmentPolicy,
    HungarianAssignmentPolicy,
    make_controller,
)
from safe_coverage.policies.assignment import TOUR_MAX_POIS, greedy_assignment

_INF = float("inf")


def reference_greedy(cost: torch.Tensor) -> torch.Tensor:
    """The sequential greedy matching as first shipped: `N` rounds of a global argmin."""
    B, N, M = cost.shape
    c = cost.clone()
    idx = torch.full((B, N), -1, dtype=torch.long, device=cost.device)
    rows = torch.arange(B, device=cost.device)
    for _ in range(N):
        flat = c.reshape(B, N * M)
        best = flat.argmin(-1)
        ok = torch.isfinite(flat[rows, best])
        i, j = best // M, best % M
        idx[rows[ok], i[ok]] = j[ok]
        c[rows[ok], i[ok], :] = _INF
        c[rows[ok], :, j[ok]] = _INF
    return idx


def random_costs(seed: int, count: int, max_n: int = 14, max_m: int = 40):
    """Costs with ties (small integers), `inf` entries, covered columns, all-`inf` envs,
    `N > M` and `N < M`, in float32 and float64."""
    g = torch.Generator().manual_seed(seed)
    for t in range(count):
        B = int(torch.randint(1, 5, (1,), generator=g))
        N = int(torch.randint(1, max_n + 1, (1,), generator=g))
        M = int(torch.randint(1, max_m + 1, (1,), generator=g))
        if t % 3 == 0:
            c = torch.rand(B, N, M, generator=g, dtype=torch.float64)
        else:
            c = torch.randint(0, 3 if t % 3 == 1 else 30, (B, N, M), generator=g).double()
        if t % 2:
            c[torch.rand(B, N, M, generator=g) < 0.3] = _INF
        if t % 5 == 0:
            c[..., torch.rand(M, generator=g) < 0.5] = _INF  # covered PoIs
        if t % 7 == 0:
            c[int(torch.randint(0, B, (1,), generator=g))] = _INF  # an env with nothing left
        if t % 11 == 0:
            c[:, int(torch.randint(0, N, (1,), generator=g))] = _INF  # a UAV with nothing allowed
        yield c.float() if t % 4 == 3 else c


@pytest.mark.parametrize("list_length", [1, 2, 3, 64])
def test_dominant_rounds_equal_the_sequential_greedy(monkeypatch, list_length):
    # short lists run out and straddle ties all the time: every refill path is exercised
    monkeypatch.setattr(matching, "LIST_LENGTH", list_length)
    for c in random_costs(list_length, 400):
        assert torch.equal(matching._greedy_dominant(c), reference_greedy(c)), c


def test_greedy_assignment_equals_the_sequential_greedy_on_both_sides_of_the_switch():
    for c in random_costs(7, 40, max_n=2 * matching.SEQUENTIAL_UP_TO, max_m=80):
        assert torch.equal(greedy_assignment(c), reference_greedy(c))


@pytest.mark.parametrize("scenario", ["a", "d", "swarm64", "swarm256"])
def test_greedy_on_scenario_costs_equals_the_sequential_greedy(scenario):
    cfg = make_config(scenario)
    td = CoverageEnv(cfg, num_envs=2 if cfg.n_agents > 64 else 16, seed=3).reset()
    x, poi, cov = td["agents", "position"], td["poi_position"], td["poi_coverage"]
    cov = torch.where(torch.rand(cov.shape, generator=torch.Generator().manual_seed(0)) < 0.3,
                      torch.full_like(cov, cfg.coverage_target), cov)
    for cohesion in (0.0, 10.0):
        cost = GreedyAssignmentPolicy(cfg, cohesion=cohesion).cost(x, poi, cov)
        assert torch.equal(matching._greedy_dominant(cost), reference_greedy(cost))
        assert torch.equal(greedy_assignment(cost), reference_greedy(cost))


def test_candidates_restrict_each_uav_to_its_nearest_uncovered_pois():
    cfg = make_config("swarm64")
    td = CoverageEnv(cfg, num_envs=1, seed=0).reset()
    x, poi, cov = td["agents", "position"], td["poi_position"], td["poi_coverage"]
    pol = GreedyAssignmentPolicy(cfg, candidates=4)
    cost = pol.cost(x, poi, cov)
    assert (torch.isfinite(cost).sum(-1) == 4).all()
    full = GreedyAssignmentPolicy(cfg).cost(x, poi, cov)
    nearest = torch.cdist(x, poi).masked_fill(torch.isinf(full), _INF).topk(4, largest=False).indices
    assert torch.equal(cost.gather(-1, nearest), full.gather(-1, nearest))
    target, has = pol.targets(x, poi, cov)
    assert has.all() and torch.isfinite(target).all()
    with pytest.raises(ValueError, match="candidates"):
        GreedyAssignmentPolicy(cfg, candidates=0)


def test_large_teams_are_refused_where_a_rule_stops():
    with pytest.raises(ValueError, match="use greedy"):
        HungarianAssignmentPolicy(make_config("swarm1024"))
    HungarianAssignmentPolicy(make_config("swarm256"))
    assert make_config("swarm64").n_pois <= TOUR_MAX_POIS
    GreedyAssignmentPolicy(make_config("swarm64"), tour=1.0)
    with pytest.raises(ValueError, match="tour=0"):
        GreedyAssignmentPolicy(make_config("swarm256"), tour=1.0)


def test_greedy_builds_and_steps_a_team_of_1024():
    cfg = make_config("swarm1024")
    env = CoverageEnv(cfg, num_envs=1)
    td = make_controller("greedy", cfg)(env.reset())
    u = td["agents", "action"]
    assert u.shape == (1, 1024, 2) and torch.isfinite(u).all()
    assert (u.norm(dim=-1) <= cfg.u_max * (1 + 1e-6)).all()
    out = env.step(td)
    assert out["next", "agents", "position"].shape == (1, 1024, 2)

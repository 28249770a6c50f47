"""The paper's model functions and the graph utilities on values worked out by hand.

`envs/graph.py` (distances, disc-graph adjacency, Laplacian, $\\lambda_2$,
reachability) and `envs/model.py` (eq. (4)-(7), (13), (24)-(25), the safety flags),
each on small inputs whose results are written in the comments; the env-level tests
(flags on built states, rollouts) are in `tests/test_env.py`.
"""

from __future__ import annotations

import math

import pytest
import torch

from safe_coverage.envs import graph, model
from safe_coverage.envs.config import CoverageConfig

D = torch.float64


def t(*rows):
    """`t([1, 2])` is a vector, `t([1, 2], [3, 4])` a matrix."""
    return torch.tensor(rows[0] if len(rows) == 1 else rows, dtype=D)


def path_adj(n: int, weight: float = 1.0) -> torch.Tensor:
    a = torch.zeros(n, n, dtype=D)
    i = torch.arange(n - 1)
    a[i, i + 1] = a[i + 1, i] = weight
    return a


# ---------------------------------------------------------------- graph.py
def test_distances_between_two_sets():
    x = t([0.0, 0.0], [3.0, 4.0])
    y = t([0.0, 1.0], [3.0, 0.0], [-1.0, 0.0])
    assert graph.squared_distance(x, y).tolist() == [[1.0, 9.0, 1.0], [18.0, 16.0, 32.0]]
    assert graph.squared_distance(x).tolist() == [[0.0, 25.0], [25.0, 0.0]]
    assert graph.pairwise_distance(x).tolist() == [[0.0, 5.0], [5.0, 0.0]]
    assert graph.pairwise_distance(x, y)[1, 1].item() == 4.0
    batched = graph.squared_distance(torch.stack([x, x + 1]), torch.stack([y, y]))
    assert batched.shape == (2, 2, 3) and batched[1, 0].tolist() == [1.0, 5.0, 5.0]


def test_adjacency_binary_and_linear():
    x = t([0.0, 0.0], [3.0, 0.0], [6.0, 0.0], [0.0, 6.5])
    a = graph.adjacency(x, 6.0)
    # 0-1: 3 m, 1-2: 3 m, 0-2: 6 m exactly (an edge), 0-3: 6.5 m, the rest farther
    assert a.tolist() == [[0, 1, 1, 0], [1, 0, 1, 0], [1, 1, 0, 0], [0, 0, 0, 0]]
    assert a.dtype == D
    lin = graph.adjacency(x, 6.0, "linear")
    assert lin[0, 1].item() == 0.5 and lin[0, 2].item() == 0.0 and lin[0, 3].item() == 0.0
    assert lin.diagonal().eq(0).all() and lin[1, 2].item() == 0.5
    # the precomputed squared distances are the ones used
    fake = torch.full((4, 4), 1.0, dtype=D)
    assert graph.adjacency(x, 6.0, sqdist=fake).sum().item() == 12.0
    assert graph.adjacency(x, 100.0).diagonal().eq(0).all()
    with pytest.raises(ValueError, match="weights='cubic'; accepted values: 'binary', 'linear'"):
        graph.adjacency(x, 6.0, "cubic")


def test_laplacian_and_lambda2_of_known_graphs():
    p3 = path_adj(3)
    assert graph.laplacian(p3).tolist() == [[1, -1, 0], [-1, 2, -1], [0, -1, 1]]
    assert graph.algebraic_connectivity(p3).item() == pytest.approx(1.0, abs=1e-12)
    k3 = torch.ones(3, 3, dtype=D) - torch.eye(3, dtype=D)
    assert graph.algebraic_connectivity(k3).item() == pytest.approx(3.0, abs=1e-12)
    cut = torch.zeros(3, 3, dtype=D)
    cut[0, 1] = cut[1, 0] = 1.0
    lam = graph.algebraic_connectivity(torch.stack([cut, p3, 0.5 * k3]))
    assert lam.shape == (3,) and lam[0].item() == 0.0 and lam.min().item() >= 0
    assert lam[2].item() == pytest.approx(1.5, abs=1e-12)
    for n in (2, 3, 5, 8):
        assert graph.algebraic_connectivity(path_adj(n)).item() == pytest.approx(
            graph.min_connected_lambda2(n), abs=1e-12)
    assert graph.min_connected_lambda2(2) == pytest.approx(2.0)
    assert graph.min_connected_lambda2(3) == pytest.approx(1.0)
    assert graph.min_connected_lambda2(1) == math.inf == graph.min_connected_lambda2(0)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6, 9, 17])
def test_reachability_spans_the_longest_path(n):
    """A path 0 - 1 - ... - n-1 needs n - 1 hops from one end to the other."""
    r = graph.reachability(path_adj(n, 0.3))
    assert r.dtype == torch.bool and r.all()
    assert bool(graph.is_connected(path_adj(n, 0.3)))
    if n >= 2:
        cut = path_adj(n)
        cut[n - 2, n - 1] = cut[n - 1, n - 2] = 0.0
        r = graph.reachability(cut)
        assert not r[0, n - 1] and not r[n - 1, 0] and r[n - 1, n - 1]
        assert r[: n - 1, : n - 1].all() and r[n - 1].sum() == 1
        assert not bool(graph.is_connected(cut))


def test_reachability_ignores_zero_and_negative_weights():
    a = path_adj(3)
    a[0, 1] = a[1, 0] = 0.0
    r = graph.reachability(a)
    assert r.tolist() == [[True, False, False], [False, True, True], [False, True, True]]
    batched = graph.is_connected(torch.stack([path_adj(4), torch.zeros(4, 4, dtype=D)]))
    assert batched.tolist() == [True, False]


# ---------------------------------------------------------------- model.py
def test_clip_norm_scales_only_long_vectors():
    x = t([3.0, 4.0], [0.3, 0.4], [0.0, 0.0], [1.0, 0.0])
    out = model.clip_norm(x, 1.0)
    assert out[0].tolist() == pytest.approx([0.6, 0.8], rel=1e-15)
    assert out[1:].tolist() == [[0.3, 0.4], [0.0, 0.0], [1.0, 0.0]], "unchanged inside"


def test_velocity_tracking_and_double_integrator():
    v = t([0.5, 0.0])
    # a reachable command: v + dt u = v_cmd
    u = model.velocity_tracking_acceleration(t([0.0, 0.5]), v, 0.5, 1.0, 2.0)
    assert u.tolist() == [-1.0, 1.0]
    # a command beyond v_max is clipped to v_max first, then the acceleration to u_max
    u = model.velocity_tracking_acceleration(t([0.0, 10.0]), v, 0.5, 1.0, 2.0)
    assert u.tolist() == pytest.approx([-2 / 5 ** 0.5 * 1.0, 2 / 5 ** 0.5 * 2.0])
    x2, v2 = model.double_integrator_step(t([1.0, 2.0]), t([0.5, 0.0]), t([0.0, 1.0]), 0.5, 1.0)
    assert x2.tolist() == [1.25, 2.0] and v2.tolist() == [0.5, 0.5]
    x2, v2 = model.double_integrator_step(t([0.0, 0.0]), t([1.0, 0.0]), t([2.0, 0.0]), 0.5, 1.0)
    assert x2.tolist() == [0.5, 0.0] and v2.tolist() == [1.0, 0.0], "speed clipped to v_max"
    assert model.compensated_position(t([1.0, 2.0]), t([-2.0, 4.0]), 0.5).tolist() == [0.0, 4.0]


def test_sensing_quality_and_coverage_error():
    uav = t([0.0, 0.0])[None]
    poi = t([0.0, 0.0], [1.25, 0.0], [2.5, 0.0], [2.6, 0.0], [10.0, 0.0])
    q = model.sensing_quality(uav, poi, 2.0, 2.5)
    want = [2.0, 2.0 * math.exp(-0.25), 2.0 * math.exp(-1.0), 0.0, 0.0]
    assert q.shape == (1, 5) and q[0].tolist() == pytest.approx(want, rel=1e-12, abs=0)
    fake = torch.zeros(1, 5, dtype=D)
    assert model.sensing_quality(uav, poi, 2.0, 2.5, sqdist=fake).eq(2.0).all()
    assert model.coverage_error(t([5.0, 3.0, 4.0, 0.0]), 4.0).item() == 5.0
    assert model.coverage_error(t([[5.0, 4.5]]), 4.0).tolist() == [0.0]


def test_coverage_reward_terms():
    cfg = CoverageConfig(n_agents=2, n_pois=3)
    d2 = t([[9.0, 1.0, 16.0], [4.0, 25.0, 100.0]])[None]  # nearest: 2, 1, 4 m
    covered = torch.tensor([[False, True, False]])
    r = model.coverage_reward(cfg, d2, covered, torch.tensor([2]))
    assert r.tolist() == [75.0 * 2 - 1.0 * (2 + 4)]
    done = model.coverage_reward(cfg, d2, torch.ones(1, 3, dtype=torch.bool), torch.tensor([1]))
    assert done.tolist() == [1500.0 + 75.0]
    custom = cfg.replace(reward_complete=10.0, reward_poi=3.0, reward_distance=0.5)
    assert model.coverage_reward(custom, d2, covered, torch.tensor([1])).tolist() == [3.0 - 3.0]
    # per env of a batch: env 0 as above, env 1 complete
    both = model.coverage_reward(cfg, d2.expand(2, 2, 3),
                                 torch.tensor([[False, True, False], [True, True, True]]),
                                 torch.tensor([2, 1]))
    assert both.dtype == D and both.tolist() == [150.0 - 6.0, 1500.0 + 75.0]


def test_connectivity_penalty_exact_and_by_eigenvalue():
    cfg = CoverageConfig(n_agents=3)
    line = t([0.0, 0.0], [5.0, 0.0], [10.0, 0.0])            # a path: lambda_2 = 1
    split = t([0.0, 0.0], [5.0, 0.0], [12.0, 0.0])           # 1-2 is 7 m: disconnected
    pen, low = model.connectivity_penalty(cfg, torch.stack([line, split]))
    assert low.tolist() == [False, True] and pen.tolist() == [0.0, -50.0]
    # a threshold above the path's lambda_2 = 1: the eigenvalue decides
    high = cfg.replace(connectivity_threshold=0.95, connectivity_buffer=0.1)
    pen, low = model.connectivity_penalty(high, torch.stack([line, split]))
    assert low.tolist() == [True, True] and pen.tolist() == [-50.0, -50.0]
    lin = cfg.replace(laplacian_weights="linear", penalty_connectivity=7.0)
    # linear weights 1 - 5/6 on the path's two edges: lambda_2 = 1/6 < 0.2, penalised
    pen, low = model.connectivity_penalty(lin, line[None])
    assert low.tolist() == [True] and pen.tolist() == [-7.0]
    near = t([0.0, 0.0], [1.0, 0.0], [2.0, 0.0])  # a triangle, weights 5/6, 5/6, 2/3
    assert model.connectivity_penalty(lin, near[None])[1].tolist() == [False]
    fake = torch.full((1, 3, 3), 100.0, dtype=D)
    assert model.connectivity_penalty(cfg, line[None], sqdist=fake)[1].tolist() == [True]
    assert model.connectivity_penalty(cfg, line[None])[0].dtype == D


def test_connectivity_penalty_skips_eigenvalues_up_to_the_path_graphs(monkeypatch):
    """Binary weights and a threshold at or below the path graph's lambda_2: connectivity
    by reachability alone (no eigenvalues); above it, or with linear weights, lambda_2
    against the threshold, strictly."""
    cfg = CoverageConfig(n_agents=3)
    line = t([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])[None]
    at_path = cfg.replace(connectivity_threshold=graph.min_connected_lambda2(3),
                          connectivity_buffer=0.0)

    def no_eigenvalues(adj):
        raise AssertionError("eigenvalues computed")

    monkeypatch.setattr(model, "algebraic_connectivity", no_eigenvalues)
    assert model.connectivity_penalty(cfg, line)[1].tolist() == [False]
    assert model.connectivity_penalty(at_path, line)[1].tolist() == [False]
    monkeypatch.undo()
    # linear weights 1 - 3/6 on one edge of two UAVs: lambda_2 = 2 * 0.5 = 1.0 exactly
    pair = t([[0.0, 0.0], [3.0, 0.0]])[None]
    lin = CoverageConfig(n_agents=2, laplacian_weights="linear", connectivity_buffer=0.5)
    assert graph.algebraic_connectivity(graph.adjacency(pair, 6.0, "linear")).tolist() == [1.0]
    assert model.connectivity_penalty(lin.replace(connectivity_threshold=0.5), pair)[1].tolist() == [False]
    assert model.connectivity_penalty(lin.replace(connectivity_threshold=0.75), pair)[1].tolist() == [True]


def test_collision_penalty_and_flags():
    cfg = CoverageConfig(n_agents=3, n_obstacles=1)
    # pair limits: penalty below 2 R_m + psi = 0.6 m, flag below 2 R_m = 0.4 m;
    # obstacle: penalty below R_o + psi = 0.7 m, flag below R_o = 0.5 m
    d = torch.tensor([[0.0, 0.59, 0.61], [0.59, 0.0, 3.0], [0.61, 3.0, 0.0]], dtype=D)
    o = torch.tensor([[0.69], [0.71], [5.0]], dtype=D)
    pen = model.collision_penalty(cfg, (d**2)[None], (o**2)[None])
    assert pen.tolist() == [[-60.0, -30.0, 0.0]]
    assert not model.collision_flags(cfg, (d**2)[None], (o**2)[None]).item()
    d2 = d.clone()
    d2[1, 2] = d2[2, 1] = 0.39
    o2 = o.clone()
    o2[2, 0] = 0.51
    flags = model.collision_flags(cfg, torch.stack([d**2, d2**2, d**2]),
                                  torch.stack([o**2, o**2, o2**2]))
    assert flags.tolist() == [False, True, False]
    o3 = o.clone()
    o3[2, 0] = 0.49
    assert model.collision_flags(cfg, (d**2)[None], (o3**2)[None]).tolist() == [True]
    # no obstacles: only the pairs count
    none = torch.zeros(1, 3, 0, dtype=D)
    assert model.collision_penalty(cfg, (d**2)[None], none).tolist() == [[-30.0, -30.0, 0.0]]
    assert model.collision_flags(cfg, (d2**2)[None], none).tolist() == [True]
    custom = cfg.replace(penalty_collision=2.0, collision_buffer=0.05)   # limits 0.45, 0.55
    assert model.collision_penalty(custom, (d**2)[None], (o**2)[None]).tolist() == [[0.0] * 3]
    assert pen.dtype == D


def test_collision_limits_are_strict():
    """At exactly the limit distance (dyadic values, exact squares): no penalty, no flag."""
    cfg = CoverageConfig(n_agents=2, n_obstacles=1, uav_radius=0.25, collision_buffer=0.5,
                         obstacle_safe_distance=0.5)
    pair = t([[0.0, 1.0], [1.0, 0.0]])[None] ** 2          # 2 R_m + psi = 1.0 m apart
    obst = t([[1.0], [2.0]])[None] ** 2                      # R_o + psi = 1.0 m away
    assert model.collision_penalty(cfg, pair, obst).tolist() == [[0.0, 0.0]]
    closer = pair * (1 - 2**-20)
    assert model.collision_penalty(cfg, closer, obst * (1 - 2**-20)).tolist() == [[-60.0, -30.0]]
    touch = t([[0.0, 0.5], [0.5, 0.0]])[None] ** 2          # 2 R_m = 0.5 m apart
    edge = t([[0.5], [3.0]])[None] ** 2                      # R_o = 0.5 m away
    assert model.collision_flags(cfg, touch, edge).tolist() == [False]
    assert model.collision_flags(cfg, touch * (1 - 2**-20), edge).tolist() == [True]
    assert model.collision_flags(cfg, touch, edge * (1 - 2**-20)).tolist() == [True]


def test_connectivity_radius_buffer_fires_inside_the_safe_set():
    """R^con with delta > 0 pays while a link of the team's spanning tree is longer than
    R_c - delta, though the team is connected at R_c; delta = 0 pays only when it is not."""
    cfg = CoverageConfig()  # R_c = 6
    def line(gap):
        return torch.tensor([[0.0, 0.0], [gap, 0.0], [2 * gap, 0.0], [3 * gap, 0.0]],
                            dtype=torch.float64)

    xs = torch.stack([line(5.4), line(5.6), line(6.1)])
    assert model.connectivity_penalty(cfg, xs)[1].tolist() == [False, False, True]
    buffered = cfg.replace(connectivity_radius_buffer=0.5)  # the graph at 5.5 m
    pen, low = model.connectivity_penalty(buffered, xs)
    assert low.tolist() == [False, True, True]
    assert pen.tolist() == [0.0, -cfg.penalty_connectivity, -cfg.penalty_connectivity]
    # a team with one stretched link but a short spanning tree does not pay
    square = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [0.0, 5.0]]], dtype=torch.float64)
    assert model.connectivity_penalty(buffered, square)[1].tolist() == [False]
    with pytest.raises(ValueError, match="connectivity_radius_buffer"):
        CoverageConfig(connectivity_radius_buffer=6.0)
    with pytest.raises(ValueError, match="connectivity_radius_buffer"):
        CoverageConfig(connectivity_radius_buffer=-0.1)

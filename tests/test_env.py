from __future__ import annotations

import functools
import math
import warnings

import _geometry as ref
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from safe_coverage.envs import (
    ConfigError,
    CoverageConfig,
    CoverageEnv,
    ObservationLayout,
    make_config,
)
from safe_coverage.envs.graph import (
    adjacency,
    algebraic_connectivity,
    is_connected,
    min_connected_lambda2,
    reachability,
)
from safe_coverage.envs.model import sensing_quality

DT = torch.float64


def make(n_envs=1, **kw):
    return CoverageEnv(num_envs=n_envs, seed=0, dtype=DT, **kw)


def zero_action(env):
    return env.full_action_spec.zero()


# ----------------------------------------------------------------------------- equations
def test_sensing_quality_eq5():
    uav = torch.tensor([[0.0, 0.0]], dtype=DT)
    poi = torch.tensor([[0.0, 0.0], [2.5, 0.0], [2.6, 0.0], [1.0, 1.0]], dtype=DT)
    q = sensing_quality(uav, poi, peak=2.0, radius=2.5)[0]
    assert q[0] == pytest.approx(2.0)
    assert q[1] == pytest.approx(2.0 * math.exp(-1.0))  # d = R_s is inside
    assert q[2] == 0.0
    assert q[3] == pytest.approx(2.0 * math.exp(-2.0 / 6.25))


def test_lambda2_path_graph_and_components():
    x = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [15.0, 0.0]]], dtype=DT)
    adj = adjacency(x, 6.0)
    assert algebraic_connectivity(adj).item() == pytest.approx(2 - math.sqrt(2), abs=1e-12)
    assert bool(is_connected(adj))
    assert min_connected_lambda2(4) == pytest.approx(2 - math.sqrt(2))
    x2 = x.clone()
    x2[0, 3, 0] = 30.0
    adj2 = adjacency(x2, 6.0)
    assert algebraic_connectivity(adj2).item() == pytest.approx(0.0, abs=1e-12)
    assert not bool(is_connected(adj2))
    reach = reachability(adj2)[0]
    assert reach[0, :3].all() and not reach[0, 3] and reach[3, 3]
    # complete graph K4: lambda_2 = N
    k4 = adjacency(torch.tensor([[[0.0, 0], [1, 0], [0, 1], [1, 1]]], dtype=DT), 6.0)
    assert algebraic_connectivity(k4).item() == pytest.approx(4.0)


def test_linear_weights():
    x = torch.tensor([[[0.0, 0.0], [3.0, 0.0]]], dtype=DT)
    a = adjacency(x, 6.0, "linear")
    assert a[0, 0, 1].item() == pytest.approx(0.5)
    with pytest.raises(ValueError, match="binary"):
        adjacency(x, 6.0, "nope")


def test_dynamics_and_coverage_accumulation():
    env = make(n_pois=2, max_steps=10)
    env.reset()
    pos = torch.tensor([[[5.0, 5.0], [5.0, 6.0], [6.0, 5.0], [6.0, 6.0]]], dtype=DT)
    vel = torch.tensor([[[1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]], dtype=DT)
    poi = torch.tensor([[[15.5, 5.0], [19.0, 19.0]]], dtype=DT)
    env.set_state(position=pos, velocity=vel, poi=poi, coverage=torch.zeros(1, 2, dtype=DT))
    td = TensorDict({}, [1])
    u = torch.zeros(1, 4, 2, dtype=DT)
    u[0, 0] = torch.tensor([2.0, 0.0])  # would give v = 2 > v_max -> clipped to 1
    u[0, 1] = torch.tensor([0.0, 1.0])
    td.set(("agents", "action"), u)
    out = env.step(td)["next"]
    p1 = out["agents", "position"][0]
    v1 = out["agents", "velocity"][0]
    assert torch.allclose(p1[0], torch.tensor([5.5, 5.0], dtype=DT))  # x + dt v (old v)
    assert torch.allclose(v1[0], torch.tensor([1.0, 0.0], dtype=DT))  # ||v|| <= v_max
    assert torch.allclose(v1[1], torch.tensor([0.0, 0.5], dtype=DT))  # v + dt u
    # coverage adds P at the new positions; PoI 0 is 10 m away from UAV 0 -> 0
    assert out["poi_coverage"][0].tolist() == [0.0, 0.0]
    # move a UAV on top of PoI 0: two steps at S_c=2 reach C*=4 -> covered
    env.set_state(position=torch.tensor([[[15.5, 5.0], [14.0, 6.0], [14.0, 4.0], [13.0, 5.0]]], dtype=DT),
                  velocity=torch.zeros(1, 4, 2, dtype=DT))
    td.set(("agents", "action"), torch.zeros(1, 4, 2, dtype=DT))
    out = env.step(td)["next"]
    expected = 2.0 + sum(2.0 * math.exp(-d2 / 6.25) for d2 in (1.5**2 + 1, 1.5**2 + 1, 2.5**2))
    assert out["poi_coverage"][0, 0].item() == pytest.approx(expected)
    assert out["coverage_error"][0, 0].item() == pytest.approx(max(0.0, 4.0 - expected) + 4.0)


def test_reward_eq25_and_termination():
    cfg = dict(n_pois=2, max_steps=50)
    env = make(**cfg)
    env.reset()
    pos = torch.tensor([[[10.0, 10.0], [10.0, 11.0], [11.0, 10.0], [11.0, 11.0]]], dtype=DT)
    poi = torch.tensor([[[10.0, 10.0], [10.0, 16.0]]], dtype=DT)
    cov = torch.tensor([[3.5, 0.0]], dtype=DT)  # PoI 0 completes this step, PoI 1 stays open
    env.set_state(position=pos, velocity=torch.zeros(1, 4, 2, dtype=DT), poi=poi, coverage=cov)
    td = TensorDict({("agents", "action"): torch.zeros(1, 4, 2, dtype=DT)}, [1])
    out = env.step(td)["next"]
    # R^s for one new PoI, minus R^d * distance of the nearest UAV (10,11)->(10,16) = 5
    # neighbours are 1 m apart: no collision buffer hit (2 R_m + psi = 0.6)
    r = out["agents", "reward"][0, :, 0]
    assert torch.allclose(r, torch.full((4,), 75.0 - 5.0, dtype=DT))
    assert not out["terminated"].item()
    # complete the last PoI: R^a + R^s, and the episode terminates
    env.set_state(position=torch.tensor([[[10.0, 16.0], [10.0, 15.0], [11.0, 16.0], [11.0, 15.0]]], dtype=DT),
                  coverage=torch.tensor([[4.0, 3.9]], dtype=DT))
    out = env.step(td)["next"]
    assert torch.allclose(out["agents", "reward"][0, :, 0], torch.full((4,), 1500.0 + 75.0, dtype=DT))
    assert out["terminated"].item() and out["done"].item() and not out["truncated"].item()


def test_collision_and_connectivity_penalties_at_buffer_edges():
    env = make(n_pois=1, max_steps=50)
    env.reset()
    cfgv = env.config
    edge = 2 * cfgv.uav_radius + cfgv.collision_buffer  # 0.6
    poi = torch.tensor([[[10.0, 10.0]]], dtype=DT)
    cov = torch.tensor([[4.0]], dtype=DT)  # already covered: no distance term, no R^s

    def reward_for(pos):
        env.set_state(position=pos, velocity=torch.zeros(1, 4, 2, dtype=DT), poi=poi, coverage=cov)
        td = TensorDict({("agents", "action"): torch.zeros(1, 4, 2, dtype=DT)}, [1])
        return env.step(td)["next", "agents", "reward"][0, :, 0] - 1500.0  # all covered -> R^a

    base = torch.tensor([[5.0, 5.0], [5.0, 8.0], [8.0, 5.0], [8.0, 8.0]], dtype=DT)
    inside = base.clone()
    inside[1] = inside[0] + torch.tensor([edge - 1e-6, 0.0], dtype=DT)
    r = reward_for(inside.unsqueeze(0))
    assert r.tolist() == pytest.approx([-30.0, -30.0, 0.0, 0.0])
    outside = base.clone()
    outside[1] = outside[0] + torch.tensor([edge + 1e-6, 0.0], dtype=DT)
    assert reward_for(outside.unsqueeze(0)).tolist() == pytest.approx([0.0] * 4)
    # a UAV beyond R_c from everyone on xi: the whole team pays R^c
    apart = base.clone()
    apart[3] = torch.tensor([18.0, 18.0], dtype=DT)
    assert reward_for(apart.unsqueeze(0)).tolist() == pytest.approx([-50.0] * 4)


def test_obstacle_penalty_and_collision_flag():
    env = make(n_pois=1, n_obstacles=1, obstacle_positions=((2.0, 2.0),))
    env.reset()
    pos = torch.tensor([[[2.0, 2.5 + 0.1], [10.0, 10.0], [10.0, 11.0], [11.0, 10.0]]], dtype=DT)
    env.set_state(position=pos, velocity=torch.zeros(1, 4, 2, dtype=DT),
                  poi=torch.tensor([[[10.0, 10.0]]], dtype=DT), coverage=torch.tensor([[4.0]], dtype=DT))
    td = TensorDict({("agents", "action"): torch.zeros(1, 4, 2, dtype=DT)}, [1])
    out = env.step(td)["next"]
    r = out["agents", "reward"][0, :, 0] - 1500.0
    # UAV 0 is 0.6 from the obstacle: inside R_o + psi = 0.7, and disconnected from the team
    assert r.tolist() == pytest.approx([-30.0 - 50.0, -50.0, -50.0, -50.0])
    assert not out["collision"].item()
    env.set_state(position=torch.tensor([[[2.0, 2.4], [10.0, 10.0], [10.0, 10.3], [11.0, 10.0]]], dtype=DT))
    out = env.step(td)["next"]
    assert out["collision"].item()  # obstacle closer than R_o and UAVs 1, 2 closer than 2 R_m


# ----------------------------------------------------------------------------- observation
def test_observation_layout_and_component_masking():
    env = make(n_pois=3, n_obstacles=1, obstacle_positions=((3.0, 3.0),), normalize_observations=False)
    env.reset()
    pos = torch.tensor([[[3.0, 4.0], [5.0, 4.0], [7.0, 4.0], [18.0, 18.0]]], dtype=DT)
    vel = torch.tensor([[[0.1, 0.0], [0.2, 0.0], [0.3, 0.0], [0.4, 0.0]]], dtype=DT)
    poi = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]], dtype=DT)
    cov = torch.tensor([[0.0, 1.0, 5.0]], dtype=DT)
    td = env.set_state(position=pos, velocity=vel, poi=poi, coverage=cov)
    obs = td["agents", "observation"]
    layout = env.layout
    assert obs.shape == (1, 4, layout.dim)
    assert layout.core_dim == 4 * 4 + 3 * 3 + 2 * 1
    parts = layout.split(obs)
    assert torch.allclose(parts["own_position"][0], pos[0])
    assert torch.allclose(parts["own_velocity"][0], vel[0])
    # agent 0 sees the obstacle (1 m away), agent 2 does not (4.1 m > R_s)
    assert parts["obstacle_visible"][0, :, 0].tolist() == [1.0, 1.0, 0.0, 0.0]
    assert torch.allclose(parts["obstacle_position"][0, 0, 0], torch.tensor([3.0, 3.0], dtype=DT))
    assert parts["obstacle_position"][0, 2].abs().sum() == 0
    # agent 0's others are 1, 2, 3; 3 is in another component
    assert parts["other_known"][0, 0].tolist() == [1.0, 1.0, 0.0]
    assert torch.allclose(parts["other_position"][0, 0, :2], pos[0, 1:3])
    assert parts["other_position"][0, 0, 2].abs().sum() == 0
    assert torch.allclose(parts["other_velocity"][0, 0, :2], vel[0, 1:3])
    # agent 3 knows nobody
    assert parts["other_known"][0, 3].tolist() == [0.0, 0.0, 0.0]
    assert torch.allclose(parts["poi_position"][0, 1], poi[0])
    assert parts["poi_remaining"][0, 0].tolist() == [4.0, 3.0, 0.0]
    # normalised variant scales by area, v_max and C*
    env_n = make(n_pois=3, n_obstacles=1, obstacle_positions=((3.0, 3.0),))
    env_n.reset()
    tdn = env_n.set_state(position=pos, velocity=vel, poi=poi, coverage=cov)
    pn = env_n.layout.split(tdn["agents", "observation"])
    assert torch.allclose(pn["own_position"][0], pos[0] / 20.0)
    assert pn["poi_remaining"][0, 0].tolist() == pytest.approx([1.0, 0.75, 0.0])
    with pytest.raises(ValueError, match="dims"):
        layout.split(obs[..., :-1])


# ----------------------------------------------------------------------------- TorchRL
@pytest.mark.parametrize("scenario", ["a", "b", "c", "d", "lab"])
def test_specs(scenario):
    env = CoverageEnv(scenario=scenario, num_envs=3, seed=0)
    check_env_specs(env)
    td = env.rollout(4)
    N, M, K = env.config.n_agents, env.config.n_pois, env.config.n_obstacles
    assert td["agents", "observation"].shape == (3, 4, N, env.config.obs_dim)
    assert td["next", "agents", "reward"].shape == (3, 4, N, 1)
    assert td["poi_position"].shape == (3, 4, M, 2)
    assert td["obstacle_position"].shape == (3, 4, K, 2)
    for key in ("lambda2", "connected", "collision", "done", "terminated", "truncated"):
        assert td["next", key].shape == (3, 4, 1)


def test_discrete_variant():
    env = CoverageEnv(num_envs=2, seed=0, action_type="discrete", n_action_directions=4)
    check_env_specs(env)
    assert env.action_table.shape == (5, 2)
    assert torch.allclose(env.action_table[1], torch.tensor([2.0, 0.0]))
    td = env.reset()
    td.set(("agents", "action"), torch.tensor([[1, 0, 0, 0], [0, 0, 0, 3]]))
    out = env.step(td)["next"]
    assert torch.allclose(out["agents", "velocity"][0, 0], torch.tensor([1.0, 0.0]))
    assert torch.allclose(out["agents", "velocity"][1, 3], torch.tensor([-1.0, 0.0]), atol=1e-6)
    td.set(("agents", "action"), torch.full((2, 4), 5))
    with pytest.raises(ValueError, match="agents.*action"):
        env.step(td)


def test_serial_and_parallel_envs():
    make_env = functools.partial(CoverageEnv, num_envs=2, seed=0)
    for penv in (SerialEnv(2, make_env), ParallelEnv(2, make_env, mp_start_method="spawn")):
        try:
            check_env_specs(penv)
            td = penv.rollout(3)
            assert td["next", "agents", "reward"].shape == (2, 2, 3, 4, 1)
        finally:
            penv.close()


def test_partial_reset():
    env = make(n_envs=3)
    td = env.reset()
    td.set(("agents", "action"), env.full_action_spec.rand()["agents", "action"])
    td = env.step(td)["next"]
    before = td["agents", "position"].clone()
    mask = torch.tensor([[False], [True], [False]])
    td.set("_reset", mask)
    out = env.reset(td)
    after = out["agents", "position"]
    assert torch.equal(after[0], before[0]) and torch.equal(after[2], before[2])
    assert not torch.equal(after[1], before[1])
    assert (out["agents", "velocity"][1] == 0).all()
    assert out["step_count"][:, 0].tolist() == [1, 0, 1]


def test_seeding_reproducible():
    def roll(seed):
        env = CoverageEnv(num_envs=4, seed=seed)
        torch.manual_seed(0)
        return env.rollout(5)

    a, b, c = roll(1), roll(1), roll(2)
    assert torch.equal(a["poi_position"], b["poi_position"])
    assert torch.equal(a["next", "agents", "observation"], b["next", "agents", "observation"])
    assert not torch.equal(a["poi_position"], c["poi_position"])
    env = CoverageEnv(num_envs=2)
    env.set_seed(7)
    p1 = env.reset()["poi_position"]
    env.set_seed(7)
    assert torch.equal(p1, env.reset()["poi_position"])


@pytest.mark.parametrize("scenario", ["a", "c", "d", "lab"])
def test_initial_state_satisfies_constraints(scenario):
    env = CoverageEnv(scenario=scenario, num_envs=2000, seed=3)
    td = env.reset()
    cfg = env.config
    x = td["agents", "position"]
    assert td["connected"].all() and not td["collision"].any()
    assert (td["agents", "velocity"] == 0).all()
    d = (x.unsqueeze(2) - x.unsqueeze(1)).norm(dim=-1) + torch.eye(cfg.n_agents) * 1e9
    assert d.min() >= 2 * cfg.uav_radius
    if cfg.n_obstacles:
        d_ob = (x.unsqueeze(2) - td["obstacle_position"].unsqueeze(1)).norm(dim=-1)
        assert d_ob.min() >= cfg.obstacle_safe_distance
    assert (td["lambda2"] > 0).all()


@pytest.mark.parametrize("layout", ["uniform", "clustered", "scattered", "boundary"])
def test_poi_layouts_inside_area(layout):
    env = CoverageEnv(num_envs=200, seed=0, poi_layout=layout)
    p = env.reset()["poi_position"]
    assert (p >= 0).all() and (p <= env.config.area_size).all()
    if layout == "boundary":
        L = env.config.area_size
        edge = torch.minimum(p, L - p).amin(-1)
        assert (edge <= 1.0 + 1e-6).all()


def test_truncation_at_horizon():
    env = make(n_envs=2, max_steps=3)
    td = env.rollout(10, break_when_any_done=True)
    assert td.shape == (2, 3)
    assert td["next", "truncated"][:, -1].all() and not td["next", "terminated"].any()


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "field, value, match",
    [
        ("sensing_radius", 0.0, "sensing_radius"),
        ("uav_radius", -1.0, "uav_radius"),
        ("near_radius", 6.0, "near_radius"),
        ("u_max", 1.0, "u_max"),
        ("n_agents", 40, "too many UAVs"),
        ("laplacian_weights", "cubic", "laplacian_weights"),
        ("dt", float("nan"), "dt"),
        ("spawn_size", 5.0, "spawn_size"),
    ],
)
def test_invalid_config(field, value, match):
    with pytest.raises(ConfigError, match=match):
        make_config("a", **{field: value})


def test_unknown_field_and_scenario():
    with pytest.raises(ConfigError, match="valid fields"):
        CoverageEnv(sensing_radus=2.0)
    with pytest.raises(ConfigError, match="available"):
        make_config("z")


def test_lemma2_warning():
    with pytest.warns(UserWarning, match="Lemma 2"):
        CoverageConfig(v_max=1.5, u_max=3.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        CoverageConfig()


def test_bad_actions_raise_with_key():
    env = make(n_envs=2)
    env.reset()
    td = TensorDict({("agents", "action"): torch.zeros(2, 3, 2, dtype=DT)}, [2])
    with pytest.raises(ValueError, match=r"agents.*action.*shape"):
        env.step(td)
    a = torch.zeros(2, 4, 2, dtype=DT)
    a[1, 2, 0] = float("nan")
    td = TensorDict({("agents", "action"): a}, [2])
    with pytest.raises(ValueError, match=r"agents.*action.*NaN"):
        env.step(td)


def test_fixed_obstacle_in_start_square_fails():
    with pytest.raises(ValueError, match="obstacle_positions"):
        CoverageEnv(n_obstacles=1, obstacle_positions=((10.0, 10.0),))


def test_layout_helper_standalone():
    layout = ObservationLayout(n_agents=3, n_pois=2, n_obstacles=0)
    assert layout.dim == 4 * 3 + 3 * 2 + 2
    assert list(layout.slices)[0] == "own_position"


def test_float64_state():
    env = CoverageEnv(num_envs=2, dtype=torch.float64, seed=0)
    assert env.rollout(2)["agents", "position"].dtype == torch.float64


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_env_specs_and_rollout_match_cpu():
    env = CoverageEnv(num_envs=2, device="cuda", seed=0)
    check_env_specs(env)
    cpu = CoverageEnv(num_envs=2, seed=0, dtype=DT).rollout(3)
    gpu = CoverageEnv(num_envs=2, device="cuda", seed=0, dtype=DT).rollout(3)
    assert gpu["next", "agents", "position"].device.type == "cuda"
    torch.testing.assert_close(gpu["next", "agents", "position"].cpu(),
                               cpu["next", "agents", "position"])


# ----------------------------------------------------------------------------- safety flags
def _flags(env, pos, obstacles=None):
    state = {"position": pos, "velocity": torch.zeros_like(pos)}
    if obstacles is not None:
        state["obstacles"] = obstacles
    td = env.set_state(**state)
    return td["connected"].squeeze(-1), td["collision"].squeeze(-1)


def test_connected_flag_on_built_states():
    """``connected`` is the disc graph's connectivity on the true positions (R_c inclusive),
    on states built to be connected, split in two components, or with one UAV away."""
    env = make(n_envs=5, n_agents=4)
    rc = env.config.comm_radius
    chain = torch.tensor([[0.0, 0.0], [rc, 0.0], [2 * rc, 0.0], [3 * rc, 0.0]], dtype=DT)
    pos = (chain + 1.0).expand(5, 4, 2).clone()
    pos[1, 3, 0] += 1e-6  # the last link just beyond R_c
    pos[2, 2:, 0] += 0.5  # two components {0, 1} and {2, 3}
    pos[3, 0] = torch.tensor([1.0, 1.0 + rc + 1e-3], dtype=DT)  # UAV 0 off the chain's end
    pos[4, 0] = pos[4, 1] + torch.tensor([0.0, rc], dtype=DT)  # UAV 0 on a branch at R_c
    connected, collision = _flags(env, pos)
    assert connected.tolist() == [True, False, False, False, True]
    assert not collision.any()
    assert connected.tolist() == ref.connected(pos, rc).tolist()


def test_collision_flag_on_built_states():
    """``collision``: a pair closer than 2 R_m or a UAV closer than R_o to an obstacle
    (strict), on states built to collide; the lambda2 key agrees with ``connected``."""
    env = make(n_envs=6, n_agents=3, n_obstacles=1, obstacle_positions=((15.0, 15.0),))
    rm, ro = env.config.uav_radius, env.config.obstacle_safe_distance
    # on y = 0 the distances 2 R_m and R_o are exact in floating point
    pos = torch.tensor([[5.0, 0.0], [7.0, 0.0], [9.0, 0.0]], dtype=DT).expand(6, 3, 2).clone()
    obst = torch.tensor([[[15.0, 15.0]]], dtype=DT).expand(6, 1, 2).clone()
    pos[1, 2] = pos[1, 0] + torch.tensor([2 * rm - 1e-6, 0.0], dtype=DT)  # pair (0, 2) overlaps
    pos[2, 2] = pos[2, 1] + torch.tensor([0.0, 2 * rm], dtype=DT)  # touching is not a collision
    obst[3, 0] = pos[3, 1] + torch.tensor([0.0, ro - 1e-6], dtype=DT)  # UAV 1 inside R_o
    obst[4, 0] = pos[4, 1] + torch.tensor([ro, 0.0], dtype=DT)  # on R_o: not a collision
    pos[5, 1] = pos[5, 0]  # two UAVs at the same point
    connected, collision = _flags(env, pos, obst)
    assert collision.tolist() == [False, True, False, True, False, True]
    expect = (ref.min_pair_distance(pos) < 2 * rm) | (ref.min_obstacle_distance(pos, obst) < ro)
    assert collision.tolist() == expect.tolist()
    assert connected.all()


def test_pairwise_distance_matches_numpy():
    from safe_coverage.envs.graph import pairwise_distance

    g = torch.Generator().manual_seed(2)
    x, y = torch.rand(5, 3, 2, generator=g, dtype=DT), torch.rand(5, 4, 2, generator=g, dtype=DT)
    want = ((x.numpy()[:, :, None] - y.numpy()[:, None]) ** 2).sum(-1) ** 0.5
    assert torch.allclose(pairwise_distance(x, y), torch.from_numpy(want))
    assert torch.allclose(pairwise_distance(x), torch.cdist(x, x))


def test_flags_match_the_referee_on_random_states():
    """On random states (a third of them disconnected, some colliding) both flags equal
    the independent numpy check, and ``lambda2 > 0`` exactly where connected."""
    g = torch.Generator().manual_seed(7)
    env = make(n_envs=256, n_agents=4, n_obstacles=2, obstacle_positions=((3.0, 17.0), (17.0, 3.0)))
    pos = 4.0 + 9.0 * torch.rand(256, 4, 2, generator=g, dtype=DT)
    pos[:32, 1] = pos[:32, 0] + 0.1 * torch.rand(32, 2, generator=g, dtype=DT)
    obst = 4.0 + 9.0 * torch.rand(256, 2, 2, generator=g, dtype=DT)
    td = env.set_state(position=pos, velocity=torch.zeros_like(pos), obstacles=obst)
    want_conn = ref.connected(pos, env.config.comm_radius)
    want_col = ((ref.min_pair_distance(pos) < 2 * env.config.uav_radius)
                | (ref.min_obstacle_distance(pos, obst) < env.config.obstacle_safe_distance))
    assert 0.2 < want_conn.mean() < 0.8 and 0.1 < want_col.mean() < 0.9
    assert td["connected"].squeeze(-1).numpy().tolist() == want_conn.tolist()
    assert td["collision"].squeeze(-1).numpy().tolist() == want_col.tolist()
    assert ((td["lambda2"].squeeze(-1) > 1e-9).numpy() == want_conn).all()
    # the flags of a step are those of the state the step lands in
    step = env.step(TensorDict({("agents", "action"): torch.zeros(256, 4, 2, dtype=DT)}, [256]))
    assert step["next", "connected"].squeeze(-1).numpy().tolist() == want_conn.tolist()
    assert step["next", "collision"].squeeze(-1).numpy().tolist() == want_col.tolist()


def test_relative_observation_frame():
    kw = dict(n_pois=3, n_obstacles=1, obstacle_positions=((3.0, 3.0),), normalize_observations=False)
    env = make(observation_frame="relative", **kw)
    env.reset()
    pos = torch.tensor([[[3.0, 4.0], [5.0, 4.0], [7.0, 4.0], [18.0, 18.0]]], dtype=DT)
    vel = torch.tensor([[[0.1, 0.0], [0.2, 0.0], [0.3, 0.0], [0.4, 0.0]]], dtype=DT)
    poi = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]], dtype=DT)
    td = env.set_state(position=pos, velocity=vel, poi=poi, coverage=torch.zeros(1, 3, dtype=DT))
    parts = env.layout.split(td["agents", "observation"])
    assert torch.allclose(parts["own_position"][0, 1], pos[0, 1])
    assert torch.allclose(parts["poi_position"][0, 1], poi[0] - pos[0, 1])
    assert torch.allclose(parts["other_position"][0, 1, 0], pos[0, 0] - pos[0, 1])
    assert torch.allclose(parts["other_velocity"][0, 1, 0], vel[0, 0])
    assert torch.allclose(parts["obstacle_position"][0, 0, 0], torch.tensor([0.0, -1.0], dtype=DT))
    assert parts["other_position"][0, 0, 2].abs().sum() == 0  # unknown stays 0


def test_nearest_poi_order():
    env = make(n_pois=3, normalize_observations=False, poi_order="nearest", observation_frame="relative")
    env.reset()
    pos = torch.tensor([[[3.0, 4.0], [5.0, 4.0], [7.0, 4.0], [6.0, 6.0]]], dtype=DT)
    poi = torch.tensor([[[1.0, 4.0], [8.0, 4.0], [3.0, 5.0]]], dtype=DT)
    cov = torch.tensor([[0.0, 1.0, 5.0]], dtype=DT)  # PoI 2 is covered
    td = env.set_state(position=pos, velocity=torch.zeros(1, 4, 2, dtype=DT), poi=poi, coverage=cov)
    parts = env.layout.split(td["agents", "observation"])
    # UAV 0 at (3,4): uncovered PoI 0 (d=2) before PoI 1 (d=5); covered PoI 2 last (d=1)
    assert torch.allclose(parts["poi_position"][0, 0], (poi[0, [0, 1, 2]] - pos[0, 0]))
    assert parts["poi_remaining"][0, 0].tolist() == [4.0, 3.0, 0.0]
    # UAV 2 at (7,4): PoI 1 (d=1) first
    assert torch.allclose(parts["poi_position"][0, 2, 0], poi[0, 1] - pos[0, 2])


def test_observe_agent_id_appends_one_hot():
    base = make(n_pois=3)
    env = make(n_pois=3, observe_agent_id=True)
    assert env.layout.dim == base.layout.dim + 4
    obs = env.reset()["agents", "observation"]
    parts = env.layout.split(obs)
    assert torch.equal(parts["agent_id"][0], torch.eye(4, dtype=obs.dtype))
    # the rest of the observation is the env's without the option
    assert torch.equal(obs[..., : base.layout.dim], base.reset()["agents", "observation"])
    check_env_specs(env)
    with pytest.raises(ConfigError, match="observe_agent_id"):
        make_config("a", observe_agent_id="yes")


def test_potential_shaping_rewards_the_distance_closed_and_ends_at_zero():
    g = 0.9
    env = make(n_pois=2, max_steps=50, reward_distance_form="potential", reward_shaping_gamma=g)
    env.reset()
    poi = torch.tensor([[[10.0, 10.0], [10.0, 16.0]]], dtype=DT)
    start = torch.tensor([[[10.0, 10.0], [10.0, 11.0], [11.0, 10.0], [11.0, 11.0]]], dtype=DT)
    cov = torch.tensor([[3.5, 0.0]], dtype=DT)  # PoI 0 completes this step, PoI 1 stays open
    vel = torch.zeros(1, 4, 2, dtype=DT)
    vel[0, 1, 1] = 1.0  # UAV 1 flies towards PoI 1 at 1 m/s
    env.set_state(position=start, velocity=vel, poi=poi, coverage=cov)
    u = torch.zeros(1, 4, 2, dtype=DT)
    out = env.step(TensorDict({("agents", "action"): u}, [1]))["next"]
    y1 = env.get_state()["position"][0, 1, 1].item()
    assert y1 == pytest.approx(11.0 + env.config.dt)
    d_before, d_after = 5.0, 16.0 - y1  # PoI 1's nearest UAV (UAV 1) before / after
    phi_before, phi_after = -d_before, -d_after  # R^d = 1; PoI 0 is covered at t_k
    r = out["agents", "reward"][0, 0, 0].item()
    assert r == pytest.approx(75.0 + g * phi_after - phi_before, abs=1e-9)
    # the last PoI completes: Phi(s') = 0, so the term is -Phi(s) alone
    env.set_state(position=torch.tensor([[[10.0, 16.0], [10.0, 15.0], [11.0, 16.0], [11.0, 15.0]]],
                                        dtype=DT), velocity=torch.zeros(1, 4, 2, dtype=DT),
                  coverage=torch.tensor([[4.0, 3.9]], dtype=DT))
    out = env.step(TensorDict({("agents", "action"): torch.zeros(1, 4, 2, dtype=DT)}, [1]))["next"]
    assert out["agents", "reward"][0, 0, 0].item() == pytest.approx(1500.0 + 75.0 - 0.0, abs=1e-9)


def test_potential_shaping_telescopes_over_an_episode():
    # with gamma = 1 the distance terms of an episode sum to Phi(s_T) - Phi(s_0)
    from safe_coverage.envs.model import distance_potential

    kw = dict(n_pois=6, max_steps=12, reward_complete=0.0, reward_poi=0.0,
              penalty_connectivity=0.0, penalty_collision=0.0)
    env = make(reward_distance_form="potential", reward_shaping_gamma=1.0, **kw)
    td = env.reset()
    s0 = env.get_state()
    phi0 = distance_potential(env.config, torch.cdist(s0["position"], s0["poi"]).square(),
                              s0["coverage"] >= env.config.coverage_target)
    gen = torch.Generator().manual_seed(0)
    total = 0.0
    for _ in range(12):
        a = torch.rand(1, 4, 2, generator=gen, dtype=DT) * 2 - 1
        td.set(("agents", "action"), a)
        out = env.step(td)["next"]
        total += out["agents", "reward"][0, 0, 0].item()
        td = out
    s = env.get_state()
    phi = distance_potential(env.config, torch.cdist(s["position"], s["poi"]).square(),
                             s["coverage"] >= env.config.coverage_target)
    assert total == pytest.approx((phi - phi0).item(), rel=1e-9, abs=1e-9)


def test_shaping_settings_are_checked():
    from safe_coverage.envs import ConfigError
    from safe_coverage.training import TrainConfig, TrainConfigError

    with pytest.raises(ConfigError, match="reward_distance_form"):
        make(reward_distance_form="bonus")
    with pytest.raises(ConfigError, match="reward_shaping_gamma"):
        make(reward_shaping_gamma=0.0)
    with pytest.raises(TrainConfigError, match="env.reward_shaping_gamma=0.95"):
        TrainConfig(gamma=0.95, env_overrides={"reward_distance_form": "potential"})
    TrainConfig(gamma=0.95, env_overrides={"reward_distance_form": "potential",
                                           "reward_shaping_gamma": 0.95})

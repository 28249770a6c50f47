"""The coverage task at any team size: start layouts, the swarm family, the local observation."""

from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from safe_coverage.envs import (
    ConfigError,
    CoverageEnv,
    LocalObservationLayout,
    make_config,
    scenario_names,
    swarm_scenario_names,
)
from safe_coverage.envs.graph import (
    DENSE_REACHABILITY_MAX,
    adjacency,
    component_labels,
    is_connected,
    reachability,
    squared_distance,
)

F64 = torch.float64


def _check_start(env: CoverageEnv, td) -> None:
    """Separated, connected with the margin, inside the area, clear of obstacles, at rest."""
    cfg = env.config
    p = td["agents", "position"].to(F64)
    n = p.shape[1]
    d2 = squared_distance(p) + torch.eye(n, dtype=F64) * 1e9
    assert float(d2.amin().sqrt()) >= cfg.spawn_spacing * (1 - 1e-6)
    assert bool(is_connected(adjacency(p, cfg.comm_radius - cfg.spawn_margin)).all())
    assert bool(((p >= cfg.uav_radius - 1e-6) & (p <= cfg.area_size - cfg.uav_radius + 1e-6)).all())
    ob = td["obstacle_position"].to(F64)
    if ob.shape[1]:
        need = cfg.obstacle_safe_distance + cfg.spawn_margin
        assert float(squared_distance(ob, p).amin().sqrt()) >= need * (1 - 1e-6)
    assert not td["agents", "velocity"].any()
    assert bool(td["connected"].all()) and not bool(td["collision"].any())


# the tightest accepted layouts: the closest approach at 2 R_m + spawn_margin, the longest
# link just under R_c - spawn_margin (R_m = 0.2, spawn_margin = 0.2, R_c = 6)
LAYOUTS = [
    dict(spawn_layout="lattice"),
    dict(spawn_layout="lattice", lattice_spacing=1.0, lattice_jitter=0.2),  # closest 0.6
    dict(spawn_layout="lattice", lattice_spacing=4.8, lattice_jitter=0.3),  # link 5.44 + 0.2
    dict(spawn_layout="lattice", lattice_spacing=0.6, lattice_jitter=0.0),  # exact grid, 0.6
    dict(spawn_layout="random_connected"),
    dict(spawn_layout="random_connected", growth_radius=5.79),
    dict(spawn_layout="random_connected", growth_radius=0.61),
    dict(spawn_layout="lattice", spawn_region="random"),
    dict(spawn_layout="random_connected", spawn_region="random"),
]


@pytest.mark.parametrize("layout", LAYOUTS, ids=lambda d: "-".join(f"{v}" for v in d.values()))
@pytest.mark.parametrize("n_agents", [5, 17, 64])
def test_every_start_layout_is_connected_and_separated_for_many_seeds(layout, n_agents):
    side = 20.0 * math.sqrt(n_agents / 4) + 40.0
    for seed in range(4):
        env = CoverageEnv(num_envs=16, seed=seed, dtype=F64, n_agents=n_agents, area_size=side,
                          n_obstacles=n_agents, **layout)
        _check_start(env, env.reset())


def test_a_crowded_growth_falls_back_to_the_lattice_and_stays_safe():
    # 64 UAVs grown in a 6 m room: the growth gets stuck, the fallback lattice fits
    env = CoverageEnv(num_envs=8, seed=0, dtype=F64, n_agents=64, area_size=6.0, n_pois=4,
                      spawn_layout="random_connected", growth_radius=1.0)
    td = env.reset()
    _check_start(env, td)


def test_float32_layouts_are_separated_after_rounding():
    env = CoverageEnv(scenario="swarm64", num_envs=32, seed=1, dtype=torch.float32,
                      lattice_spacing=1.0, lattice_jitter=0.2)
    _check_start(env, env.reset())


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(spawn_layout="grid"), r"spawn_layout='grid': accepted values: 'square', 'lattice', "
                                    "'random_connected'"),
        (dict(spawn_layout="lattice", lattice_spacing=0.9, lattice_jitter=0.2),
         r"^CoverageConfig.lattice_spacing=0.9: the closest two lattice UAVs .* accepted: at least "
         r"2 R_m \+ spawn_margin = 0.6 m"),
        (dict(spawn_layout="lattice", lattice_spacing=5.6, lattice_jitter=0.1),
         r"^CoverageConfig.lattice_spacing=5.6: the longest grid link .* below comm_radius R_c = 6"),
        (dict(spawn_layout="lattice", lattice_jitter=-0.1), r"lattice_jitter=-0.1: must be None or"),
        (dict(spawn_layout="lattice", n_agents=100, lattice_spacing=3.0),
         r"^CoverageConfig.lattice_spacing=3.0: a 10 x 10 lattice at step 3 m spans 27.6 m; it needs "
         r"extent \+ 2 R_m <= area_size = 20"),
        (dict(spawn_layout="lattice", n_agents=16, spawn_center=(3.0, 10.0)),
         r"^CoverageConfig.spawn_center=\(3.0, 10.0\): .* accepted coordinates \[3.4, 16.6\]"),
        (dict(spawn_layout="random_connected", growth_radius=5.8),
         r"growth_radius=5.8: 5.8 m: accepted: above 2 R_m \+ spawn_margin = 0.6 m .* below "
         r"R_c - spawn_margin = 5.8 m"),
        (dict(spawn_layout="random_connected", growth_radius=0.6), r"growth_radius=0.6"),
        (dict(spawn_layout="random_connected", n_agents=2000),
         r"^CoverageConfig.n_agents=2000: 45 x 45 UAVs .* do not fit the area of side 20 m"),
        (dict(spawn_layout="random_connected", n_obstacles=1, obstacle_positions=((1.0, 1.0),)),
         r"obstacle_positions=.*: fixed obstacles are accepted with spawn_layout 'square' or 'lattice'"),
        (dict(spawn_layout="random_connected", n_agents=400, n_obstacles=1),
         r"n_agents=400: the discs of radius R_o \+ spawn_margin"),
        (dict(n_agents=60), r"too many UAVs to place.*use spawn_layout='lattice' or 'random_connected'"),
    ],
)
def test_bad_layouts_are_refused_naming_the_field_and_what_is_accepted(overrides, match):
    with pytest.raises(ConfigError, match=match):
        make_config("a", **overrides)


def test_fixed_obstacles_must_clear_the_lattice():
    # 16 UAVs, step 2, jitter 0.2: the lattice spans 6.4 m around (10, 10); R_o + margin = 0.7
    kw = dict(spawn_layout="lattice", n_agents=16, n_obstacles=1, dtype=F64)
    env = CoverageEnv(num_envs=4, seed=0, obstacle_positions=((13.9, 10.0),), **kw)
    _check_start(env, env.reset())
    with pytest.raises(ValueError, match="closer than R_o \\+ spawn_margin = 0.7 to the start lattice"):
        CoverageEnv(num_envs=1, obstacle_positions=((13.8, 10.0),), **kw)


# ----------------------------------------------------------------------------- the paper's
def test_the_papers_scenario_a_gives_the_numbers_it_gave_before_the_layouts():
    # values of this reset and three steps, computed with the code before spawn_layout existed
    env = CoverageEnv(scenario="a", num_envs=2, seed=0, dtype=F64)
    td = env.reset()
    pos = torch.tensor([
        [[11.41015900541966, 10.623459593199364], [9.878148829382353, 11.26224305236588],
         [10.435072360368295, 10.873443676540912], [9.035818525602252, 9.553322873181784]],
        [[10.244022759422723, 9.36470767640845], [10.262586885509341, 10.545837057040625],
         [9.565800275017919, 10.365715746038584], [10.929676799295919, 10.391770940186754]]], dtype=F64)
    torch.testing.assert_close(td["agents", "position"], pos, rtol=0, atol=1e-12)
    torch.testing.assert_close(td["poi_position"].sum(-2), torch.tensor(
        [[207.9105363489577, 205.72707920470594], [190.73187058736164, 180.39322238776822]],
        dtype=F64), rtol=0, atol=1e-10)
    act = torch.tensor([[1.0, 0.5], [-1.0, 0.5], [0.3, -1.2], [0.0, 0.0]], dtype=F64).expand(2, 4, 2)
    rewards = []
    for _ in range(3):
        td.set(("agents", "action"), act.clone())
        td = env.step(td)["next"]
        rewards.append(td["agents", "reward"][:, 0, 0])
    want = torch.tensor([[-142.97455481342328, -56.48476001873129],
                         [-140.97881968305495, -131.06784905430305],
                         [-137.5568409169975, -128.08040304157757]], dtype=F64)
    torch.testing.assert_close(torch.stack(rewards), want, rtol=0, atol=1e-9)
    torch.testing.assert_close(td["poi_coverage"].sum(-1), torch.tensor(
        [36.04433623852691, 12.292068290599307], dtype=F64), rtol=0, atol=1e-9)
    torch.testing.assert_close(td["agents", "observation"].sum((-1, -2)), torch.tensor(
        [184.0308199890976, 177.61751535107277], dtype=F64), rtol=0, atol=1e-9)
    env = CoverageEnv(scenario="c", num_envs=2, seed=0, dtype=F64)
    td = env.reset()
    torch.testing.assert_close(td["obstacle_position"].sum(-2), torch.tensor(
        [[46.2296165294993, 44.41682864723389], [79.46198514232316, 33.35037557929379]], dtype=F64),
        rtol=0, atol=1e-10)


def test_the_default_layout_is_the_square_and_the_explicit_square_is_the_same():
    for name in scenario_names():
        cfg = make_config(name)
        assert cfg.spawn_layout == "square" and cfg.observation == "full"
        torch.manual_seed(0)  # the random actions
        a = CoverageEnv(cfg, num_envs=3, seed=5).rollout(4, break_when_any_done=False)
        torch.manual_seed(0)
        b = CoverageEnv(cfg.replace(spawn_layout="square", observation="full",
                                    lattice_spacing=1.0, growth_radius=2.0),
                        num_envs=3, seed=5).rollout(4, break_when_any_done=False)
        assert (a == b).all(), name


# ----------------------------------------------------------------------------- the family
def test_the_swarm_family_has_the_density_of_a_and_stays_out_of_the_paper_list():
    assert scenario_names() == ["a", "b", "c", "d", "lab"]
    assert swarm_scenario_names() == ["swarm16", "swarm64", "swarm256", "swarm1024"]
    a = make_config("a")
    for name in swarm_scenario_names():
        cfg = make_config(name)
        n = cfg.n_agents
        assert name == f"swarm{n}" and cfg.n_pois == 5 * n and cfg.spawn_layout == "lattice"
        assert cfg.area_size == pytest.approx(a.area_size * math.sqrt(n / 4))
        assert n / cfg.area_size**2 == pytest.approx(a.n_agents / a.area_size**2)
        assert cfg.n_obstacles == round(5 * n / 4) and cfg.observation == "local"
        assert cfg.connectivity_threshold + cfg.connectivity_buffer == pytest.approx(
            1 - math.cos(math.pi / n))
    assert make_config("swarm100").n_agents == 100 and make_config("swarm100").area_size == 100.0
    with pytest.raises(ConfigError, match=r"unknown scenario 'swarm1'; available: .*'swarm1024'\] or "
                                          r"swarm<N> for N >= 2"):
        make_config("swarm1")


def test_areas_beyond_the_float32_limit_default_to_float64_and_refuse_float32():
    assert CoverageEnv(scenario="swarm64", seed=0).dtype == torch.float32  # 80 m
    assert CoverageEnv(scenario="swarm256", seed=0).dtype == torch.float64  # 160 m
    assert CoverageEnv(scenario="a", seed=0).dtype == torch.float32
    with pytest.raises(Exception, match="area_size=160.0 with dtype=torch.float32"):
        CoverageEnv(scenario="swarm256", dtype=torch.float32)


def test_swarm_envs_pass_check_env_specs():
    check_env_specs(CoverageEnv(scenario="swarm16", num_envs=3, seed=0))
    check_env_specs(CoverageEnv(scenario="swarm16", num_envs=2, seed=0, observation="full",
                                spawn_layout="random_connected"))
    check_env_specs(CoverageEnv(scenario="a", num_envs=2, seed=0, observation="local",
                                n_obstacles=3, local_neighbours=5))


def test_swarm1024_constructs_and_resets_connected():
    env = CoverageEnv(scenario="swarm1024", num_envs=1, seed=0)
    td = env.reset()
    assert env.dtype == torch.float64
    assert td["agents", "observation"].shape == (1, 1024, env.config.obs_dim)
    _check_start(env, td)


# ----------------------------------------------------------------------------- local observation
def _local_env(**kw):
    base = dict(observation="local", n_agents=6, n_pois=9, n_obstacles=3, local_neighbours=3,
                local_pois=4, local_obstacles=2, dtype=F64, spawn_layout="lattice")
    return CoverageEnv(num_envs=2, seed=0, **{**base, **kw})


def test_local_observation_shapes_slots_and_masks():
    env = _local_env()
    layout = env.layout
    assert isinstance(layout, LocalObservationLayout)
    assert layout.dim == env.config.obs_dim == 4 + 5 * 3 + 4 * 4 + 3 * 2
    s = env.reset()
    s = env.set_state(
        position=torch.tensor([[0.5, 0.5], [2.5, 0.5], [4.5, 0.5], [0.5, 2.5], [2.5, 2.5],
                               [19.0, 19.0]], dtype=F64).expand(2, 6, 2),
        velocity=torch.full((2, 6, 2), 0.25, dtype=F64),
        obstacles=torch.tensor([[1.5, 1.5], [10.0, 10.0], [0.5, 4.5]], dtype=F64).expand(2, 3, 2),
        poi=torch.tensor([[0.5, 0.5 + i] for i in range(9)], dtype=F64).expand(2, 9, 2),
        coverage=torch.tensor([4.0, 4.0] + [0.0] * 7, dtype=F64).expand(2, 9),
    )
    obs = s["agents", "observation"]
    assert obs.shape == (2, 6, layout.dim)
    parts = layout.split(obs)
    mask = s["agents", "observation_mask"]
    assert mask.shape == (2, 6, layout.mask_dim) and mask.dtype == torch.bool
    torch.testing.assert_close(mask.to(F64), obs[..., -layout.mask_dim:])
    nbr = s["agents", "neighbour_index"]
    # UAV 0: nearest within R_c = 6 are 1 (2 m), 3 (2 m), 4 (2.83 m); UAV 5 is alone
    assert sorted(nbr[0, 0, :2].tolist()) == [1, 3] and nbr[0, 0, 2].item() == 4
    assert nbr[0, 5].tolist() == [-1, -1, -1] and not parts["neighbour_mask"][0, 5].any()
    assert not parts["neighbour_position"][0, 5].any() and not parts["neighbour_velocity"][0, 5].any()
    torch.testing.assert_close(parts["neighbour_position"][0, 0, 2],
                               torch.tensor([2.0, 2.0], dtype=F64) / 6.0)  # offset / R_c
    torch.testing.assert_close(parts["neighbour_velocity"][0, 0, 2],
                               torch.tensor([0.25, 0.25], dtype=F64))  # / v_max = 1
    # PoIs 0 and 1 are covered: UAV 0's nearest uncovered are 2, 3, 4, 5
    torch.testing.assert_close(parts["poi_position"][0, 0],
                               torch.tensor([[0.0, i] for i in (2, 3, 4, 5)], dtype=F64) / 20.0)
    torch.testing.assert_close(parts["poi_remaining"][0, 0], torch.ones(4, dtype=F64))
    # obstacles within R_s = 2.5 of UAV 0: (1.5, 1.5) at 1.41 m; (0.5, 4.5) is 4 m away
    assert parts["obstacle_mask"][0, 0].tolist() == [1.0, 0.0]
    torch.testing.assert_close(parts["obstacle_position"][0, 0, 0],
                               torch.tensor([1.0, 1.0], dtype=F64) / 2.5)
    # UAV 3 at (0.5, 2.5) sees both within 2.5 m (1.41 m and 2 m), nearest first
    assert parts["obstacle_mask"][0, 3].tolist() == [1.0, 1.0]
    torch.testing.assert_close(parts["obstacle_position"][0, 3] * 2.5,
                               torch.tensor([[1.0, -1.0], [0.0, 2.0]], dtype=F64))


def test_local_observation_pads_more_slots_than_entities():
    env = _local_env(n_agents=3, n_pois=2, n_obstacles=0, local_neighbours=5, local_pois=4,
                     local_obstacles=3)
    td = env.reset()
    parts = env.layout.split(td["agents", "observation"])
    assert parts["neighbour_mask"][..., 2:].sum() == 0 and parts["neighbour_mask"][..., :2].all()
    assert parts["poi_mask"][..., 2:].sum() == 0 and not parts["obstacle_mask"].any()
    assert (td["agents", "neighbour_index"][..., 2:] == -1).all()


def test_local_observation_is_equivariant_to_uav_order_and_invariant_to_poi_order():
    env = _local_env(n_agents=8, n_pois=12, n_obstacles=4, spawn_layout="random_connected")
    td = env.reset()
    state = env.get_state()
    g = torch.Generator().manual_seed(0)
    perm = torch.randperm(8, generator=g)
    poi_perm = torch.randperm(12, generator=g)
    moved = env.set_state(position=state["position"][:, perm], velocity=state["velocity"][:, perm],
                          poi=state["poi"][:, poi_perm], coverage=state["coverage"][:, poi_perm])
    torch.testing.assert_close(moved["agents", "observation"], td["agents", "observation"][:, perm])
    # the neighbour indices follow the renaming: new UAV a is old perm[a]
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(8)
    old = td["agents", "neighbour_index"][:, perm]
    renamed = torch.where(old >= 0, inv[old.clamp_min(0)], old)
    assert torch.equal(moved["agents", "neighbour_index"], renamed)


def test_local_observation_refuses_the_agent_id_and_the_full_layout_refuses_local():
    from safe_coverage.envs import ObservationLayout

    with pytest.raises(ConfigError, match="observe_agent_id=True: must be false with observation='local'"):
        make_config("a", observation="local", observe_agent_id=True)
    with pytest.raises(ConfigError, match="observation='nearby': accepted values: 'full', 'local'"):
        make_config("a", observation="nearby")
    with pytest.raises(ConfigError, match="use LocalObservationLayout"):
        ObservationLayout.from_config(make_config("swarm16"))


# ----------------------------------------------------------------------------- graph
def test_component_labels_agree_with_the_dense_reachability():
    g = torch.Generator().manual_seed(0)
    for n, radius in [(5, 0.3), (40, 0.2), (100, 0.12), (100, 0.3)]:
        pos = torch.rand(6, n, 2, generator=g, dtype=F64)
        adj = adjacency(pos, radius)
        labels = component_labels(adj)
        # the dense repeated squaring, whatever n
        eye = torch.eye(n, dtype=torch.bool)
        r = ((adj > 0) | eye).to(F64)
        for _ in range(int(math.ceil(math.log2(n))) + 1):
            r = (r @ r).clamp_max(1.0)
        dense = r > 0
        assert torch.equal(labels.unsqueeze(-1) == labels.unsqueeze(-2), dense)
        assert torch.equal(reachability(adj), dense)
        assert torch.equal(is_connected(adj), dense[:, 0].all(-1))
    assert DENSE_REACHABILITY_MAX < 100


def _assert_same_output(sparse_td, dense_td, cov_tol: float) -> None:
    """Every key equal bit for bit, the coverage to `cov_tol` (another summation order)."""
    assert set(sparse_td.keys(True, True)) == set(dense_td.keys(True, True))
    for key in dense_td.keys(True, True):
        a, b = sparse_td[key], dense_td[key]
        if key == "poi_coverage":
            assert float((a - b).abs().max()) <= cov_tol * max(1.0, float(b.abs().max()))
        else:
            assert torch.equal(a, b), key


@pytest.mark.parametrize("overrides", [
    dict(),
    dict(reward_distance_form="potential", connectivity_radius_buffer=0.5, n_obstacles=150),
    dict(observation="full", n_pois=200, n_obstacles=0),
])
def test_large_teams_step_on_neighbour_structures_with_the_dense_step_s_answer(overrides):
    """Above 64 UAVs the env reads radius searches and k-d trees: the same keys, flags,
    rewards and observations as the dense step; the coverage to 1e-12 (float64)."""
    from safe_coverage.envs.sparse import DENSE_MAX_AGENTS

    cfg = make_config("swarm144", **overrides)
    assert cfg.n_agents > DENSE_MAX_AGENTS
    sparse = CoverageEnv(cfg, num_envs=2, seed=5, dtype=F64)
    dense = CoverageEnv(cfg, num_envs=2, seed=5, dtype=F64)
    dense._sparse = False  # the dense step: the reference
    assert sparse._sparse
    ts, td = sparse.reset(), dense.reset()
    gen = torch.Generator().manual_seed(1)
    for _ in range(12):
        _assert_same_output(ts, td, 1e-12)
        act = 4.0 * (torch.rand(2, cfg.n_agents, 2, generator=gen, dtype=F64) - 0.5)
        ts["agents", "action"], td["agents", "action"] = act, act.clone()
        ts, td = sparse.step(ts)["next"], dense.step(td)["next"]
    _assert_same_output(ts, td, 1e-12)
    # a split team, colliding pairs and an obstacle hit: the flags and R^con agree
    pos = sparse.get_state()["position"].clone()
    pos[:, cfg.n_agents // 2:, 0] += 40.0
    pos[:, 1] = pos[:, 0] + 0.1
    for env in (sparse, dense):
        env.set_state(position=pos, velocity=torch.zeros_like(pos))
    zero = torch.zeros(2, cfg.n_agents, 2, dtype=F64)
    ts = sparse.step(sparse.set_state(position=pos).set(("agents", "action"), zero))["next"]
    td = dense.step(dense.set_state(position=pos).set(("agents", "action"), zero.clone()))["next"]
    _assert_same_output(ts, td, 1e-12)
    assert not ts["connected"].any() and ts["collision"].all()


def test_lambda2_is_computed_up_to_64_uavs_and_on_request_above():
    """`lambda2="auto"`: the key up to 64 UAVs, none above (specs and outputs);
    `"exact"` computes it at any size, `"none"` drops it at any size."""
    from safe_coverage.envs.config import LAMBDA2_MAX_AGENTS
    from safe_coverage.envs.graph import algebraic_connectivity

    assert LAMBDA2_MAX_AGENTS == 64
    for name, want in (("a", True), ("swarm64", True), ("swarm100", False)):
        env = CoverageEnv(scenario=name, num_envs=1, seed=0)
        assert env.config.reports_lambda2 is want
        assert ("lambda2" in env.observation_spec.keys()) is want
        assert ("lambda2" in env.reset().keys()) is want
    env = CoverageEnv(scenario="swarm100", num_envs=2, seed=0, lambda2="exact")
    td = env.reset()
    pos = td["agents", "position"]
    want = algebraic_connectivity(adjacency(pos, env.config.comm_radius)).unsqueeze(-1)
    assert torch.allclose(td["lambda2"], want) and bool((td["lambda2"] > 0).all())
    check_env_specs(env)
    env = CoverageEnv(scenario="a", num_envs=2, seed=0, lambda2="none")
    assert "lambda2" not in env.rollout(3).keys(True)
    check_env_specs(env)
    with pytest.raises(ConfigError, match="lambda2"):
        make_config("a", lambda2="sometimes")

"""The permutation-invariant (DeepSets) actor, randomised layouts and spawns."""

from __future__ import annotations

import pytest
import torch

from safe_coverage.algorithms.encoders import DeepSetsActor, fit_policy_to_env, masked_pool
from safe_coverage.envs import CoverageEnv
from safe_coverage.envs.observation import ObservationLayout

REL = {"observation_frame": "relative"}


def _obs(seed: int = 0, num_envs: int = 6, steps: int = 3, **over) -> tuple[torch.Tensor, CoverageEnv]:
    """Observations of a few random steps (some PoIs covered, some UAVs unknown)."""
    env = CoverageEnv(num_envs=num_envs, seed=seed, **{**REL, **over})
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    for _ in range(steps):
        td["agents", "action"] = (torch.rand(num_envs, env.config.n_agents, 2, generator=gen) - 0.5) * 4
        td = env.step(td)["next"]
    return td["agents", "observation"], env


def _net(env: CoverageEnv, seed: int = 0) -> DeepSetsActor:
    torch.manual_seed(seed)
    c = env.config
    return DeepSetsActor(c.n_agents, c.n_obstacles, c.observe_agent_id, num_cells=32, item_cells=16)


def _permute_items(obs: torch.Tensor, layout: ObservationLayout, part: str, item: int,
                   perm: torch.Tensor) -> torch.Tensor:
    """``obs`` with the items of ``part`` (``item`` dims each) reordered by ``perm``."""
    s = layout.slices[part]
    out = obs.clone()
    block = obs[..., s].reshape(*obs.shape[:-1], -1, item)
    out[..., s] = block[..., perm, :].reshape(*obs.shape[:-1], -1)
    return out


def test_layout_from_dim_inverts_dim_and_rejects_misfits():
    for n, m, k, aid in [(4, 20, 0, False), (3, 7, 5, True), (2, 1, 2, False)]:
        lay = ObservationLayout(n, m, k, aid)
        assert ObservationLayout.from_dim(lay.dim, n, k, aid) == lay
    with pytest.raises(ValueError, match="80 dims does not fit N=4"):
        ObservationLayout.from_dim(80, 4, 0)


def test_masked_pool_mean_max_flag_and_empty_sets():
    h = torch.tensor([[[1.0, 0.0], [3.0, 4.0], [100.0, 100.0]]])
    out = masked_pool(h, torch.tensor([[True, True, False]]))
    assert torch.equal(out, torch.tensor([[2.0, 2.0, 3.0, 4.0, 1.0]]))
    assert torch.equal(masked_pool(h, torch.zeros(1, 3, dtype=torch.bool)), torch.zeros(1, 5))
    assert masked_pool(torch.zeros(2, 0, 3), torch.zeros(2, 0, dtype=torch.bool)).shape == (2, 7)


@pytest.mark.parametrize("over", [{}, {"n_obstacles": 3, "observe_agent_id": True},
                                  {"normalize_observations": False, "poi_order": "nearest"}])
def test_output_is_invariant_to_the_order_of_pois_and_uavs(over):
    obs, env = _obs(**over)
    net, lay = _net(env), env.layout
    base = net(obs)
    assert base.shape == (*obs.shape[:-1], 2)
    perm = torch.randperm(lay.n_pois, generator=torch.Generator().manual_seed(1))
    assert not torch.equal(perm, torch.arange(lay.n_pois))
    permuted = _permute_items(obs, lay, "poi", 3, perm)
    assert not torch.allclose(permuted, obs)
    assert torch.allclose(net(permuted), base, atol=1e-5)
    # other UAVs: positions, velocities and their known-flags move together
    p = torch.tensor([2, 0, 1])
    o = _permute_items(obs, lay, "other_position", 2, p)
    o = _permute_items(o, lay, "other_velocity", 2, p)
    o = _permute_items(o, lay, "other_known", 1, p)
    assert torch.allclose(net(o), base, atol=1e-5)
    if lay.n_obstacles:
        q = torch.tensor([1, 2, 0])
        o = _permute_items(obs, lay, "obstacle_position", 2, q)
        o = _permute_items(o, lay, "obstacle_visible", 1, q)
        assert torch.allclose(net(o), base, atol=1e-5)
    # a positive control: moving one uncovered PoI does change the output
    parts = lay.split(obs)
    b, i, m = (parts["poi_remaining"] > 0).nonzero()[0].tolist()
    moved = obs.clone()
    moved[b, i, lay.slices["poi"].start + 3 * m] += 0.5
    assert (net(moved)[b, i] - base[b, i]).abs().max() > 1e-5


def test_masked_items_do_not_change_the_output():
    obs, env = _obs(n_obstacles=3, steps=6)
    net, lay = _net(env), env.layout
    base = net(obs)
    s = lay.slices
    # a covered PoI (remaining 0) may move anywhere
    o = obs.clone()
    poi = o[..., s["poi"]].view(*o.shape[:-1], lay.n_pois, 3)
    poi[..., 0, 2] = 0.0
    ref = net(o)
    poi[..., 0, :2] = torch.randn_like(poi[..., 0, :2])
    assert torch.allclose(net(o), ref, atol=1e-6)
    # an unknown UAV and an invisible obstacle carry no information
    o = obs.clone()
    o[..., s["other_known"].start] = 0.0
    o[..., s["obstacle_visible"].start] = 0.0
    ref = net(o)
    o[..., s["other_position"].start:s["other_position"].start + 2] = 5.0
    o[..., s["other_velocity"].start:s["other_velocity"].start + 2] = -3.0
    o[..., s["obstacle_position"].start:s["obstacle_position"].start + 2] = 7.0
    assert torch.allclose(net(o), ref, atol=1e-6)
    # the same contents with their masks on change it
    o[..., s["other_known"].start] = 1.0
    assert (net(o) - ref).abs().max() > 1e-5
    assert torch.allclose(net(obs), base)


def test_the_same_weights_run_on_any_number_of_pois():
    obs20, env20 = _obs(n_pois=20)
    net = _net(env20)
    for m in (10, 20, 40):
        obs, _ = _obs(n_pois=m)
        out = net(obs)
        assert out.shape == (*obs.shape[:-1], 2) and torch.isfinite(out).all()
    # M only enters through the items: appending covered PoIs leaves the output unchanged
    lay = env20.layout
    s = lay.slices["poi"]
    extra = torch.zeros(*obs20.shape[:-1], 3 * 5)
    extra[..., 0::3] = torch.rand(*obs20.shape[:-1], 5)
    longer = torch.cat([obs20[..., :s.stop], extra, obs20[..., s.stop:]], -1)
    assert torch.allclose(net(longer), net(obs20), atol=1e-6)
    with pytest.raises(ValueError, match="does not fit N=4 UAVs, K=0"):
        net(obs20[..., :-1])


def test_agent_id_actor_needs_its_n_and_fit_policy_to_env():
    from safe_coverage.envs import make_config

    net = DeepSetsActor(4, 0, agent_id=True)
    with pytest.raises(ValueError, match="one-hot agent id of N=4"):
        net(torch.zeros(2, 3, ObservationLayout(3, 10, 0, True).dim))
    fit_policy_to_env(net, make_config("c", n_pois=40, observe_agent_id=True, **REL))
    assert net.n_obstacles == 5
    assert net(torch.zeros(2, 4, ObservationLayout(4, 40, 5, True).dim)).shape == (2, 4, 2)
    with pytest.raises(ValueError, match="observe_agent_id=True"):
        fit_policy_to_env(net, make_config("a", **REL))
    with pytest.raises(ValueError, match="observation_frame=relative"):
        fit_policy_to_env(net, make_config("a", observe_agent_id=True))


def test_mlp_actor_fit_check_names_the_sizes():
    from torchrl.modules import MultiAgentMLP

    from safe_coverage.envs import make_config

    mlp = MultiAgentMLP(n_agent_inputs=make_config("a").obs_dim, n_agent_outputs=2, n_agents=4,
                        centralized=False, share_params=True)
    fit_policy_to_env(mlp, make_config("a", poi_layout="boundary"))
    with pytest.raises(ValueError, match=r"4 agents x 79 observation dims; this env gives 4 x 49 \(N=4, M=10"):
        fit_policy_to_env(mlp, make_config("a", n_pois=10))


def test_deepsets_config_is_validated():
    from safe_coverage.training import TrainConfigError, load_config

    ok = load_config("dagger", {"actor_encoder": "deepsets"})
    assert ok.actor_encoder == "deepsets"
    with pytest.raises(TrainConfigError, match="actor_encoder.*observation_frame=relative"):
        load_config("fast", {"actor_encoder": "deepsets",
                             "env_overrides": {"observation_frame": "absolute"}})
    with pytest.raises(TrainConfigError, match="actor_encoder.*share_params=true"):
        load_config("fast", {"actor_encoder": "deepsets", "share_params": False})
    with pytest.raises(TrainConfigError, match="actor_encoder.*'iql' has no actor"):
        load_config("fast", {"algo": "iql", "actor_encoder": "deepsets"})
    with pytest.raises(TrainConfigError, match="actor_encoder='attention'"):
        load_config("fast", {"actor_encoder": "attention"})


def test_a_tiny_dagger_deepsets_run_reloads_and_evaluates_on_other_m(tmp_path):
    from safe_coverage.experiments import shipped_checkpoint
    from safe_coverage.experiments.table import rollout_cell
    from safe_coverage.training import CheckpointError, Trainer, load_config, load_trained

    cfg = load_config("dagger", {
        "algo": "dagger", "actor_encoder": "deepsets", "init_random_frames": 0,
        "expert_options": {"horizon": 2, "replan_every": 2},
        "num_envs": 4,
        "frames_per_batch": 64, "total_frames": 128, "batch_size": 32, "updates_per_batch": 2,
        "hidden": 32, "eval_every_frames": 128, "eval_episodes": 2, "checkpoint_every_frames": 128,
        "shield_backend": "torch", "progress_bar": False, "logdir": str(tmp_path / "d"),
        "env_overrides": {"max_steps": 10, "poi_layout": "mixed", "spawn_region": "random"}})
    tr = Trainer(cfg)
    out = tr.train()
    assert out["counters"]["frames"] == 128 and out["counters"]["updates"] > 0
    path = tmp_path / "d" / "checkpoints" / "final.pt"
    trained = load_trained(path)
    assert isinstance(trained.policy.module[0].module, DeepSetsActor)
    td = trained.make_env(num_envs=3, seed=7).reset()
    with torch.no_grad():
        a = trained.policy(td.clone())["agents", "action"]
        b = tr.parts.policy(td.clone())["agents", "action"]
    assert torch.equal(a, b)
    for m in (10, 40):
        metrics, rollout, config = rollout_cell("dagger", "a", episodes=2, checkpoint=path,
                                                env_overrides={"n_pois": m, "max_steps": 5})
        assert config.n_pois == m and rollout["agents", "observation"].shape[-1] == \
            ObservationLayout.from_config(config).dim
        assert metrics["coverage_rate"].shape == (2,)
    # an MLP actor (the shipped MARLSP) on another M fails before any rollout, naming sizes
    with pytest.raises(CheckpointError, match=r"MLP actor .* runs only with the N, M and K"):
        rollout_cell("marlsp", "a", episodes=2, checkpoint=shipped_checkpoint("marlsp", "a"),
                     env_overrides={"n_pois": 10})


# ---------------------------------------------------------------- randomised layouts, spawns
def _classify(poi: torch.Tensor, L: float = 20.0) -> torch.Tensor:
    """0 uniform, 1 clustered, 2 scattered, 3 boundary per env, from `poi [B, M, 2]` alone."""
    border = torch.minimum(poi, L - poi).amin(-1)  # distance to the border [B, M]
    a, b = L / 10, L - L / 10
    corners = torch.tensor([[a, a], [a, b], [b, a], [b, b]], dtype=poi.dtype)
    near_corner = (poi.unsqueeze(-2) - corners).norm(dim=-1).amin(-1)  # [B, M]
    d = (poi.unsqueeze(2) - poi.unsqueeze(1)).norm(dim=-1)
    nn_mean = (d + torch.eye(poi.shape[1]) * 1e9).amin(-1).mean(-1)  # mean nearest-neighbour distance
    out = torch.zeros(poi.shape[0], dtype=torch.long)
    out[nn_mean < 1.2] = 1
    out[(near_corner < 2.5).all(-1)] = 2
    out[(border <= 1.0 + 1e-6).all(-1)] = 3
    return out


def test_mixed_layout_draws_every_layout_per_env():
    from safe_coverage.envs.layout import POI_LAYOUTS

    # the classifier is right on pure layouts ...
    for k, name in enumerate(POI_LAYOUTS):
        poi = CoverageEnv(num_envs=200, seed=3, poi_layout=name).reset()["poi_position"]
        assert (_classify(poi) == k).float().mean() > 0.97, name
    # ... and mixed envs draw each layout about a quarter of the time, per env and episode
    env = CoverageEnv(num_envs=400, seed=0, poi_layout="mixed")
    first = _classify(env.reset()["poi_position"])
    share = torch.bincount(first, minlength=4).float() / 400
    assert ((share > 0.17) & (share < 0.33)).all(), share
    second = _classify(env.reset()["poi_position"])
    assert (first != second).float().mean() > 0.5  # a fresh draw every episode
    again = CoverageEnv(num_envs=400, seed=0, poi_layout="mixed").reset()["poi_position"]
    assert torch.equal(_classify(again), first)  # from the env's generator


@pytest.mark.parametrize("over", [{}, {"n_obstacles": 5},
                                  {"n_obstacles": 3, "obstacle_positions": ((6.0, 14.0), (4.0, 4.0),
                                                                           (15.0, 6.0))},
                                  {"n_agents": 9, "spawn_size": 1.6}])
def test_random_spawn_keeps_the_reset_state_safe(over):
    import numpy as np

    env = CoverageEnv(num_envs=500, seed=1, spawn_region="random", **over)
    c = env.config
    td = env.reset()
    x = td["agents", "position"].double().numpy()  # [B, N, 2]
    assert np.all(td["agents", "velocity"].numpy() == 0)
    # inside the area (every UAV's disc)
    assert x.min() >= c.uav_radius - 1e-9 and x.max() <= c.area_size - c.uav_radius + 1e-9
    # collision-free: pairwise distances >= 2 R_m + margin
    d = np.linalg.norm(x[:, :, None] - x[:, None], axis=-1)
    iu = np.triu_indices(c.n_agents, 1)
    assert d[:, iu[0], iu[1]].min() >= 2 * c.uav_radius + c.spawn_margin - 1e-9
    # connected within R_c (a BFS per env)
    adj = d <= c.comm_radius
    for a in adj:
        seen, todo = {0}, [0]
        while todo:
            i = todo.pop()
            for j in np.flatnonzero(a[i]):
                if j not in seen:
                    seen.add(int(j))
                    todo.append(int(j))
        assert len(seen) == c.n_agents
    if c.n_obstacles:
        ob = td["obstacle_position"].double().numpy()
        gap = np.linalg.norm(x[:, :, None] - ob[:, None], axis=-1)
        assert gap.min() >= c.obstacle_safe_distance + c.spawn_margin - 1e-9
    # the start square moves: spawn centres cover the area
    centre = x.mean(1)
    assert np.ptp(centre[:, 0]) > 0.6 * c.area_size and np.ptp(centre[:, 1]) > 0.6 * c.area_size
    assert bool(td["connected"].all()) and not bool(td["collision"].any())


def test_spawn_region_and_mixed_are_validated():
    from safe_coverage.envs import ConfigError, make_config

    with pytest.raises(ConfigError, match="spawn_region='corner': accepted values: 'fixed', 'random'"):
        make_config("a", spawn_region="corner")
    with pytest.raises(ConfigError, match="spawn_center.*must be None with spawn_region='random'"):
        make_config("a", spawn_region="random", spawn_center=(5.0, 5.0))
    with pytest.raises(ConfigError, match="poi_layout='grid': accepted values: .*'mixed'"):
        make_config("a", poi_layout="grid")
    fixed = CoverageEnv(num_envs=8, seed=0).reset()["agents", "position"]
    assert ((fixed - 10.0).abs() <= 1.5 + 1e-6).all()  # the default start square stays put

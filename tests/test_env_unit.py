"""`CoverageEnv` by hand: specs against the config's numbers, actions to accelerations,
one step worked out on a built state, seeding without a seed and the true state read
back from an env output (what a planner hands to a simulation env's `set_state`)."""

from __future__ import annotations

import math

import pytest
import torch
from torchrl.data import Bounded, Categorical, Unbounded

from safe_coverage.envs import CoverageEnv


def test_set_seed_none_draws_the_seed_from_torchs_global_stream():
    env = CoverageEnv(num_envs=2, seed=0)
    torch.manual_seed(5)
    want = int(torch.empty((), dtype=torch.int64).random_().item())
    torch.manual_seed(5)
    env.set_seed(None)
    assert env._generator.initial_seed() == want
    first = env.reset()["poi_position"]
    torch.manual_seed(5)
    env.set_seed(None)
    assert torch.equal(env.reset()["poi_position"], first), "reproducible under manual_seed"
    torch.manual_seed(6)
    env.set_seed(None)
    assert not torch.equal(env.reset()["poi_position"], first)
    env.set_seed(123)
    assert env._generator.initial_seed() == 123


@pytest.mark.parametrize("batch", [(3,), (2, 2)])
def test_state_from_tensordict_is_the_true_state(batch):
    n = 1
    for b in batch:
        n *= b
    env = CoverageEnv(num_envs=n, seed=1, n_obstacles=1)
    td = env.reset()
    state = CoverageEnv.state_from_tensordict(td.reshape(batch))
    assert state.batch_size == torch.Size(batch) and state["step"].shape == batch
    want = env.get_state().reshape(batch)
    assert set(state.keys()) == set(CoverageEnv.STATE_FIELDS)
    for k in CoverageEnv.STATE_FIELDS:
        assert torch.equal(state[k], want[k]), k
    action = torch.randn(n, env.config.n_agents, 2, generator=torch.Generator().manual_seed(0))
    nxt = env.step(td.set(("agents", "action"), action))["next"]
    after = CoverageEnv.state_from_tensordict(nxt)
    for k in CoverageEnv.STATE_FIELDS:
        assert torch.equal(after[k], env.get_state()[k]), k
    assert after["step"].tolist() == [1] * n


def test_state_from_tensordict_names_the_missing_keys():
    td = CoverageEnv(num_envs=2, seed=0).reset()
    del td["poi_coverage"]
    del td["agents", "velocity"]
    with pytest.raises(KeyError, match=r"missing key\(s\) \[\('agents', 'velocity'\), 'poi_coverage'\]"):
        CoverageEnv.state_from_tensordict(td)


def test_set_state_converts_checks_and_copies():
    env = CoverageEnv(num_envs=2, seed=0)
    env.reset()
    with pytest.raises(KeyError, match=r"unknown state field\(s\) \['bogus'\]; valid: "
                       r"\['coverage', 'obstacles', 'poi', 'position', 'step', 'velocity'\]"):
        env.set_state(bogus=torch.zeros(2))
    with pytest.raises(ValueError, match=r"state field 'position': expected shape \(2, 4, 2\), "
                       r"got \(2, 3, 2\)"):
        env.set_state(position=torch.zeros(2, 3, 2))
    pos = torch.tensor([[[1.0, 1.0], [2.0, 1.0], [1.0, 2.0], [2.0, 2.0]]] * 2, dtype=torch.float64)
    out = env.set_state(position=pos, step=[3.0, 5.0])
    state = env.get_state()
    assert state["position"].dtype == torch.float32 and torch.equal(state["position"], pos.float())
    assert state["step"].dtype == torch.int64 and state["step"].tolist() == [3, 5]
    pos.add_(1.0)
    assert env.get_state()["position"][0, 0].tolist() == [1.0, 1.0], "stored as a copy"
    for key in ("done", "terminated", "truncated"):
        assert out[key].dtype == torch.bool and out[key].shape == (2, 1) and not out[key].any()
    assert out.batch_size == torch.Size([2])
    want = env._observe(env._state["position"], env._state["velocity"])["agents"]
    assert torch.equal(out["agents", "observation"], want["observation"])


# ----------------------------------------------------------------------------- specs
@pytest.mark.parametrize("num_envs", [1, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_specs_match_the_config_by_hand(num_envs, dtype):
    # scenario "a": N = 4 UAVs, M = 20 PoIs, u_max = 2 m/s^2; K = 2 obstacles by override;
    # observation 5N - 1 + 3M + 3K = 19 + 60 + 6 = 85 entries
    env = CoverageEnv(num_envs=num_envs, seed=0, dtype=dtype, n_obstacles=2)
    cpu = torch.device("cpu")
    act = env.full_action_spec_unbatched
    assert act.device == cpu and act["agents"].device == cpu and act["agents"].shape == (4,)
    a = act["agents", "action"]
    assert isinstance(a, Bounded) and a.shape == (4, 2) and a.dtype == dtype and a.device == cpu
    assert torch.equal(a.space.low, torch.full((4, 2), -2.0, dtype=dtype))
    assert torch.equal(a.space.high, torch.full((4, 2), 2.0, dtype=dtype))
    assert env.full_action_spec["agents", "action"].shape == (num_envs, 4, 2)

    obs = env.full_observation_spec_unbatched
    assert obs.device == cpu and obs["agents"].device == cpu and obs["agents"].shape == (4,)
    assert set(obs.keys(True, True)) == {
        ("agents", "observation"), ("agents", "position"), ("agents", "velocity"),
        "obstacle_position", "poi_position", "poi_coverage", "lambda2", "coverage_error",
        "connected", "collision", "step_count"}
    shapes = {("agents", "observation"): (4, 85), ("agents", "position"): (4, 2),
              ("agents", "velocity"): (4, 2), "obstacle_position": (2, 2),
              "poi_position": (20, 2), "poi_coverage": (20,), "lambda2": (1,),
              "coverage_error": (1,)}
    for key, shape in shapes.items():
        spec = obs[key]
        assert isinstance(spec, Unbounded) and spec.shape == shape, key
        assert spec.dtype == dtype and spec.device == cpu, key
        assert env.full_observation_spec[key].shape == (num_envs, *shape), key
    step = obs["step_count"]
    assert isinstance(step, Unbounded) and step.shape == (1,) and step.dtype == torch.int64

    rew = env.full_reward_spec_unbatched
    assert rew.device == cpu and rew["agents"].shape == (4,)
    r = rew["agents", "reward"]
    assert isinstance(r, Unbounded) and r.shape == (4, 1) and r.dtype == dtype and r.device == cpu
    assert env.full_reward_spec["agents", "reward"].shape == (num_envs, 4, 1)

    done = env.full_done_spec_unbatched
    assert done.device == cpu and set(done.keys()) == {"done", "terminated", "truncated"}
    flags = [done[k] for k in ("done", "terminated", "truncated")]
    for spec in [*flags, obs["connected"], obs["collision"]]:
        assert isinstance(spec, Categorical) and spec.space.n == 2 and spec.shape == (1,)
        assert spec.dtype == torch.bool and spec.device == cpu
    assert env.full_done_spec["done"].shape == (num_envs, 1)


def test_discrete_action_spec_counts_the_stop_and_every_direction():
    env = CoverageEnv(num_envs=2, seed=0, action_type="discrete", n_action_directions=6)
    a = env.full_action_spec_unbatched["agents", "action"]
    assert isinstance(a, Categorical) and a.space.n == 7 and a.shape == (4,)
    assert a.dtype == torch.int64 and a.device == torch.device("cpu")
    assert env.full_action_spec["agents", "action"].shape == (2, 4)


# ----------------------------------------------------------------------------- actions
def test_continuous_action_is_clipped_to_u_max_in_the_env_dtype():
    env = CoverageEnv(num_envs=1, seed=0)  # float32, u_max = 2
    action = torch.tensor([[[3.0, 4.0], [0.5, -0.5], [0.0, -2.0], [-6.0, 0.0]]],
                          dtype=torch.float64)
    u = env._action_to_acceleration(action)
    assert u.dtype == torch.float32
    want = torch.tensor([[[1.2, 1.6], [0.5, -0.5], [0.0, -2.0], [-2.0, 0.0]]])
    assert torch.allclose(u, want, rtol=0, atol=1e-7)


def test_discrete_actions_are_the_stop_and_evenly_spread_directions():
    # 8 directions, magnitude v_max / dt = 1 / 0.5 = 2 m/s^2
    env = CoverageEnv(num_envs=2, seed=0, action_type="discrete", dtype=torch.float64)
    r = math.sqrt(2.0)
    u = env._action_to_acceleration(torch.tensor([[0, 1, 2, 3], [5, 7, 8, 0]]))
    want = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [r, r], [0.0, 2.0]],
                         [[-2.0, 0.0], [0.0, -2.0], [r, -r], [0.0, 0.0]]], dtype=torch.float64)
    assert u.dtype == torch.float64 and torch.allclose(u, want, rtol=0, atol=1e-12)
    env = CoverageEnv(num_envs=1, seed=0, action_type="discrete", n_action_directions=4,
                      discrete_action_magnitude=0.5)
    u = env._action_to_acceleration(torch.tensor([[1, 2, 3, 4]]))
    want = torch.tensor([[[0.5, 0.0], [0.0, 0.5], [-0.5, 0.0], [0.0, -0.5]]])
    assert torch.allclose(u, want, rtol=0, atol=1e-7)


def test_bad_actions_name_the_key_the_shape_and_the_dtype():
    disc = CoverageEnv(num_envs=2, seed=0, action_type="discrete")
    msg = (r"^\('agents', 'action'\): expected integer indices of shape \(2, 4\) in \[0, 9\), "
           r"got torch\.float32 \(2, 4\)$")
    with pytest.raises(ValueError, match=msg):  # right shape, float dtype
        disc._action_to_acceleration(torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"got torch\.int64 \(2, 3\)$"):
        disc._action_to_acceleration(torch.zeros(2, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"^\('agents', 'action'\): indices must lie in \[0, 9\)$"):
        disc._action_to_acceleration(torch.full((2, 4), 9))
    cont = CoverageEnv(num_envs=2, seed=0)
    msg = (r"^\('agents', 'action'\): expected shape \(2, 4, 2\) \(accelerations in m/s\^2\), "
           r"got \(2, 4, 3\)$")
    with pytest.raises(ValueError, match=msg):
        cont._action_to_acceleration(torch.zeros(2, 4, 3))
    with pytest.raises(ValueError, match=r"^\('agents', 'action'\): contains NaN or inf"):
        cont._action_to_acceleration(torch.full((2, 4, 2), float("inf")))


# ----------------------------------------------------------------------------- one step
def _hand_state(env):
    """Two envs, M = 2 PoIs. Env 0: a unit square of UAVs flying at 0.8 m/s along x,
    PoI 0 at 3 of the target 4 and lying where UAV 0 lands, PoI 1 out of reach.
    Env 1: both PoIs already covered, UAVs 0 and 1 0.3 m apart, the pair 2-3 out of
    communication range."""
    f64 = torch.float64
    pos = torch.tensor([[[5.0, 5.0], [6.0, 5.0], [5.0, 6.0], [6.0, 6.0]],
                        [[5.0, 5.0], [5.3, 5.0], [14.0, 14.0], [15.0, 14.0]]], dtype=f64)
    vel = torch.zeros(2, 4, 2, dtype=f64)
    vel[0, :, 0] = 0.8
    poi = torch.tensor([[[5.4, 5.0], [15.0, 15.0]], [[10.0, 10.0], [10.0, 11.0]]], dtype=f64)
    cov = torch.tensor([[3.0, 0.0], [5.0, 5.0]], dtype=f64)
    td = env.set_state(position=pos, velocity=vel, poi=poi, coverage=cov, step=[2, 2])
    action = torch.zeros(2, 4, 2, dtype=f64)
    action[0, :, 0] = 2.0
    return td.set(("agents", "action"), action)


def test_one_step_worked_by_hand():
    # dt = 0.5, v_max = 1, S_c = 2, R_s = 2.5, C* = 4, R^a = 1500, R^s = 75, R^d = 1,
    # R^c = 50 (connectivity), R^o = 30 (2 R_m + psi = 0.6 m), 2 R_m = 0.4 m
    env = CoverageEnv(num_envs=2, seed=0, dtype=torch.float64, n_pois=2, max_steps=3)
    env.reset()
    nxt = env.step(_hand_state(env))["next"]
    assert nxt.batch_size == torch.Size([2]) and nxt.device == torch.device("cpu")
    # x' = x + dt v (old v); v' = clip(v + dt u) = clip((1.8, 0)) = (1, 0)
    want_pos = torch.tensor([[[5.4, 5.0], [6.4, 5.0], [5.4, 6.0], [6.4, 6.0]],
                             [[5.0, 5.0], [5.3, 5.0], [14.0, 14.0], [15.0, 14.0]]],
                            dtype=torch.float64)
    assert torch.allclose(nxt["agents", "position"], want_pos, rtol=0, atol=1e-12)
    want_vel = torch.zeros(2, 4, 2, dtype=torch.float64)
    want_vel[0, :, 0] = 1.0
    assert torch.allclose(nxt["agents", "velocity"], want_vel, rtol=0, atol=1e-12)
    # PoI 0 of env 0 gains S_c exp(-d^2 / R_s^2) from UAVs at d^2 = 0, 1, 1, 2
    gain = 2.0 * (1.0 + 2.0 * math.exp(-1.0 / 6.25) + math.exp(-2.0 / 6.25))
    want_cov = torch.tensor([[3.0 + gain, 0.0], [5.0, 5.0]], dtype=torch.float64)
    assert torch.allclose(nxt["poi_coverage"], want_cov, rtol=0, atol=1e-12)
    assert torch.allclose(nxt["coverage_error"], torch.tensor([[4.0], [0.0]], dtype=torch.float64))
    # env 0: one PoI newly covered, the other 12.45 m from the nearest UAV (6.4, 6);
    # env 1: every PoI covered (R^a), disconnected (-R^c), UAVs 0, 1 too close (-R^o)
    r0 = 75.0 - math.hypot(15.0 - 6.4, 15.0 - 6.0)
    want_r = torch.tensor([[r0] * 4, [1420.0, 1420.0, 1450.0, 1450.0]], dtype=torch.float64)
    reward = nxt["agents", "reward"]
    assert reward.shape == (2, 4, 1) and reward.dtype == torch.float64
    assert torch.allclose(reward.squeeze(-1), want_r, rtol=0, atol=1e-9)
    # K4 has lambda_2 = 4; a disconnected graph 0
    assert torch.allclose(nxt["lambda2"], torch.tensor([[4.0], [0.0]], dtype=torch.float64),
                          atol=1e-9)
    assert nxt["connected"].squeeze(-1).tolist() == [True, False]
    assert nxt["collision"].squeeze(-1).tolist() == [False, True]
    assert nxt["step_count"].squeeze(-1).tolist() == [3, 3]
    # env 0 reaches max_steps uncovered (truncated), env 1 is covered (terminated)
    assert nxt["terminated"].squeeze(-1).tolist() == [False, True]
    assert nxt["truncated"].squeeze(-1).tolist() == [True, False]
    assert nxt["done"].squeeze(-1).tolist() == [True, True]
    state = env.get_state()
    assert torch.equal(state["position"], nxt["agents", "position"])
    assert torch.equal(state["coverage"], nxt["poi_coverage"])


def test_step_output_carries_every_done_key_on_the_env_batch_and_device():
    env = CoverageEnv(num_envs=2, seed=0, dtype=torch.float64, n_pois=2, max_steps=3)
    env.reset()
    out = env._step(_hand_state(env))
    assert out.batch_size == torch.Size([2]) and out.device == env.device
    assert out["done"].squeeze(-1).tolist() == [True, True]
    assert set(out.keys()) >= {"done", "terminated", "truncated"}


# ----------------------------------------------------------------------------- state
def test_state_tensordicts_live_on_the_env_device():
    env = CoverageEnv(num_envs=2, seed=0)
    td = env.reset()
    assert env.get_state().device == env.device
    assert CoverageEnv.state_from_tensordict(td).device == env.device
    out = env.set_state(step=[1, 2])
    assert out.device == env.device and out["done"].device == env.device
    assert env._state["step"].device == env.device


# ----------------------------------------------------------------------------- construction
def test_construction_refuses_bad_arguments_naming_them():
    from safe_coverage.envs.config import ConfigError, make_config

    with pytest.raises(ValueError, match=r"^pass either config or scenario, not both$"):
        CoverageEnv(make_config("a"), scenario="b")
    with pytest.raises(TypeError, match=r"^config must be a CoverageConfig, got dict$"):
        CoverageEnv({"n_agents": 4})
    for bad in (0, -1, 2.0, "2"):
        with pytest.raises(ValueError, match=rf"^num_envs={bad!r}: must be a positive integer$"):
            CoverageEnv(num_envs=bad)
    with pytest.raises(ValueError, match=r"^dtype=torch.float16: accepted values: torch.float32, "
                                         r"torch.float64$"):
        CoverageEnv(dtype=torch.float16)
    # float32 coordinates are refused beyond FLOAT32_MAX_AREA = 128 m, float64 ones are not
    with pytest.raises(ConfigError, match=r"^CoverageConfig.area_size=256.0 with dtype=torch.float32"):
        CoverageEnv(area_size=256.0)
    assert CoverageEnv(area_size=256.0, dtype=torch.float64).config.area_size == 256.0


def test_a_config_alone_and_a_config_with_overrides():
    from safe_coverage.envs.config import make_config

    cfg = make_config("c")
    env = CoverageEnv(cfg)
    assert env.config is cfg and env.batch_size == torch.Size([1])  # num_envs defaults to 1
    env = CoverageEnv(cfg, num_envs=3, n_pois=7)
    assert env.config == cfg.replace(n_pois=7) and env.config.n_obstacles == cfg.n_obstacles
    assert env.reset()["poi_position"].shape == (3, 7, 2)
    assert CoverageEnv().config == make_config("a")


def test_derived_buffers_stay_out_of_the_state_dict():
    env = CoverageEnv(num_envs=2, seed=0, action_type="discrete")
    assert env._others.shape == (4, 3) and env.action_table.shape == (9, 2)
    assert not {"_others", "action_table"} & set(env.state_dict())


def test_fixed_obstacles_must_clear_the_start_square_by_r_o_plus_the_margin():
    # start square of side 3 around (10, 10); R_o + spawn_margin = 0.5 + 0.5 = 1
    base = dict(n_obstacles=1, obstacle_safe_distance=0.5, spawn_margin=0.5)

    def env(p):
        return CoverageEnv(num_envs=1, seed=0, dtype=torch.float64, obstacle_positions=(p,), **base)

    msg = r"^CoverageConfig.obstacle_positions: obstacle \({}, {}\) is closer than R_o \+ spawn_margin = 1 "
    for p in [(12.5, 10.0), (7.5, 10.0), (10.0, 12.5), (10.0, 7.5),  # exactly 1 m from a side
              (11.5 + 0.8, 11.5 + 0.8)]:  # 0.8 m from each side: 1.13 m from the corner
        assert env(p).reset()["obstacle_position"].tolist() == [[list(p)]]
    for p in [(12.49, 10.0), (10.0, 12.49), (10.0, 7.51), (11.5 + 0.7, 11.5 + 0.7)]:
        with pytest.raises(ValueError, match=msg.format(*p)):
            env(p)


# ----------------------------------------------------------------------------- reset
def test_reset_draws_centres_uavs_obstacles_and_pois_from_the_env_generator_in_order():
    from safe_coverage.envs.layout import (
        sample_obstacles,
        sample_pois,
        sample_spawn_centers,
        sample_uavs,
    )

    env = CoverageEnv(scenario="c", num_envs=64, seed=3, dtype=torch.float64,
                      spawn_region="random")
    gen = torch.Generator().manual_seed(0)
    gen.set_state(env._generator.get_state())
    torch.manual_seed(123)  # the global stream must not matter
    td = env.reset()
    cfg, f64 = env.config, torch.float64
    center = sample_spawn_centers(cfg, 64, gen, "cpu", f64)
    pos = sample_uavs(cfg, 64, gen, "cpu", f64, center=center)
    obst = sample_obstacles(cfg, 64, gen, "cpu", f64, center=center)
    poi = sample_pois(cfg, 64, gen, "cpu", f64)
    assert torch.equal(td["agents", "position"], pos) and td["agents", "position"].dtype == f64
    assert torch.equal(td["obstacle_position"], obst) and torch.equal(td["poi_position"], poi)
    # the start squares are random, and every obstacle clears the UAVs of its own square
    centroid = pos.mean(1)
    assert float((centroid - 10.0).abs().amax()) > 3.0
    need = cfg.obstacle_safe_distance + cfg.spawn_margin
    gap = (obst.unsqueeze(2) - pos.unsqueeze(1)).norm(dim=-1)  # [B, K, N]
    assert float(gap.min()) >= need


def test_partial_reset_redraws_only_the_masked_envs_and_keeps_the_others_done_flags():
    from tensordict import TensorDict

    env = CoverageEnv(num_envs=4, seed=0, dtype=torch.float64, max_steps=50)
    env.reset()
    env.set_state(step=[5, 6, 7, 8])
    before = env.get_state()
    mask = torch.tensor([[True], [False], [False], [True]])
    # env 1 ended covered (terminated), env 2 at the horizon (truncated)
    term = torch.tensor([[True], [True], [False], [False]])
    trunc = torch.tensor([[False], [False], [True], [True]])
    td = TensorDict({"_reset": mask, "done": term | trunc, "terminated": term,
                     "truncated": trunc}, batch_size=[4])
    out = env._reset(td)
    after = env.get_state()
    assert after["step"].tolist() == [0, 6, 7, 0]
    for b in (1, 2):
        for key in ("position", "velocity", "poi", "coverage"):
            assert torch.equal(after[key][b], before[key][b]), (b, key)
    assert not torch.equal(after["position"][0], before["position"][0])
    assert not torch.equal(after["poi"][3], before["poi"][3])
    assert out["done"].squeeze(-1).tolist() == [False, True, True, False]
    assert out["terminated"].squeeze(-1).tolist() == [False, True, False, False]
    assert out["truncated"].squeeze(-1).tolist() == [False, False, True, False]
    assert out.device == env.device


def test_full_reset_output_carries_every_done_key_false():
    env = CoverageEnv(num_envs=3, seed=0)
    out = env._reset(None)
    for key in ("done", "terminated", "truncated"):
        assert out[key].shape == (3, 1) and out[key].dtype == torch.bool, key
        assert not bool(out[key].any()), key
    assert env.get_state()["step"].tolist() == [0, 0, 0]


# ----------------------------------------------------------------------------- observation
def test_lambda2_with_linear_weights_is_the_fiedler_value_of_the_weighted_graph():
    import numpy as np

    env = CoverageEnv(num_envs=1, seed=0, dtype=torch.float64, laplacian_weights="linear")
    env.reset()
    pos = torch.tensor([[[5.0, 5.0], [7.0, 5.0], [5.0, 9.0], [9.5, 9.0]]], dtype=torch.float64)
    out = env.set_state(position=pos)
    p = pos[0].numpy()
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    a = np.where((d <= 6.0) & (d > 0), 1.0 - d / 6.0, 0.0)  # R_c = 6
    lap = np.diag(a.sum(1)) - a
    want = np.sort(np.linalg.eigvalsh(lap))[1]
    assert want > 0.1
    assert float(out["lambda2"]) == pytest.approx(want, abs=1e-9)
    binary = CoverageEnv(num_envs=1, seed=0, dtype=torch.float64)
    binary.reset()
    assert float(binary.set_state(position=pos)["lambda2"]) != pytest.approx(want, abs=1e-3)

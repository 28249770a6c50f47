"""CBFShield as a TorchRL transform: specs, rollouts, batched envs, collectors, buffers, devices.

Uses a minimal double-integrator ``EnvBase`` (this file's own fixture, so these tests do
not depend on the coverage env) and, at the end, a short shielded rollout of
:class:`~safe_coverage.envs.CoverageEnv`.
"""

from __future__ import annotations

import functools
import math
import warnings
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import (
    Bounded,
    Categorical,
    Composite,
    LazyTensorStorage,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.transforms import Compose, StepCounter
from torchrl.envs.utils import check_env_specs

from safe_coverage.shield import CBFShield

N_AGENTS = 3


class PointMassEnv(EnvBase):
    """``N`` 2D double-integrator point agents (no speed clipping), one obstacle.

    Keys: ``("agents", "position"|"velocity"|"observation") [B, N, 2|2|4]``,
    ``("agents", "action") [B, N, 2]``, ``("agents", "reward") [B, N, 1]``,
    ``obstacle_position [B, 1, 2]``, ``done``/``terminated``/``truncated [B, 1]``.
    """

    batch_locked = True

    def __init__(
        self, num_envs: int = 4, n_agents: int = N_AGENTS, device="cpu", dtype=torch.float32, seed=0
    ):
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.dtype = dtype
        self.config = SimpleNamespace(
            dt=0.5,
            v_max=1.0,
            u_max=2.0,
            uav_radius=0.2,
            comm_radius=6.0,
            near_radius=3.0,
            obstacle_safe_distance=0.5,
            sensing_radius=2.5,
            area_size=20.0,
            n_agents=n_agents,
        )
        N, dev = n_agents, self.device
        self.full_observation_spec = Composite(
            agents=Composite(
                position=Unbounded(shape=(num_envs, N, 2), dtype=dtype, device=dev),
                velocity=Unbounded(shape=(num_envs, N, 2), dtype=dtype, device=dev),
                observation=Unbounded(shape=(num_envs, N, 4), dtype=dtype, device=dev),
                shape=(num_envs, N),
            ),
            obstacle_position=Unbounded(shape=(num_envs, 1, 2), dtype=dtype, device=dev),
            shape=(num_envs,),
        )
        self.full_action_spec = Composite(
            agents=Composite(
                action=Bounded(-2.0, 2.0, shape=(num_envs, N, 2), dtype=dtype, device=dev),
                shape=(num_envs, N),
            ),
            shape=(num_envs,),
        )
        self.full_reward_spec = Composite(
            agents=Composite(
                reward=Unbounded(shape=(num_envs, N, 1), dtype=dtype, device=dev),
                shape=(num_envs, N),
            ),
            shape=(num_envs,),
        )
        done = Categorical(2, shape=(num_envs, 1), dtype=torch.bool, device=dev)
        self.full_done_spec = Composite(
            done=done, terminated=done.clone(), truncated=done.clone(), shape=(num_envs,)
        )
        self._gen = torch.Generator().manual_seed(seed)
        self._x = self._v = None

    def _set_seed(self, seed):
        self._gen.manual_seed(int(seed) if seed is not None else 0)

    def _obs(self):
        B = self.batch_size[0]
        return TensorDict(
            {
                "agents": TensorDict(
                    {
                        "position": self._x,
                        "velocity": self._v,
                        "observation": torch.cat([self._x, self._v], -1),
                    },
                    batch_size=(B, self._x.shape[1]),
                ),
                "obstacle_position": torch.tensor(
                    [[[12.5, 10.5]]], dtype=self.dtype, device=self.device
                ).expand(B, 1, 2),
            },
            batch_size=(B,),
            device=self.device,
        )

    def _reset(self, tensordict=None, **kwargs):
        B, N = self.batch_size[0], self.config.n_agents
        base = torch.stack(
            [torch.arange(N, dtype=torch.float64) * 1.5, torch.zeros(N, dtype=torch.float64)], -1
        )
        jitter = torch.rand(B, 1, 2, generator=self._gen, dtype=torch.float64)
        x = (base + 8.0 + jitter).to(self.dtype).to(self.device)
        v = torch.zeros_like(x)
        if tensordict is not None and "_reset" in tensordict.keys() and self._x is not None:
            m = tensordict.get("_reset").reshape(B, 1, 1)
            x, v = torch.where(m, x, self._x), torch.where(m, v, self._v)
        self._x, self._v = x, v
        out = self._obs()
        zero = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        out.update({"done": zero, "terminated": zero.clone(), "truncated": zero.clone()})
        return out

    def _step(self, tensordict):
        u = tensordict.get(("agents", "action")).to(self.dtype)
        if not bool(torch.isfinite(u).all()):
            raise ValueError("the env never integrates non-finite actions")
        self._x, self._v = self._x + 0.5 * self._v, self._v + 0.5 * u
        out = self._obs()
        out.set(("agents", "reward"), -u.square().sum(-1, keepdim=True))
        zero = torch.zeros(self.batch_size[0], 1, dtype=torch.bool, device=self.device)
        out.update({"done": zero, "terminated": zero.clone(), "truncated": zero.clone()})
        return out


def make_shield(mode="joint", **kw):
    return CBFShield.for_env(PointMassEnv(1), mode=mode, **kw)


def make_env(num_envs=4, mode="joint", device="cpu", seed=0, **kw):
    base = PointMassEnv(num_envs, device=device, seed=seed)
    return TransformedEnv(base, CBFShield.for_env(base, mode=mode, **kw))


def scatter_policy(td):
    """Push every agent away from the team's centroid (breaks connectivity unshielded)."""
    x = td.get(("agents", "position"))
    out = x - x.mean(-2, keepdim=True)
    td.set(("agents", "action"), 2.0 * out / out.norm(dim=-1, keepdim=True).clamp_min(1e-6))
    return td


OUT_KEYS = [
    ("agents", "action_safe"),
    ("agents", "shield_correction"),
    ("agents", "shield_intervened"),
    "shield_fallback",
]


@pytest.fixture(autouse=True)
def _one_thread():
    """Small batched ops run single-threaded: on a shared 2-core machine intra-op threads
    contend with other processes and slow these tests down by an order of magnitude."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ----------------------------------------------------------------------------- alone
def test_transform_alone_inverse_and_forward():
    sh = make_shield()
    env = PointMassEnv(5)
    td = env.reset()
    td = scatter_policy(td)
    nominal = td.get(("agents", "action")).clone()
    out = sh.inv(td)
    assert out is not td
    assert torch.equal(td.get(("agents", "action")), nominal)  # the input is untouched
    for key in OUT_KEYS:
        assert key not in td.keys(True)
        assert key in out.keys(True)
    safe = out.get(("agents", "action"))
    assert torch.equal(safe, out.get(("agents", "action_safe")))
    assert out.get("shield_fallback").shape == (5, 1)
    assert out.get(("agents", "shield_intervened")).dtype == torch.bool
    corr = (safe - nominal).norm(dim=-1, keepdim=True)
    assert torch.allclose(out.get(("agents", "shield_correction")), corr, atol=1e-6)
    # the forward direction is a no-op
    before = td.clone()
    assert (sh(td) == before).all()


# ----------------------------------------------------------------------------- transformed env
@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_check_env_specs(mode):
    env = make_env(4, mode)
    check_env_specs(env)
    spec = env.observation_spec
    assert spec["agents", "action_safe"].shape == (4, N_AGENTS, 2)
    assert spec["agents", "shield_intervened"].dtype == torch.bool
    assert spec["shield_fallback"].shape == (4, 1)
    assert env.action_spec == env.base_env.action_spec  # the policy sees the same action space


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_rollout_keys_are_aligned_with_the_step(mode):
    env = make_env(6, mode)
    td = env.rollout(12, scatter_policy)
    nominal = td.get(("agents", "action"))
    safe = td.get(("next", "agents", "action_safe"))
    # the env executed the safe action: v_{t+1} = v_t + dt u_safe
    dv = (td.get(("next", "agents", "velocity")) - td.get(("agents", "velocity"))) / 0.5
    assert torch.allclose(dv, safe, atol=1e-5)
    # the nominal is the policy's, recomputed from the same observation
    pol = scatter_policy(td.select(("agents", "position")).clone()).get(("agents", "action"))
    assert torch.allclose(nominal, pol)
    corr = (safe - nominal).norm(dim=-1, keepdim=True)
    assert torch.allclose(td.get(("next", "agents", "shield_correction")), corr, atol=1e-5)
    assert td.get(("next", "agents", "shield_intervened")).any()
    # root entries of step t+1 repeat step t's "next" entries; zeros after reset
    assert torch.equal(td.get(("agents", "action_safe"))[:, 1:], safe[:, :-1])
    assert not td.get(("agents", "action_safe"))[:, 0].any()
    # the shielded team stays connected and collision-free on true positions
    x = td.get(("next", "agents", "position")).double()
    d = (x.unsqueeze(-2) - x.unsqueeze(-3)).norm(dim=-1) + torch.eye(
        N_AGENTS, dtype=torch.float64
    ) * 100
    assert d.min() >= 0.4 - 1e-5
    assert (td.get(("next", "agents", "velocity")).norm(dim=-1) <= 1.0 + 1e-5).all()
    # and a raw rollout of the same policy breaks connectivity (the test can fail)
    raw = PointMassEnv(6).rollout(12, scatter_policy)
    xr = raw.get(("next", "agents", "position"))
    assert ((xr.unsqueeze(-2) - xr.unsqueeze(-3)).norm(dim=-1) > 6.0).any()


def test_intervention_penalty_on_reward():
    env = make_env(4, intervention_penalty=0.5)
    ref = make_env(4)
    td = env.rollout(5, scatter_policy)
    td_ref = ref.rollout(5, scatter_policy)
    corr = td.get(("next", "agents", "shield_correction"))
    r, r0 = td.get(("next", "agents", "reward")), td_ref.get(("next", "agents", "reward"))
    assert torch.allclose(r, r0 - 0.5 * corr, atol=1e-5)
    assert (corr > 0).any()


def test_composed_with_other_transforms():
    base = PointMassEnv(3)
    env = TransformedEnv(base, Compose(StepCounter(), CBFShield.for_env(base)))
    check_env_specs(env)
    td = env.rollout(4, scatter_policy)
    assert ("next", "agents", "action_safe") in td.keys(True) and ("next", "step_count") in td.keys(
        True
    )


# ----------------------------------------------------------------------------- batched envs
@pytest.mark.parametrize("batched", [SerialEnv, ParallelEnv])
def test_shield_inside_batched_env(batched):
    kwargs = {"mp_start_method": "fork"} if batched is ParallelEnv else {}
    env = batched(2, functools.partial(make_env, 3, "decentralized"), **kwargs)
    try:
        check_env_specs(env)
        td = env.rollout(5, scatter_policy)
        assert td.get(("next", "agents", "action_safe")).shape == (2, 3, 5, N_AGENTS, 2)
        assert td.get(("next", "shield_fallback")).shape == (2, 3, 5, 1)
    finally:
        env.close()


def test_shield_around_a_batched_env():
    base = SerialEnv(2, functools.partial(PointMassEnv, 3))
    env = TransformedEnv(base, CBFShield.for_env(PointMassEnv(1), mode="joint"))
    try:
        check_env_specs(env)
        td = env.rollout(4, scatter_policy)
        safe = td.get(("next", "agents", "action_safe"))
        assert safe.shape == (2, 3, 4, N_AGENTS, 2)
        dv = (td.get(("next", "agents", "velocity")) - td.get(("agents", "velocity"))) / 0.5
        assert torch.allclose(dv, safe, atol=1e-5)
    finally:
        env.close()


# ----------------------------------------------------------------------------- collector + buffer
def test_collector_and_replay_buffer_keep_nominal_and_safe_aligned():
    env = make_env(8, "joint")
    collector = Collector(env, scatter_policy, frames_per_batch=8 * 6, total_frames=8 * 12)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=64)
    n = 0
    for batch in collector:
        assert batch.get(("next", "agents", "action_safe")).shape[-2:] == (N_AGENTS, 2)
        rb.extend(batch.reshape(-1))
        n += batch.numel()
    collector.shutdown()
    assert n == 96 and len(rb) == 96
    sample = rb.sample()
    # recompute the shield on the sampled (state, nominal): it reproduces the stored safe action
    sh = make_shield("joint")
    out = sh.filter(
        sample.get(("agents", "action")),
        sample.get(("agents", "position")),
        sample.get(("agents", "velocity")),
        sample.get("obstacle_position"),
    )
    assert torch.allclose(out.action, sample.get(("next", "agents", "action_safe")), atol=1e-6)
    assert torch.equal(out.fallback, sample.get(("next", "shield_fallback")))


def test_as_replay_buffer_transform():
    # extend applies the inverse (the stored action becomes the shielded one, with the
    # diagnostics); sample applies the forward, a no-op
    env = PointMassEnv(4)
    data = scatter_policy(env.reset())
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(16), batch_size=4, transform=make_shield()
    )
    rb.extend(data)
    stored = rb.storage.get(slice(0, 4))
    expect = make_shield().inv(data)
    assert torch.allclose(stored.get(("agents", "action")), expect.get(("agents", "action")))
    assert torch.equal(stored.get(("agents", "action")), stored.get(("agents", "action_safe")))
    s = rb.sample()
    assert ("agents", "action_safe") in s.keys(True)


# ----------------------------------------------------------------------------- errors
def test_spec_errors_name_the_key():
    base = PointMassEnv(2)

    def spec(shield, which):
        return getattr(TransformedEnv(base, shield), which)

    with pytest.raises(KeyError, match="position_key"):
        spec(CBFShield.for_env(base, position_key=("agents", "pos")), "observation_spec")
    with pytest.raises(ValueError, match="action_key"):
        spec(CBFShield.for_env(base, action_key=("agents", "act")), "action_spec")
    with pytest.raises(KeyError, match="reward_key"):
        spec(CBFShield.for_env(base, intervention_penalty=1.0, reward_key="reward"), "reward_spec")
    with pytest.raises(ValueError, match="n_agents=4"):
        spec(CBFShield.for_env(PointMassEnv(1, n_agents=4)), "observation_spec")
    with pytest.raises(AttributeError, match="config"):
        CBFShield.for_env(object())
    with pytest.raises(ValueError, match="unknown builder"):
        CBFShield.for_env(base, eta={"colision": 0.5})


def test_for_env_builds_the_paper_shield():
    sh = CBFShield.for_env(
        PointMassEnv(1), mode="decentralized", eta={"collision": 0.3}, boundary=True
    )
    names = [c.name for c in sh.constraints]
    assert names == ["collision", "connectivity", "obstacle", "velocity", "input", "boundary"]
    assert sh.constraints[0].eta == 0.3 and sh.constraints[1].eta == 0.5
    assert sh.constraints[0].neighbour_radius == 6.0 and sh.constraints[2].sensing_radius == 2.5
    assert sh.mode == "decentralized" and sh.n_agents == N_AGENTS


# ----------------------------------------------------------------------------- devices
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_device(device):
    env = make_env(4, "joint", device=device)
    env = env.to(device)
    sh = env.transform
    assert sh._pairs_i.device.type == torch.device(device).type
    td = env.rollout(3, scatter_policy)
    assert td.get(("next", "agents", "action_safe")).device.type == torch.device(device).type


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(64, N_AGENTS, 2, generator=g, dtype=torch.float64) * 2 + torch.tensor(
        [[0.0, 0.0], [1.5, 0.0], [3.0, 0.0]], dtype=torch.float64
    )
    v = torch.zeros_like(x)
    u = torch.randn(64, N_AGENTS, 2, generator=g, dtype=torch.float64) * 3
    obs = torch.full((64, 1, 2), 50.0, dtype=torch.float64)
    for mode in ("joint", "decentralized"):
        cpu = make_shield(mode).filter(u, x, v, obs)
        gpu = make_shield(mode).to("cuda").filter(u.cuda(), x.cuda(), v.cuda(), obs.cuda())
        assert torch.allclose(cpu.action, gpu.action.cpu(), atol=1e-6)


# ----------------------------------------------------------------------------- the coverage env
@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_coverage_env_short_shielded_rollout(mode):
    from safe_coverage.envs import CoverageEnv, make_config

    base = CoverageEnv(config=make_config("c"), num_envs=32, seed=1)
    env = TransformedEnv(base, CBFShield.for_env(base, mode=mode))
    check_env_specs(env)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no state is ever reported unsafe
        td = env.rollout(30, break_when_any_done=False)
    assert not td.get(("next", "collision")).any()
    assert td.get(("next", "connected")).all()
    # the speed the executed action commands (the env's own state is clipped to v_max)
    commanded = td.get(("agents", "velocity")) + base.config.dt * td.get(
        ("next", "agents", "action_safe")
    )
    assert (commanded.norm(dim=-1) <= base.config.v_max * (1 + 1e-6)).all()
    assert not math.isnan(td.get(("next", "agents", "shield_correction")).sum().item())

"""MADDPG (Lowe et al., 2017) from TorchRL's multi-agent parts.

Decentralised actors `pi_i(o_i)` (`MultiAgentMLP`, `centralized=False`) and
centralised critics `Q_i(o_1..o_N, a_1..a_N)` (`centralized=True`), trained with
`DDPGLoss` (eq. 26-27) and target networks updated by `SoftUpdate`
(`theta' <- tau theta' + (1 - tau) theta` every `target_update_interval` steps).
Exploration is TorchRL's `AdditiveGaussianModule` with a linearly annealed sigma.

`TrainConfig.actor_output` picks the actor's output layer: `"velocity"` (the paper,
Section V-C: "the output layer is the desired velocity of the UAV") is a tanh-bounded
desired velocity turned into the acceleration that tracks it in one step,
`u = clip((v_des - v) / dt, u_max)` - a differentiable, deterministic part of the
policy, so the env's action, the shield and the critic all see accelerations;
`"acceleration"` outputs the acceleration directly.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import MLP, AdditiveGaussianModule, MultiAgentMLP, TanhModule
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from ..envs.model import velocity_tracking_acceleration
from .base import GROUP, AlgorithmParts, register_algorithm
from .off_policy import OffPolicyAlgorithm

__all__ = ["MADDPG", "AlgorithmParts", "GROUP", "STATE_KEYS", "make_actor", "make_critic"]


class VelocityHead(nn.Module):
    """Desired velocity -> the acceleration that tracks it in one step (norm-clipped)."""

    def __init__(self, dt: float, v_max: float, u_max: float) -> None:
        super().__init__()
        self.dt, self.v_max, self.u_max = dt, v_max, u_max

    def forward(self, v_cmd: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return velocity_tracking_acceleration(v_cmd, v, self.dt, self.v_max, self.u_max)


STATE_KEYS = [(GROUP, "position"), (GROUP, "velocity"), "poi_position", "poi_coverage",
              "obstacle_position"]
"""Root keys of the coverage env's true state, read by the `critic_input="state"` critic
(the replay buffer keeps them for t and t+1)."""


class StateActionFeatures(nn.Module):
    """The global state (and the joint action) as one flat, normalised vector.

    `[x_1..x_N / W, v_1..v_N / v_max, p_1..p_M / W, remaining_m / C*, obstacles / W,
    u_1..u_N / u_max]` - every PoI once, in index order, whatever the agents observe;
    called without `act` (a state-value critic) the action block is left out.
    """

    def __init__(self, area_size: float, v_max: float, u_max: float, target: float) -> None:
        super().__init__()
        self.area_size, self.v_max, self.u_max, self.target = area_size, v_max, u_max, target

    def forward(self, pos, vel, poi, cov, obst, act=None):
        flat = lambda t: t.flatten(-2)  # noqa: E731
        remaining = (self.target - cov).clamp_min(0) / self.target
        parts = [flat(pos) / self.area_size, flat(vel) / self.v_max,
                 flat(poi) / self.area_size, remaining, flat(obst) / self.area_size]
        if act is not None:
            parts.append(flat(act) / self.u_max)
        return torch.cat(parts, -1)


def state_dim(env_config, n_agents: int) -> int:
    """Length of [`StateActionFeatures`][safe_coverage.algorithms.maddpg.StateActionFeatures]'
    state block: `4 N + 3 M + 2 K`."""
    return n_agents * 4 + env_config.n_pois * 3 + env_config.n_obstacles * 2


class _PerAgentValue(nn.Module):
    """MLP on the flat state-action -> one value per agent `[..., N, 1]`."""

    def __init__(self, in_dim: int, n_agents: int, cfg, device) -> None:
        super().__init__()
        self.net = MLP(in_features=in_dim, out_features=n_agents, depth=cfg.depth,
                       num_cells=cfg.hidden, activation_class=nn.ReLU, device=device)

    def forward(self, x):
        return self.net(x).unsqueeze(-1)


def make_critic(env: EnvBase, cfg, obs_dim: int, act_dim: int, n_agents: int, device):
    """The critic `Q_i` writing `(agents, state_action_value) [..., N, 1]`.

    `cfg.critic_input` picks its input: `"observations"` (MADDPG as published: every
    agent's observation and action, `MultiAgentMLP(centralized=True)`), `"state"`
    (MADDPG with the environment state as `x`, which Lowe et al. allow: the true
    positions, velocities and PoI states once, in index order, plus the joint action) or
    `"local"` (each agent's own observation and action, `centralized=False`: an
    independent critic, IDDPG).
    """
    if cfg.critic_input == "state":
        e = env.config
        feats = StateActionFeatures(e.area_size, e.v_max, e.u_max, e.coverage_target)
        in_dim = state_dim(e, n_agents) + n_agents * act_dim
        return TensorDictSequential(
            TensorDictModule(feats, in_keys=[*STATE_KEYS, (GROUP, "action")],
                             out_keys=["state_action"]),
            TensorDictModule(_PerAgentValue(in_dim, n_agents, cfg, device),
                             in_keys=["state_action"],
                             out_keys=[(GROUP, "state_action_value")]),
        )
    critic_net = MultiAgentMLP(
        n_agent_inputs=obs_dim + act_dim, n_agent_outputs=1, n_agents=n_agents,
        centralized=cfg.critic_input == "observations", share_params=cfg.share_params,
        device=device, depth=cfg.depth, num_cells=cfg.hidden, activation_class=nn.ReLU,
    )
    return TensorDictSequential(
        TensorDictModule(
            lambda obs, act: torch.cat([obs, act], dim=-1),
            in_keys=[(GROUP, "observation"), (GROUP, "action")],
            out_keys=[(GROUP, "obs_action")],
        ),
        TensorDictModule(critic_net, in_keys=[(GROUP, "obs_action")],
                         out_keys=[(GROUP, "state_action_value")]),
    )


def make_actor(env: EnvBase, cfg, actor_net: MultiAgentMLP, out_key=(GROUP, "action"),
               tanh: TanhModule | None = None) -> TensorDictSequential:
    """The deterministic actor `observation -> out_key` around `actor_net`.

    `cfg.actor_output == "velocity"` (the paper, Section V-C): `MultiAgentMLP ->
    TanhModule` (a desired velocity in `[-v_max, v_max]` at `("agents",
    "velocity_command")`) `-> VelocityHead` (`u = clip((v_des - v) / dt, u_max)` at
    `out_key`); `"acceleration"`: `MultiAgentMLP -> TanhModule` onto the action
    spec's bounds at `out_key`. Called twice with the same `actor_net` (and, for the
    velocity output, the same `tanh`) the two chains share their weights; this shape is
    what [`AgentActor.from_policy`][safe_coverage.deploy.AgentActor.from_policy] exports.
    """
    act_spec = env.full_action_spec_unbatched[GROUP, "action"]
    head = [TensorDictModule(actor_net, in_keys=[(GROUP, "observation")],
                             out_keys=[(GROUP, "param")])]
    if cfg.actor_output == "velocity":
        env_cfg = env.config
        head += [
            tanh or TanhModule(in_keys=[(GROUP, "param")],
                               out_keys=[(GROUP, "velocity_command")],
                               low=-env_cfg.v_max, high=env_cfg.v_max),
            TensorDictModule(
                VelocityHead(env_cfg.dt, env_cfg.v_max, env_cfg.u_max),
                in_keys=[(GROUP, "velocity_command"), (GROUP, "velocity")],
                out_keys=[out_key],
            ),
        ]
    else:
        head.append(TanhModule(in_keys=[(GROUP, "param")], out_keys=[out_key], spec=act_spec))
    return TensorDictSequential(*head)


def make_actor_net(env: EnvBase, cfg, activation_class=nn.ReLU) -> nn.Module:
    """The decentralised actor network `o_i -> R^2` (`share_params`, `depth`, `hidden`):
    a `MultiAgentMLP`, or for `cfg.actor_encoder == "deepsets"` the permutation-invariant
    `safe_coverage.algorithms.encoders.DeepSetsActor`."""
    if cfg.actor_encoder == "deepsets":
        from .encoders import make_deepsets_actor_net

        return make_deepsets_actor_net(env, cfg, activation_class)
    obs_spec = env.full_observation_spec_unbatched[GROUP, "observation"]
    act_spec = env.full_action_spec_unbatched[GROUP, "action"]
    return MultiAgentMLP(
        n_agent_inputs=obs_spec.shape[-1], n_agent_outputs=act_spec.shape[-1],
        n_agents=obs_spec.shape[-2], centralized=False, share_params=cfg.share_params,
        device=torch.device(cfg.device), depth=cfg.depth, num_cells=cfg.hidden,
        activation_class=activation_class,
    )


@register_algorithm
class MADDPG(OffPolicyAlgorithm):
    """MADDPG for a multi-agent continuous-action env (group `"agents"`)."""

    name = "maddpg"
    uses_shield = False
    config_fields = OffPolicyAlgorithm.config_fields | {
        "actor_encoder", "actor_output", "critic_input", "depth", "exploration_frames", "hidden",
        "lr_actor", "lr_critic", "share_params", "sigma_end", "sigma_init", "tau"}

    @classmethod
    def supports_continuous_actions(cls) -> bool:
        return True

    @classmethod
    def supports_discrete_actions(cls) -> bool:
        return False

    @classmethod
    def has_centralized_critic(cls) -> bool:
        return True

    def critic_state_keys(self) -> list:
        return list(STATE_KEYS) if self.cfg.critic_input == "state" else []

    @classmethod
    def build(cls, env: EnvBase, cfg) -> AlgorithmParts:
        """Actor, critic, DDPG loss, optimisers and target updater for `env`'s specs."""
        obs_spec = env.full_observation_spec_unbatched[GROUP, "observation"]
        act_spec = env.full_action_spec_unbatched[GROUP, "action"]
        n_agents, obs_dim = obs_spec.shape[-2], obs_spec.shape[-1]
        act_dim = act_spec.shape[-1]
        device = torch.device(cfg.device)
        u_max = float(act_spec.space.high.max())
        policy = make_actor(env, cfg, make_actor_net(env, cfg))
        noise = AdditiveGaussianModule(
            spec=act_spec, sigma_init=cfg.sigma_init * u_max, sigma_end=cfg.sigma_end * u_max,
            annealing_num_steps=cfg.exploration_frames, action_key=(GROUP, "action"),
            device=device,
        )
        exploration_policy = TensorDictSequential(policy, noise)
        critic = make_critic(env, cfg, obs_dim, act_dim, n_agents, device)
        loss = DDPGLoss(actor_network=policy, value_network=critic, delay_value=True,
                        loss_function="l2")
        loss.set_keys(
            state_action_value=(GROUP, "state_action_value"),
            reward=(GROUP, "reward"),
            done=(GROUP, "done"),
            terminated=(GROUP, "terminated"),
        )
        loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
        # n-step transitions (TrainConfig.n_steps) carry their bootstrap exponent k here
        loss.value_estimator.set_keys(steps_to_next_obs=(GROUP, "steps_to_next_obs"))
        optimizers = {
            "actor": torch.optim.Adam(loss.actor_network_params.flatten_keys().values(),
                                      lr=cfg.lr_actor),
            "critic": torch.optim.Adam(loss.value_network_params.flatten_keys().values(),
                                       lr=cfg.lr_critic),
        }
        return AlgorithmParts(
            policy=policy, exploration_policy=exploration_policy, exploration_module=noise,
            loss=loss, optimizers=optimizers, target_updater=SoftUpdate(loss, eps=cfg.tau),
            loss_keys={"actor": "loss_actor", "critic": "loss_value"},
        )

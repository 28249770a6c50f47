r"""Shielded MAPPO and IPPO (Yu et al., 2022; de Witt et al., 2020) from TorchRL's parts.

On-policy: every round collects `frames_per_batch` frames with the current stochastic
policy (many envs at once; the CBF shield is part of the environment), computes
TorchRL's `GAE` per agent, and takes `ppo_epochs` passes of minibatches of
`minibatch_size` over that batch with `ClipPPOLoss`; the batch is then dropped (no
replay across batches).

**Policy.** A Gaussian over each UAV's acceleration,
$\pi_\theta(u_i \mid o_i) = \mathcal N(\mu_\theta(o_i), \operatorname{diag}\sigma^2)$,
with a state-independent, learned $\sigma$ (initially `sigma_init * u_max`) and the
mean $\mu_\theta$ computed exactly as MADDPG's deterministic actor (`actor_output`:
`"velocity"`, a tanh-bounded desired velocity tracked in one step,
$\mu = \operatorname{clip}((v_{des} - v_i)/dt, u_{max})$, or `"acceleration"`, a
tanh-bounded acceleration). A sample outside the bounds is clipped by the env
(`||u|| <= u_max`) or projected by the shield; PPO's ratio uses the density of the
*sampled* nominal action stored at `("agents", "action")`, never the executed safe
action `("next", "agents", "action_safe")`:

$$ r_t(\theta) = \exp\big(\log\pi_\theta(u^{nom}_t \mid o_t) - \log\pi_{\theta_{old}}(u^{nom}_t \mid o_t)\big),
\qquad L^{clip} = -\mathbb E\big[\min(r_t A_t,\ \operatorname{clip}(r_t, 1-\epsilon, 1+\epsilon) A_t)\big]. $$

The shield belongs to the environment's transition: the agent chose $u^{nom}$, the world
executed $u^{safe}(u^{nom}, x)$. Deterministic evaluation and deployment use the mean
$\mu_\theta$ (`AlgorithmParts.policy`, the same module chain as MADDPG's policy, so
[`AgentActor`][safe_coverage.deploy.AgentActor], `export_actor` and the UAV controller
take it unchanged, and a MADDPG or imitation checkpoint's policy weights load into it).

**Critic.** $V_i$ per agent at `("agents", "state_value")`: MAPPO's sees every agent's
observation (`critic_input="observations"`, `MultiAgentMLP(centralized=True)`) or the
env's true state (`critic_input="state"`, as MADDPG's state critic, without the
action); IPPO's sees only its own observation. Advantages are GAE($\gamma$, $\lambda$)
per agent on the agent's own reward, normalised per minibatch and agent.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.nn.distributions import AddStateIndependentNormalScale
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import EnvBase
from torchrl.modules import IndependentNormal, MultiAgentMLP, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from .base import (
    GROUP,
    SHIELD_CONFIG_FIELDS,
    Algorithm,
    AlgorithmParts,
    expand_done_to_agents,
    register_algorithm,
)
from .maddpg import (
    STATE_KEYS,
    StateActionFeatures,
    _PerAgentValue,
    make_actor,
    make_actor_net,
    state_dim,
)

__all__ = ["IPPO", "MAPPO", "PolicyScale", "LOG_PROB_KEY"]

LOG_PROB_KEY = (GROUP, "action_log_prob")
"""Where the collecting policy writes `log pi_old(u_nominal | o)`."""

_LOGGED = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "clip_fraction",
           "kl_approx")


class PolicyScale(AddStateIndependentNormalScale):
    """The Gaussian policy's learned, state-independent std `sigma = exp(log_sigma)`.

    `loc -> (loc, scale)`; it is the exploration module of MAPPO / IPPO: their
    exploration is learned, nothing anneals, so `step` does nothing.
    """

    def step(self, frames: int = 1) -> None:
        """No schedule: the std is a parameter of the policy."""


class _PPO(Algorithm):
    """Clipped PPO behind the shield; MAPPO and IPPO differ in the critic's input."""

    uses_shield = True
    config_fields = Algorithm.config_fields | SHIELD_CONFIG_FIELDS | {
        "actor_encoder", "actor_output", "clip_epsilon", "critic_coef", "critic_input", "depth",
        "entropy_coef", "gae_lambda", "gamma", "hidden", "lr_actor", "lr_critic",
        "max_grad_norm", "minibatch_size", "ppo_epochs", "ppo_shield", "reward_scale",
        "share_params", "sigma_init"}
    shield_switch = "ppo_shield"

    @classmethod
    def supports_continuous_actions(cls) -> bool:
        return True

    @classmethod
    def supports_discrete_actions(cls) -> bool:
        return False

    @classmethod
    def on_policy(cls) -> bool:
        return True

    @classmethod
    def shielded(cls, cfg) -> bool:
        """`TrainConfig.ppo_shield` (default `True`)."""
        return bool(cfg.ppo_shield)

    @classmethod
    def critic_input(cls, cfg) -> str:
        """`"observations"`, `"state"` or `"local"`."""
        raise NotImplementedError

    @classmethod
    def validate_config(cls, cfg, fail) -> None:
        if cfg.minibatch_size > cfg.frames_per_batch:
            fail("minibatch_size", f"must be <= frames_per_batch = {cfg.frames_per_batch}")

    # ---------------------------------------------------------------- modules
    @classmethod
    def make_critic(cls, env: EnvBase, cfg) -> TensorDictModule:
        """`V_i` at `("agents", "state_value") [..., N, 1]` (see the module docstring)."""
        obs_spec = env.full_observation_spec_unbatched[GROUP, "observation"]
        n_agents, obs_dim = obs_spec.shape[-2], obs_spec.shape[-1]
        device = torch.device(cfg.device)
        kind = cls.critic_input(cfg)
        if kind == "state":
            e = env.config
            feats = StateActionFeatures(e.area_size, e.v_max, e.u_max, e.coverage_target)
            return TensorDictSequential(
                TensorDictModule(feats, in_keys=list(STATE_KEYS), out_keys=["state"]),
                TensorDictModule(_PerAgentValue(state_dim(e, n_agents), n_agents, cfg, device),
                                 in_keys=["state"], out_keys=[(GROUP, "state_value")]),
            )
        net = MultiAgentMLP(
            n_agent_inputs=obs_dim, n_agent_outputs=1, n_agents=n_agents,
            centralized=kind == "observations", share_params=cfg.share_params, device=device,
            depth=cfg.depth, num_cells=cfg.hidden, activation_class=nn.ReLU,
        )
        return TensorDictModule(net, in_keys=[(GROUP, "observation")],
                                out_keys=[(GROUP, "state_value")])

    @classmethod
    def build(cls, env: EnvBase, cfg) -> AlgorithmParts:
        """Gaussian actor, critic, `ClipPPOLoss` with `GAE` and one Adam optimiser."""
        act_spec = env.full_action_spec_unbatched[GROUP, "action"]
        n_agents, act_dim = act_spec.shape[-2], act_spec.shape[-1]
        u_max = float(act_spec.space.high.max())
        actor_net = make_actor_net(env, cfg)
        policy = make_actor(env, cfg, actor_net)  # the mean, at ("agents", "action")
        tanh = policy.module[1] if cfg.actor_output == "velocity" else None
        mean = make_actor(env, cfg, actor_net, out_key=(GROUP, "loc"), tanh=tanh)
        scale = PolicyScale((act_dim,) if cfg.share_params else (n_agents, act_dim),
                            init_value=math.log(cfg.sigma_init * u_max),
                            device=torch.device(cfg.device))
        actor = ProbabilisticActor(
            TensorDictSequential(mean, TensorDictModule(
                scale, in_keys=[(GROUP, "loc")], out_keys=[(GROUP, "loc"), (GROUP, "scale")])),
            in_keys={"loc": (GROUP, "loc"), "scale": (GROUP, "scale")},
            out_keys=[(GROUP, "action")], distribution_class=IndependentNormal,
            return_log_prob=True, log_prob_key=LOG_PROB_KEY,
        )
        loss = ClipPPOLoss(
            actor_network=actor, critic_network=cls.make_critic(env, cfg),
            clip_epsilon=cfg.clip_epsilon, entropy_bonus=cfg.entropy_coef > 0,
            entropy_coeff=cfg.entropy_coef, critic_coeff=cfg.critic_coef,
            loss_critic_type="l2", normalize_advantage=True,
            normalize_advantage_exclude_dims=(-2,),  # per agent: [B, N, 1] over B
        )
        loss.set_keys(
            reward=(GROUP, "reward"), action=(GROUP, "action"), done=(GROUP, "done"),
            terminated=(GROUP, "terminated"), advantage=(GROUP, "advantage"),
            value_target=(GROUP, "value_target"), value=(GROUP, "state_value"),
            sample_log_prob=LOG_PROB_KEY,
        )
        loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.gae_lambda)
        optimizer = torch.optim.Adam([
            {"params": list(loss.actor_network_params.flatten_keys().values()),
             "lr": cfg.lr_actor},
            {"params": list(loss.critic_network_params.flatten_keys().values()),
             "lr": cfg.lr_critic},
        ])
        return AlgorithmParts(
            policy=policy, exploration_policy=actor, exploration_module=scale, loss=loss,
            optimizers={"ppo": optimizer}, target_updater=None,
            loss_keys={"ppo": "loss_objective"},
        )

    # ---------------------------------------------------------------- data path
    def make_buffer(self) -> TensorDictReplayBuffer:
        """The current batch only, drawn without replacement in minibatches."""
        cfg = self.cfg
        return TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.frames_per_batch, device=cfg.device),
            sampler=SamplerWithoutReplacement(drop_last=True), batch_size=cfg.minibatch_size,
        )

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """Collected `[B, T]` batch -> `[B * T]` samples with GAE advantages.

        Expands `done` / `terminated` to the agents' reward shape, scales the reward
        by `reward_scale` and writes `("agents", "advantage")` and
        `("agents", "value_target")` with the current critic (truncated episodes and the
        batch's last step bootstrap from `V(o_{t+1})`).
        """
        nxt = batch.get("next")
        expand_done_to_agents(nxt)
        nxt.set((GROUP, "reward"), nxt.get((GROUP, "reward")) * self.cfg.reward_scale)
        loss = self.parts.loss
        with torch.no_grad():
            loss.value_estimator(batch, params=loss.critic_network_params,
                                 target_params=loss.target_critic_network_params)
        keep = [(GROUP, k) for k in ("observation", "velocity", "action", "action_log_prob",
                                     "advantage", "value_target", "state_value")]
        if self.critic_input(self.cfg) == "state":
            keep += list(STATE_KEYS)
        return batch.select(*keep).reshape(-1)

    def store(self, buffer: TensorDictReplayBuffer, data: TensorDictBase) -> None:
        """Replace the buffer's content by this batch (on-policy: no replay)."""
        buffer.empty()
        buffer.extend(data)

    def update(self, buffer: TensorDictReplayBuffer, counters: dict[str, int]) -> dict[str, float]:
        """`ppo_epochs` passes of `len(buffer) // minibatch_size` minibatches."""
        p, cfg = self.parts, self.cfg
        opt = p.optimizers["ppo"]
        sums: dict[str, float] = {}
        n = 0
        for _ in range(cfg.ppo_epochs):
            for _ in range(len(buffer) // cfg.minibatch_size):
                out = p.loss(buffer.sample())
                total = out["loss_objective"] + out["loss_critic"]
                if "loss_entropy" in out.keys():
                    total = total + out["loss_entropy"]
                self._step(opt, total)
                for k in _LOGGED:
                    if k in out.keys():
                        sums[k] = sums.get(k, 0.0) + float(out[k].detach().float().mean())
                counters["updates"] += 1
                n += 1
        return {k: v / max(n, 1) for k, v in sums.items()}


@register_algorithm
class MAPPO(_PPO):
    """MAPPO: a centralised critic over every agent's observation or the env state."""

    name = "mappo"

    @classmethod
    def has_centralized_critic(cls) -> bool:
        return True

    @classmethod
    def critic_input(cls, cfg) -> str:
        return cfg.critic_input

    @classmethod
    def validate_config(cls, cfg, fail) -> None:
        super().validate_config(cfg, fail)
        if cfg.critic_input == "local":
            fail("critic_input", "a local critic is IPPO: use algo='ippo' (MAPPO accepts "
                                 "'observations', 'state')")


@register_algorithm
class IPPO(_PPO):
    """IPPO: each agent's critic sees only its own observation."""

    name = "ippo"

    @classmethod
    def has_centralized_critic(cls) -> bool:
        return False

    @classmethod
    def critic_input(cls, cfg) -> str:
        return "local"

    @classmethod
    def validate_config(cls, cfg, fail) -> None:
        super().validate_config(cfg, fail)
        if cfg.critic_input == "state":
            fail("critic_input", "IPPO's critic is local; the state critic is MAPPO's "
                                 "(algo='mappo')")

"""Independent Q-learning (Tan, 1993) with deep Q-networks, from TorchRL's parts.

Every UAV learns its own `Q_i(o_i, .)` over the discrete-action variant of the env
(`MultiAgentMLP`, `centralized=False`; `QValueModule`; `DQNLoss`), treating the
others as part of the environment. Safety is reward-only, as in the paper; with
`TrainConfig.iql_shield` the same learners act through the CBF shield (the chosen
direction's acceleration is filtered on the continuous env, `DiscreteActions`).
Exploration: TorchRL's `EGreedyModule` with linearly annealed epsilon.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import EGreedyModule, MultiAgentMLP, QValueModule
from torchrl.objectives import DQNLoss, SoftUpdate, ValueEstimators

from .base import GROUP, SHIELD_CONFIG_FIELDS, AlgorithmParts, register_algorithm
from .off_policy import OffPolicyAlgorithm

__all__ = ["IQL"]


@register_algorithm
class IQL(OffPolicyAlgorithm):
    """Independent DQN learners for the discrete-action coverage env."""

    name = "iql"
    uses_shield = False
    config_fields = OffPolicyAlgorithm.config_fields | SHIELD_CONFIG_FIELDS | {
        "depth", "eps_end", "eps_init", "exploration_frames", "hidden", "iql_shield",
        "lr_critic", "share_params", "tau"}
    shield_switch = "iql_shield"

    @classmethod
    def supports_continuous_actions(cls) -> bool:
        return False

    @classmethod
    def supports_discrete_actions(cls) -> bool:
        return True

    @classmethod
    def has_centralized_critic(cls) -> bool:
        return False

    @classmethod
    def shielded(cls, cfg) -> bool:
        """`TrainConfig.iql_shield` (default `False`: the paper's unshielded baseline)."""
        return bool(cfg.iql_shield)

    @classmethod
    def build(cls, env: EnvBase, cfg) -> AlgorithmParts:
        obs_spec = env.full_observation_spec_unbatched[GROUP, "observation"]
        full_spec = env.full_action_spec_unbatched
        act_spec = full_spec[GROUP, "action"]
        n_agents, obs_dim = obs_spec.shape[-2], obs_spec.shape[-1]
        n_actions = int(act_spec.space.n)
        device = torch.device(cfg.device)
        qnet = MultiAgentMLP(
            n_agent_inputs=obs_dim, n_agent_outputs=n_actions, n_agents=n_agents,
            centralized=False, share_params=cfg.share_params, device=device,
            depth=cfg.depth, num_cells=cfg.hidden, activation_class=nn.ReLU,
        )
        value = TensorDictModule(qnet, in_keys=[(GROUP, "observation")],
                                 out_keys=[(GROUP, "action_value")])
        qvalue = QValueModule(
            action_value_key=(GROUP, "action_value"),
            out_keys=[(GROUP, "action"), (GROUP, "action_value"), (GROUP, "chosen_action_value")],
            spec=full_spec, action_space=None,
        )
        policy = TensorDictSequential(value, qvalue)
        greedy = EGreedyModule(
            spec=full_spec, eps_init=cfg.eps_init, eps_end=cfg.eps_end,
            annealing_num_steps=cfg.exploration_frames, action_key=(GROUP, "action"),
            device=device,
        )
        exploration_policy = TensorDictSequential(policy, greedy)
        loss = DQNLoss(policy, delay_value=True, loss_function="l2", action_space=act_spec)
        loss.set_keys(
            action_value=(GROUP, "action_value"),
            action=(GROUP, "action"),
            value=(GROUP, "chosen_action_value"),
            reward=(GROUP, "reward"),
            done=(GROUP, "done"),
            terminated=(GROUP, "terminated"),
        )
        loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
        # n-step transitions (TrainConfig.n_steps) carry their bootstrap exponent k here
        loss.value_estimator.set_keys(steps_to_next_obs=(GROUP, "steps_to_next_obs"))
        optimizers = {"value": torch.optim.Adam(loss.parameters(), lr=cfg.lr_critic)}
        return AlgorithmParts(
            policy=policy, exploration_policy=exploration_policy, exploration_module=greedy,
            loss=loss, optimizers=optimizers, target_updater=SoftUpdate(loss, eps=cfg.tau),
            loss_keys={"value": "loss"},
        )

r"""DAgger (Ross, Gordon and Bagnell, 2011): a reactive actor imitates a shielded controller.

The learner is MARLSP's actor (decentralised, `observation -> velocity command ->
acceleration`; same modules, so its weights load into MARLSP for RL fine-tuning with
`init_policy_from`). The expert is a registered controller
(`safe_coverage.policies.make_controller`, `TrainConfig.expert`; the lookahead
planner by default, which simulates behind the run's own shield). The training env is
shielded, as for MARLSP.

Collection runs the mixture policy of DAgger: at every step of every env the expert's
action is executed with probability $\beta$ (`expert_mix_init` annealed linearly to
`expert_mix_end` over `exploration_frames`), the learner's otherwise, and the
expert's label is recorded on every visited state either way. The aggregated data set
(the replay buffer, `buffer_size` samples) trains the learner by regression on the
expert's velocity command,

$$
\mathcal{L}(\theta) = \frac{1}{N\,|\mathcal{B}|}\sum_{\mathcal{B}}\sum_{i=1}^{N}
\Big\| \frac{v^{cmd}_{\theta}(o_i) - v^{cmd, *}_i}{v_{max}} \Big\|^2 ,
$$

`updates_per_batch` minibatches of `batch_size` per collected batch
(`TrainConfig.actor_output` must be `"velocity"`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type

from .base import GROUP, SHIELD_CONFIG_FIELDS, Algorithm, AlgorithmParts, register_algorithm
from .maddpg import make_actor, make_actor_net

__all__ = ["DAgger", "ExpertMixture", "ImitationLoss"]

VCMD = (GROUP, "velocity_command")
EXPERT_VCMD = (GROUP, "expert_velocity_command")


class ExpertMixture(TensorDictModuleBase):
    """DAgger's collection policy: expert or learner per env and step, expert labels always.

    Writes `("agents", "action")` (the executed nominal action) and
    `("agents", "expert_velocity_command")` (the label). `beta` anneals linearly
    from `beta_init` to `beta_end` over `annealing_num_steps` frames (`step`). Under
    `ExplorationType.DETERMINISTIC` the learner alone acts.

    Args:
        learner: the deterministic actor (writes `("agents", "action")` and
            `("agents", "velocity_command")`).
        expert: a controller with `command(td) -> (v_cmd, u)`.
        beta_init, beta_end: the expert's probability at the start / the end.
        annealing_num_steps: frames of the linear anneal.
    """

    def __init__(self, learner: nn.Module, expert: nn.Module, beta_init: float,
                 beta_end: float, annealing_num_steps: int) -> None:
        super().__init__()
        self.learner, self.expert = learner, expert
        self.in_keys = list(dict.fromkeys([*learner.in_keys, *expert.in_keys]))
        self.out_keys = [(GROUP, "action"), EXPERT_VCMD]
        self.beta_init, self.beta_end = float(beta_init), float(beta_end)
        self.annealing_num_steps = int(annealing_num_steps)
        self.register_buffer("frames", torch.zeros((), dtype=torch.int64))

    @property
    def beta(self) -> float:
        f = min(int(self.frames) / self.annealing_num_steps, 1.0)
        return self.beta_init + f * (self.beta_end - self.beta_init)

    def step(self, frames: int = 1) -> None:
        self.frames += frames

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.learner(tensordict)
        if exploration_type() == ExplorationType.DETERMINISTIC:
            return tensordict
        v_cmd, u = self.expert.command(tensordict)
        tensordict.set(EXPERT_VCMD, v_cmd)
        return self.mix(tensordict, u)

    def mix(self, tensordict: TensorDictBase, expert_u: Tensor) -> TensorDictBase:
        """Execute `expert_u` in each env with probability `beta`, else the learner's
        action already in `tensordict`."""
        learner_u = tensordict.get((GROUP, "action"))
        B = learner_u.shape[0]
        use_expert = torch.rand(B, 1, 1, device=learner_u.device) < self.beta
        tensordict.set((GROUP, "action"),
                       torch.where(use_expert, expert_u.to(learner_u.dtype), learner_u))
        return tensordict


class ImitationLoss(nn.Module):
    """The mean squared error of the learner's velocity command against the expert's,
    in units of `v_max` (`loss_imitation`)."""

    def __init__(self, learner: nn.Module, v_max: float) -> None:
        super().__init__()
        self.learner, self.v_max = learner, float(v_max)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.learner(tensordict.clone(False))
        err = (out.get(VCMD) - tensordict.get(EXPERT_VCMD)) / self.v_max
        return TensorDict({"loss_imitation": err.square().sum(-1).mean()}, batch_size=[])


def validate_expert_mix(cfg, fail) -> None:
    """`expert_mix_init` and `expert_mix_end` are probabilities."""
    for name in ("expert_mix_init", "expert_mix_end"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
            fail(name, "must be a probability in [0, 1]")


@register_algorithm
class DAgger(Algorithm):
    """DAgger onto MARLSP's actor behind the shield (see the module docstring)."""

    name = "dagger"
    uses_shield = True
    config_fields = Algorithm.config_fields | SHIELD_CONFIG_FIELDS | {
        "actor_encoder", "actor_output", "batch_size", "buffer_size", "depth", "expert",
        "expert_mix_end", "expert_mix_init", "expert_options", "exploration_frames", "hidden",
        "init_random_frames", "lr_actor", "max_grad_norm", "share_params", "updates_per_batch"}

    @classmethod
    def supports_continuous_actions(cls) -> bool:
        return True

    @classmethod
    def supports_discrete_actions(cls) -> bool:
        return False

    @classmethod
    def has_centralized_critic(cls) -> bool:
        return False

    @classmethod
    def validate_config(cls, cfg, fail) -> None:
        from ..policies import controller_names

        if cfg.expert not in controller_names():
            fail("expert", f"accepted values: {controller_names()}")
        if not isinstance(cfg.expert_options, dict):
            fail("expert_options", "must be a mapping of the expert controller's options")
        validate_expert_mix(cfg, fail)
        if cfg.actor_output != "velocity":
            fail("actor_output", "DAgger imitates the expert's velocity command: use 'velocity'")

    @classmethod
    def build(cls, env: EnvBase, cfg) -> AlgorithmParts:
        from ..policies import make_controller

        base = env.base_env if hasattr(env, "base_env") else env
        learner = make_actor(env, cfg, make_actor_net(env, cfg))
        shield = cfg.shield_spec()  # the planner simulates behind the run's shield
        expert = make_controller(cfg.expert, base.config, shield_options=shield,
                                 **cfg.expert_options)
        mixture = ExpertMixture(learner, expert, cfg.expert_mix_init, cfg.expert_mix_end,
                                cfg.exploration_frames)
        loss = ImitationLoss(learner, base.config.v_max)
        opt = torch.optim.Adam(learner.parameters(), lr=cfg.lr_actor)
        return AlgorithmParts(
            policy=learner, exploration_policy=mixture, exploration_module=mixture, loss=loss,
            optimizers={"actor": opt}, target_updater=None,
            loss_keys={"actor": "loss_imitation"},
        )

    def make_buffer(self) -> TensorDictReplayBuffer:
        return TensorDictReplayBuffer(
            storage=LazyTensorStorage(self.cfg.buffer_size, device=self.cfg.device),
            sampler=RandomSampler(), batch_size=self.cfg.batch_size,
        )

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """The visited states with the expert's labels, flat `[num_envs * T]`."""
        return batch.select((GROUP, "observation"), (GROUP, "velocity"), EXPERT_VCMD).reshape(-1)

    def ready(self, frames: int, buffer: TensorDictReplayBuffer) -> bool:
        return len(buffer) >= self.cfg.batch_size

    def update(self, buffer: TensorDictReplayBuffer, counters: dict[str, int]) -> dict[str, float]:
        total = 0.0
        for _ in range(self.cfg.updates_per_batch):
            loss = self.parts.loss(buffer.sample()).get("loss_imitation")
            self._step(self.parts.optimizers["actor"], loss)
            total += float(loss.detach())
            counters["updates"] += 1
        return {"loss_imitation": total / self.cfg.updates_per_batch}

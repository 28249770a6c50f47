"""The replay-buffer family (MADDPG, MARLSP, IQL): transitions, n-step targets, updates.

Each collected batch becomes flat transitions `(o_t, a_t, r_{t+1}, o_{t+1}, done)`
(TorchRL's `MultiStep` turns them into n-step transitions when `n_steps > 1`) in a
`TensorDictReplayBuffer` of `buffer_size`; every round of updates draws
`updates_per_batch` minibatches of `batch_size` from it, uniformly, and steps each
optimiser on its loss, with a target-network update every `target_update_interval`
gradient steps.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.postprocs import MultiStep
from torchrl.data.replay_buffers.samplers import RandomSampler

from .base import GROUP, Algorithm, expand_done_to_agents

__all__ = ["OffPolicyAlgorithm", "STEPS_KEY"]

STEPS_KEY = "steps_to_next_obs"
"""Written by `MultiStep`: the bootstrap exponent `k` of an n-step transition."""

_TRANSITION_KEYS = [
    (GROUP, "observation"), (GROUP, "velocity"), (GROUP, "action"),
    ("next", GROUP, "observation"), ("next", GROUP, "velocity"),
    ("next", GROUP, "reward"), ("next", GROUP, "done"), ("next", GROUP, "terminated"),
    ("next", "done"), ("next", "terminated"),
]


def _as_tuple(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)


class OffPolicyAlgorithm(Algorithm):
    """An algorithm that learns from a replay buffer of (n-step) transitions."""

    config_fields = Algorithm.config_fields | {
        "batch_size", "buffer_size", "gamma", "init_random_frames", "max_grad_norm", "n_steps",
        "reward_scale", "target_update_interval", "updates_per_batch"}

    def __init__(self, env, cfg) -> None:
        super().__init__(env, cfg)
        self.multi_step = (MultiStep(gamma=cfg.gamma, n_steps=cfg.n_steps)
                           if cfg.n_steps > 1 else None)
        if self.multi_step is not None:
            self.multi_step.reward_keys = [(GROUP, "reward")]

    def critic_state_keys(self) -> list:
        """Root keys of the env state the critic reads at t and t+1, kept in the buffer
        (none: it reads observations)."""
        return []

    def make_buffer(self) -> TensorDictReplayBuffer:
        cfg = self.cfg
        return TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer_size, device=cfg.device),
            sampler=RandomSampler(), batch_size=cfg.batch_size,
        )

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """Collected `[B, T]` batch -> flat transitions `[B * T]` for the replay buffer.

        Forms n-step transitions (`n_steps > 1`), expands `done` / `terminated` to
        the agents' reward shape and scales the reward by `reward_scale`.
        """
        keep = list(_TRANSITION_KEYS)
        keep += [k for key in self.critic_state_keys()
                 for k in (key, ("next", *_as_tuple(key)))]
        if self.multi_step is not None:
            batch = self.multi_step(batch.exclude(("collector", "mask")))
            reward = batch.get(("next", GROUP, "reward"))
            k = batch.get(STEPS_KEY)  # [B, T], written by MultiStep
            batch.set((GROUP, STEPS_KEY), k.reshape(*k.shape, 1, 1).expand(reward.shape).clone())
            keep.append((GROUP, STEPS_KEY))
        nxt = batch.get("next")
        expand_done_to_agents(nxt)
        nxt.set((GROUP, "reward"), nxt.get((GROUP, "reward")) * self.cfg.reward_scale)
        return batch.select(*keep).reshape(-1)

    def ready(self, frames: int, buffer: TensorDictReplayBuffer) -> bool:
        """After the `init_random_frames` warm-up, once a minibatch fits in the buffer."""
        return frames >= self.cfg.init_random_frames and len(buffer) >= self.cfg.batch_size

    def update(self, buffer: TensorDictReplayBuffer, counters: dict[str, int]) -> dict[str, float]:
        """`updates_per_batch` gradient steps; returns the mean of each loss."""
        p, cfg = self.parts, self.cfg
        sums: dict[str, float] = {}
        for _ in range(cfg.updates_per_batch):
            losses = p.loss(buffer.sample())
            for opt_name, loss_key in p.loss_keys.items():
                loss = losses.get(loss_key)
                self._step(p.optimizers[opt_name], loss)
                sums[loss_key] = sums.get(loss_key, 0.0) + float(loss.detach())
            counters["updates"] += 1
            if counters["updates"] % cfg.target_update_interval == 0:
                p.target_updater.step()
        return {k: v / cfg.updates_per_batch for k, v in sums.items()}

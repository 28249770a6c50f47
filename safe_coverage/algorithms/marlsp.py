"""MARLSP (Ma et al., Algorithm 1): MADDPG acting through the CBF shield.

The networks, loss and exploration are MADDPG's; the difference is in the data. The
training env is wrapped in [`CBFShield`][safe_coverage.shield.CBFShield] (joint mode), so
every executed action - including the warm-up's random actions - is safe, and each
transition carries both the policy's nominal action `("agents", "action")` and the
executed safe action `("next", "agents", "action_safe")`. `TrainConfig.critic_actions`
chooses which tuple(s) the critic learns from (`both` is Algorithm 1), and
`TrainConfig.nominal_outcome` what the nominal tuple's reward and next observation are:
the executed step's (`"executed"`), or the nominal action's own, predicted by the env's
model from the same state (`"predicted"`, Algorithm 1's "pre-executed action", line 8:
the reward then carries the penalties of the step the shield prevented).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from ..envs import CoverageEnv
from .base import GROUP, SHIELD_CONFIG_FIELDS, expand_done_to_agents, register_algorithm
from .maddpg import MADDPG
from .off_policy import STEPS_KEY

__all__ = ["MARLSP", "SAFE_KEY"]

SAFE_KEY = ("next", GROUP, "action_safe")
"""The action the shield executed at t (written by the shield into the step's `next`)."""


@register_algorithm
class MARLSP(MADDPG):
    name = "marlsp"
    uses_shield = True
    config_fields = MADDPG.config_fields | SHIELD_CONFIG_FIELDS | {"critic_actions",
                                                                   "nominal_outcome"}

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """MADDPG's transitions with the critic's action(s) of `critic_actions`: the
        nominal, the safe, or both tuples (the batch then holds each transition twice).

        With `nominal_outcome="predicted"` the nominal tuple is the one-step transition
        `(o_t, a^c_t, r^c, o^c_{t+1})` of the nominal action's predicted step (its
        bootstrap exponent 1 when `n_steps > 1`); the safe tuple is the executed one."""
        safe = batch.get(SAFE_KEY) if SAFE_KEY in batch.keys(include_nested=True) else None
        predicted = None
        if self.cfg.nominal_outcome == "predicted" and self.cfg.critic_actions != "safe":
            predicted = self.predict_nominal(batch)  # from the state at t, before any shift
        out = super().process_batch(batch)  # safe is read above, before any n-step shift
        nominal = out if predicted is None else self._with_outcome(out, predicted)
        if safe is None or self.cfg.critic_actions == "nominal":
            return nominal
        safe = safe.reshape(out.shape[0], *safe.shape[2:])
        if self.cfg.critic_actions == "safe":
            out.set((GROUP, "action"), safe)
            return out
        safe_td = out.clone() if nominal is out else out
        safe_td.set((GROUP, "action"), safe)
        return torch.cat([nominal, safe_td], 0)

    def predict_nominal(self, batch: TensorDictBase) -> TensorDictBase:
        """The `"next"` of every collected step had the nominal action been executed:
        `CoverageEnv.predict_step` from the step's true state, `[*batch]`."""
        base = getattr(self.env, "base_env", self.env)
        if not isinstance(base, CoverageEnv):
            raise TypeError(
                "TrainConfig.nominal_outcome='predicted' needs a CoverageEnv to predict the "
                f"nominal step; the training env is {type(base).__name__} (use 'executed')"
            )
        state = CoverageEnv.state_from_tensordict(batch)
        return base.predict_step(state, batch.get((GROUP, "action")))

    def _with_outcome(self, out: TensorDictBase, predicted: TensorDictBase) -> TensorDictBase:
        """A copy of the flat transitions `out` whose next observation, reward and done
        flags are the predicted ones (scaled and expanded as `process_batch` does)."""
        pred = predicted.reshape(-1)
        nominal = out.clone()
        nxt = nominal.get("next")
        for key in (("agents", "observation"), ("agents", "velocity"), "done", "terminated"):
            nxt.set(key, pred.get(key).to(nxt.get(key).dtype))
        reward = pred.get((GROUP, "reward")) * self.cfg.reward_scale
        nxt.set((GROUP, "reward"), reward.to(nxt.get((GROUP, "reward")).dtype))
        expand_done_to_agents(nxt)
        for key in self.critic_state_keys():
            nxt.set(key, pred.get(key).to(nxt.get(key).dtype))
        if (GROUP, STEPS_KEY) in nominal.keys(include_nested=True):
            nominal.get((GROUP, STEPS_KEY)).fill_(1)
        return nominal

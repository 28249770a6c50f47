"""MARLSP (Ma et al., Algorithm 1): MADDPG acting through the CBF shield.

The networks, loss and exploration are MADDPG's; the difference is in the data. The
training env is wrapped in [`CBFShield`][safe_coverage.shield.CBFShield] (joint mode), so
every executed action - including the warm-up's random actions - is safe, and each
transition carries both the policy's nominal action `("agents", "action")` and the
executed safe action `("next", "agents", "action_safe")`. `TrainConfig.critic_actions`
chooses which tuple(s) the critic learns from (`both` is Algorithm 1).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from .base import GROUP, register_algorithm
from .maddpg import MADDPG

__all__ = ["MARLSP", "SAFE_KEY"]

SAFE_KEY = ("next", GROUP, "action_safe")
"""The action the shield executed at t (written by the shield into the step's `next`)."""


@register_algorithm
class MARLSP(MADDPG):
    name = "marlsp"
    uses_shield = True

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """MADDPG's transitions with the critic's action(s) of `critic_actions`: the
        nominal, the safe, or both tuples (the batch then holds each transition twice)."""
        safe = batch.get(SAFE_KEY) if SAFE_KEY in batch.keys(include_nested=True) else None
        out = super().process_batch(batch)  # safe is read above, before any n-step shift
        if safe is None or self.cfg.critic_actions == "nominal":
            return out
        safe = safe.reshape(out.shape[0], *safe.shape[2:])
        if self.cfg.critic_actions == "safe":
            out.set((GROUP, "action"), safe)
            return out
        safe_td = out.clone()
        safe_td.set((GROUP, "action"), safe)
        return torch.cat([out, safe_td], 0)

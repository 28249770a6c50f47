"""MARLSP (Ma et al., Algorithm 1): MADDPG acting through the CBF shield.

The networks, loss and exploration are MADDPG's; the difference is in the data. The
training env is wrapped in :class:`~safe_coverage.shield.CBFShield` (joint mode), so
every executed action - including the warm-up's random actions - is safe, and each
transition carries both the policy's nominal action ``("agents", "action")`` and the
executed safe action ``("next", "agents", "action_safe")``. ``TrainConfig.critic_actions``
chooses which tuple(s) the critic learns from (``both`` is Algorithm 1).
"""

from __future__ import annotations

from .maddpg import MADDPG

__all__ = ["MARLSP"]


class MARLSP(MADDPG):
    name = "marlsp"
    uses_shield = True

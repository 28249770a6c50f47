"""N `UAVController`s as one TorchRL policy: the closed loop of a deployment.

Each controller sees only `local_information` of the true state (the stand-in
for motion capture and the radio) and runs its own actor and decentralized shield; the
team writes the executed (already safe) accelerations, so the env runs *without* a
shield transform.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from .controller import UAVController
from .local import local_information

__all__ = ["DecentralizedTeam"]

G = "agents"


class DecentralizedTeam:
    """A TorchRL policy that runs one `UAVController` per UAV on local information.

    Writes, for every env of the batch (aligned with the step's action, at the root):
    `("agents", "action")` the executed safe acceleration `[B, N, 2]`,
    `("agents", "nominal_action")` the actors' accelerations, `("agents",
    "velocity_setpoint")`, `("agents", "shield_intervened")` /
    `("agents", "shield_correction")` `[B, N, 1]`, `("agents", "shield_fallback")`
    `[B, N, 1]`, `shield_fallback` `[B, 1]` (any agent) and `("agents",
    "local_observation")` (what each controller fed its actor).

    Args:
        controllers: one controller per agent, `controllers[i].agent == i`, sharing
            one config.

    Examples:
        >>> team = DecentralizedTeam([UAVController(ck, i) for i in range(4)])  # doctest: +SKIP
        >>> td = CoverageEnv(scenario="lab").rollout(80, team)  # doctest: +SKIP
        >>> td["agents", "shield_intervened"].shape  # doctest: +SKIP
        torch.Size([1, 80, 4, 1])
    """

    def __init__(self, controllers: Sequence[UAVController]) -> None:
        controllers = list(controllers)
        if not controllers:
            raise ValueError("DecentralizedTeam: needs one controller per agent, got none")
        cfg = controllers[0].config
        agents = [c.agent for c in controllers]
        if agents != list(range(cfg.n_agents)):
            raise ValueError(
                f"DecentralizedTeam: controllers must be for agents 0..{cfg.n_agents - 1} in order, "
                f"got agents {agents}"
            )
        if any(c.config != cfg for c in controllers):
            raise ValueError("DecentralizedTeam: every controller must use the same config")
        self.controllers = controllers
        self.config = cfg

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        cfg = self.config
        pos, vel = td.get((G, "position")), td.get((G, "velocity"))
        obst, poi, cov = td.get("obstacle_position"), td.get("poi_position"), td.get("poi_coverage")
        lead = pos.shape[:-2]
        B, N = int(torch.Size(lead).numel()), cfg.n_agents
        flat = [t.reshape(B, *t.shape[len(lead) :]) for t in (pos, vel, obst, poi, cov)]
        dt = pos.dtype
        act = torch.empty(B, N, 2, dtype=dt)
        nom = torch.empty(B, N, 2, dtype=dt)
        vset = torch.empty(B, N, 2, dtype=dt)
        iv = torch.empty(B, N, 1, dtype=torch.bool)
        fb = torch.empty(B, N, 1, dtype=torch.bool)
        obs = torch.empty(B, N, self.controllers[0].layout.dim, dtype=dt)
        for b in range(B):
            x, v, ob, p, c = (t[b] for t in flat)
            for ctrl in self.controllers:
                i = ctrl.agent
                out = ctrl.step(**local_information(cfg, i, x, v, ob, p, c).as_kwargs())
                act[b, i], nom[b, i], vset[b, i] = (
                    out.acceleration,
                    out.nominal,
                    out.velocity_setpoint,
                )
                iv[b, i, 0], fb[b, i, 0] = out.intervened, out.fallback
                obs[b, i] = out.observation
        corr = (act.to(torch.float64) - nom.to(torch.float64)).norm(dim=-1, keepdim=True).to(dt)
        shape = (*lead, N)
        td.set((G, "action"), act.reshape(*shape, 2).to(pos.device))
        td.set((G, "nominal_action"), nom.reshape(*shape, 2).to(pos.device))
        td.set((G, "velocity_setpoint"), vset.reshape(*shape, 2).to(pos.device))
        td.set((G, "shield_intervened"), iv.reshape(*shape, 1).to(pos.device))
        td.set((G, "shield_correction"), corr.reshape(*shape, 1).to(pos.device))
        td.set((G, "shield_fallback"), fb.reshape(*shape, 1).to(pos.device))
        td.set("shield_fallback", fb.any(-2).reshape(*lead, 1).to(pos.device))
        td.set((G, "local_observation"), obs.reshape(*shape, -1).to(pos.device))
        return td

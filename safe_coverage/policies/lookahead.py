"""A centralised lookahead planner over assignment rules (model-predictive rule selection).

Every ``replan_every`` steps the planner copies each env's true state into ``R`` copies
of a simulation env (`CoverageEnv.get_state` / `CoverageEnv.set_state`; the planner
sees only the tensordict, so it uses `CoverageEnv.state_from_tensordict`), runs each of
its ``R`` candidate rules (assignment controllers with different weights) ``horizon``
steps ahead - behind the same shield as the real env when ``shield_options`` is given
- and keeps, per env, the rule with the best score

$$
J_r = n^{cov}_r(t + H) + \\frac{H - k_r}{H}\\,[\\text{all covered at } k_r] - 10^{-3}\\, e_r(t + H),
$$

the number of covered PoIs at the horizon, a bonus for finishing early (``k_r``: the
step at which rule ``r`` covered every PoI) and the remaining coverage error
$e = \\sum_j \\max(0, C^* - \\Gamma_N(p_j))$ as a tie-break. Ties go to the first
candidate. Between re-plans the chosen rule runs as a reactive controller.

The planner is deterministic and uses global information; its cost is ``R`` simulated
envs per real env for ``horizon`` steps every ``replan_every`` steps.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from ..envs.config import CoverageConfig
from .assignment import AssignmentPolicy, GreedyAssignmentPolicy, HungarianAssignmentPolicy

__all__ = ["LookaheadPlanner", "default_candidates"]


def default_candidates(config: CoverageConfig) -> list[AssignmentPolicy]:
    """Nine rules: greedy matching with cohesion 0, 5, 10, 20 and the Hungarian assignment
    with cohesion 0, 5, 10, 20, 40."""
    return ([GreedyAssignmentPolicy(config, cohesion=w) for w in (0.0, 5.0, 10.0, 20.0)]
            + [HungarianAssignmentPolicy(config, cohesion=w) for w in (0.0, 5.0, 10.0, 20.0, 40.0)])


class LookaheadPlanner(TensorDictModuleBase):
    """Pick, per env, the assignment rule whose simulated future covers most.

    Args:
        config: the env's `CoverageConfig`.

    Keyword Args:
        candidates: the rules to choose from (default: `default_candidates`).
        horizon: simulated steps ahead ``H`` (``>= 1``).
        replan_every: real steps between re-plans (``>= 1``).
        shield_options: keyword arguments of `CBFShield.for_env` for the simulation env
            (``mode``, ``backend``, ``connectivity_edges``, ...); use the real env's shield
            so that the plans are the ones the shield will let through. ``None``: the
            simulation is unshielded.
        action_key: where the acceleration is written.

    Examples:
        >>> from safe_coverage.envs import CoverageEnv
        >>> env = CoverageEnv(num_envs=2, seed=0)
        >>> planner = LookaheadPlanner(env.config, horizon=4, replan_every=4)
        >>> planner(env.reset())["agents", "action"].shape
        torch.Size([2, 4, 2])
    """

    def __init__(
        self,
        config: CoverageConfig,
        *,
        candidates: Sequence[AssignmentPolicy] | None = None,
        horizon: int = 40,
        replan_every: int = 4,
        shield_options: dict[str, Any] | None = None,
        action_key: tuple[str, ...] = ("agents", "action"),
    ) -> None:
        super().__init__()
        if config.action_type != "continuous":
            raise ValueError("LookaheadPlanner needs CoverageConfig.action_type='continuous'")
        for name, v in (("horizon", horizon), ("replan_every", replan_every)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}={v!r}: must be a positive integer")
        self.candidates = list(candidates) if candidates is not None else default_candidates(config)
        if not self.candidates:
            raise ValueError("candidates: give at least one assignment rule")
        for c in self.candidates:
            if not isinstance(c, AssignmentPolicy):
                raise TypeError(f"candidates: {type(c).__name__} is not an AssignmentPolicy")
        if shield_options is not None and not isinstance(shield_options, dict):
            raise TypeError("shield_options must be a dict of CBFShield.for_env keywords or None")
        self.config = config
        self.horizon, self.replan_every = horizon, replan_every
        self.shield_options = None if shield_options is None else dict(shield_options)
        self.action_key = action_key
        self.in_keys = [("agents", "position"), ("agents", "velocity"), "poi_position",
                        "poi_coverage", "obstacle_position", "step_count"]
        self.out_keys = [action_key]
        self._sim = None
        self._choice: Tensor | None = None

    # ------------------------------------------------------------------ simulation
    def _sim_env(self, n: int, device: torch.device, dtype: torch.dtype):
        if self._sim is None or self._sim.batch_size[0] != n:
            from ..envs import CoverageEnv

            env = CoverageEnv(self.config.replace(max_steps=10**9), num_envs=n, device=device,
                              dtype=dtype, seed=0)
            if self.shield_options is not None:
                from torchrl.envs import TransformedEnv

                from ..shield import CBFShield

                opts = dict(self.shield_options)
                env = TransformedEnv(env, CBFShield.for_env(
                    env, mode=opts.pop("mode", "joint"), backend=opts.pop("backend", "torch"),
                    **opts))
            self._sim = env
        return self._sim

    def _actions(self, x: Tensor, v: Tensor, poi: Tensor, cov: Tensor) -> Tensor:
        """Every candidate's action ``[B, R, N, 2]``."""
        return torch.stack([c.action(x, v, poi, cov) for c in self.candidates], 1)

    def scores(self, tensordict: TensorDictBase) -> Tensor:
        """The score ``J_r`` ``[B, R]`` of every candidate from the state in ``tensordict``."""
        from ..envs import CoverageEnv

        state = CoverageEnv.state_from_tensordict(tensordict)
        B, R, H = state.batch_size[0], len(self.candidates), self.horizon
        x0 = state["position"]
        sim = self._sim_env(B * R, x0.device, x0.dtype)
        base = sim.base_env if hasattr(sim, "base_env") else sim
        td = base.set_state(**state.repeat_interleave(R, 0))
        target = self.config.coverage_target
        finished_at = torch.full((B, R), float(H), device=x0.device)
        for k in range(H):
            x = td.get(("agents", "position")).reshape(B, R, -1, 2)
            v = td.get(("agents", "velocity")).reshape(B, R, -1, 2)
            poi = td.get("poi_position").reshape(B, R, -1, 2)[:, 0]
            cov = td.get("poi_coverage").reshape(B, R, -1)
            u = torch.stack([c.action(x[:, r], v[:, r], poi, cov[:, r])
                             for r, c in enumerate(self.candidates)], 1)
            td.set(("agents", "action"), u.reshape(B * R, -1, 2))
            td = sim.step(td).get("next")
            done = (td.get("poi_coverage") >= target).all(-1).reshape(B, R)
            finished_at = torch.where(done & (finished_at == H), float(k + 1), finished_at)
        cov = td.get("poi_coverage").reshape(B, R, -1)
        n_cov = (cov >= target).sum(-1).to(x0.dtype)
        err = (target - cov).clamp_min(0).sum(-1)
        bonus = torch.where(finished_at < H, (H - finished_at) / H, 0.0).to(x0.dtype)
        return n_cov + bonus - 1e-3 * err

    # ------------------------------------------------------------------ policy
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = tensordict.get(("agents", "position"))
        B = x.shape[0]
        step = tensordict.get("step_count").reshape(B)
        replan = step % self.replan_every == 0
        if self._choice is None or self._choice.shape[0] != B:
            self._choice = torch.zeros(B, dtype=torch.long, device=x.device)
            replan = torch.ones_like(replan)
        if bool(replan.any()):
            with torch.no_grad():
                best = self.scores(tensordict).argmax(-1)
            self._choice = torch.where(replan, best, self._choice)
        u = self._actions(x, tensordict.get(("agents", "velocity")),
                          tensordict.get("poi_position"), tensordict.get("poi_coverage"))
        chosen = u[torch.arange(B, device=x.device), self._choice]
        tensordict.set(self.action_key, chosen)
        return tensordict

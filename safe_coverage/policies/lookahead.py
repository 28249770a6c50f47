"""A centralised lookahead planner over assignment rules (model-predictive rule selection).

Every `replan_every` steps from step `first_plan` on (one clock for the whole batch) the
planner copies each env's true state into `R` copies of a simulation env
(`CoverageEnv.get_state` / `CoverageEnv.set_state`; the planner sees only the tensordict,
so it uses `CoverageEnv.state_from_tensordict`), runs each of
its `R` candidate rules (assignment controllers with different weights) `horizon`
steps ahead - behind the same shield as the real env when `shield_options` is given
- and keeps, per env, the rule with the best score

$$
J_r = n^{cov}_r(t + H) + \\frac{H - k_r}{H}\\,[\\text{all covered at } k_r] - 10^{-3}\\, e_r(t + H),
$$

the number of covered PoIs at the horizon, a bonus for finishing early (`k_r`: the
step at which rule `r` covered every PoI) and the remaining coverage error
$e = \\sum_j \\max(0, C^* - \\Gamma_N(p_j))$ as a tie-break. Ties go to the first
candidate. Between re-plans the chosen rule runs as a reactive controller, and before the
first one the first candidate does. The candidates are hand-made rules or learned ones
(a checkpoint of the `cem` algorithm's learned cost; `make_candidates` in
`safe_coverage.policies.candidates`). With
`horizon="episode"` each env's horizon is what is left of its episode,
$H_b = T - \\text{step\\_count}_b$, so the score is the episode's own outcome.

The planner is deterministic and uses global information; its cost is `R` simulated
envs per real env for `horizon` steps at every re-plan.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from ..envs import CoverageEnv
from ..envs.config import CoverageConfig
from ..shield import CBFShield, shielded_env
from ..shield.spec import ShieldSpec
from .candidates import CandidateSpec, default_candidates, make_candidates

__all__ = ["EPISODE", "LookaheadPlanner"]

EPISODE = "episode"
"""`LookaheadPlanner(horizon=EPISODE)`: simulate every env to the end of its episode
(`max_steps - step_count` steps), so that the score is the episode's own outcome."""


def _simulation_spec(config: CoverageConfig, options: Any) -> ShieldSpec:
    """The simulation's `ShieldSpec` from `shield_options` (a spec or a mapping of its
    fields), its shield built once for `config`, so that a bad key or value is refused
    when the planner is built, not at its first re-plan."""
    if not isinstance(options, (ShieldSpec, Mapping)):
        raise TypeError("shield_options must be a ShieldSpec, a dict of its fields or None")
    spec = options if isinstance(options, ShieldSpec) else ShieldSpec.from_options(
        options, where="shield_options")
    try:
        CBFShield.from_spec(config, spec)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"shield_options={options}: {exc}") from None
    return spec


class LookaheadPlanner(TensorDictModuleBase):
    """Pick, per env, the assignment rule whose simulated future covers most.

    Args:
        config: the env's `CoverageConfig`.

    Keyword Args:
        candidates: the rules to choose from, a list of `AssignmentPolicy` objects or
            specs (`make_candidates`: `"default"`, a rule name with its options, a
            checkpoint of a learned rule); default: the nine of `default_candidates`.
        horizon: simulated steps ahead `H` (`>= 1`), or `"episode"`: each env to the end
            of its episode, `H_b = max_steps - step_count_b` (the score is then the
            episode's outcome under each rule; with `replan_every = max_steps` the
            planner picks one rule per episode at its start).
        replan_every: real steps between re-plans (`>= 1`).
        first_plan: the step of the first re-plan (`0 <= first_plan < max_steps`);
            before it every env runs the first candidate, so a planner that need not
            choose at the start (its first rule is the one to begin with) saves that
            plan's simulation. The re-plans are at steps `first_plan + k * replan_every`.
        shield_options: the simulation env's shield, a `ShieldSpec` or a dict of its
            fields (`mode`, `backend`, `connectivity_edges`, ...); use the real env's
            shield so that the plans are the ones the shield will let through. `None`:
            the simulation is unshielded.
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
        candidates: Sequence[CandidateSpec] | None = None,
        horizon: int = 40,
        replan_every: int = 4,
        first_plan: int = 0,
        shield_options: ShieldSpec | Mapping[str, Any] | None = None,
        action_key: tuple[str, ...] = ("agents", "action"),
    ) -> None:
        super().__init__()
        if config.action_type != "continuous":
            raise ValueError("LookaheadPlanner needs CoverageConfig.action_type='continuous'")
        for name, v in (("horizon", horizon), ("replan_every", replan_every)):
            if name == "horizon" and v == EPISODE:
                continue
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}={v!r}: must be a positive integer"
                                 + (f" or {EPISODE!r}" if name == "horizon" else ""))
        if (not isinstance(first_plan, int) or isinstance(first_plan, bool) or first_plan < 0
                or first_plan >= config.max_steps):
            raise ValueError(f"first_plan={first_plan!r}: must be an integer in [0, max_steps = "
                             f"{config.max_steps}) (from step max_steps on the planner never plans)")
        self.candidates = (default_candidates(config) if candidates is None
                           else make_candidates(candidates, config))
        self.shield_spec = (None if shield_options is None
                            else _simulation_spec(config, shield_options))
        """The simulation's shield (`None`: unshielded)."""
        self.config = config
        self.horizon, self.replan_every, self.first_plan = horizon, replan_every, first_plan
        self.shield_options = (shield_options if shield_options is None
                               or isinstance(shield_options, ShieldSpec) else dict(shield_options))
        self.action_key = action_key
        self.in_keys = [("agents", "position"), ("agents", "velocity"), "poi_position",
                        "poi_coverage", "obstacle_position", "step_count"]
        self.out_keys = [action_key]
        self._sims: dict = {}
        self._choice: Tensor | None = None
        self._clock = 0
        self._usual = torch.zeros((), dtype=torch.long)
        self.last_scores: Tensor | None = None
        """The scores `[B, R]` of the re-plan made by the last `command` call, `None`
        when that call held the rules chosen before (what a learner distils)."""

    # ------------------------------------------------------------------ simulation
    def _sim_env(self, n: int, device: torch.device, dtype: torch.dtype):
        """The simulation env of `n` envs (cached per size)."""
        key = (n, str(device), dtype)
        if key not in self._sims:
            env = CoverageEnv(self.config.replace(max_steps=2**62), num_envs=n, device=device,
                              dtype=dtype, seed=0)
            if self.shield_spec is not None:
                env = shielded_env(env, self.shield_spec)
            self._sims[key] = env
        return self._sims[key]

    def scores(self, tensordict: TensorDictBase) -> Tensor:
        """The score `J_r` `[B, R]` of every candidate from the state in `tensordict`."""
        state = CoverageEnv.state_from_tensordict(tensordict)
        B, R = state.batch_size[0], len(self.candidates)
        x0 = state["position"]
        # every env's horizon H_b: `horizon`, or the steps left in its episode
        if self.horizon == EPISODE:
            steps = tensordict.get("step_count").reshape(B).to(x0.device)
            h = (self.config.max_steps - steps).clamp_min(1)
        else:
            h = torch.full((B,), self.horizon, dtype=torch.long, device=x0.device)
        sim = self._sim_env(B * R, x0.device, x0.dtype)
        base = sim.base_env if hasattr(sim, "base_env") else sim
        td = base.set_state(**state.repeat_interleave(R, 0))
        target = self.config.coverage_target
        H = h.to(x0.dtype).view(B, 1).expand(B, R)
        finished_at = H.clone()
        cov = td.get("poi_coverage").reshape(B, R, -1)
        for k in range(int(h.max())):
            view = td.reshape(B, R)
            u = torch.stack([c.command(view[:, r])[1] for r, c in enumerate(self.candidates)], 1)
            td.set(("agents", "action"), u.reshape(B * R, *u.shape[2:]))
            td = sim.step(td).get("next")
            now = td.get("poi_coverage").reshape(B, R, -1)
            live = (k < h).view(B, 1)  # envs still inside their horizon
            done = (now >= target).all(-1) & live
            finished_at = torch.where(done & (finished_at == H), float(k + 1), finished_at)
            cov = torch.where(live.unsqueeze(-1), now, cov)  # the coverage at t + H_b
        n_cov = (cov >= target).sum(-1).to(x0.dtype)
        err = (target - cov).clamp_min(0).sum(-1)
        bonus = torch.where(finished_at < H, (H - finished_at) / H, 0.0)
        return n_cov + bonus - 1e-3 * err

    # ------------------------------------------------------------------ policy
    def command(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """The chosen rule's velocity command and acceleration, both `[B, N, 2]`.

        Re-plans every env at calls `first_plan + k * replan_every` (one clock for the
        batch, which restarts when every env is at step 0, i.e. after a full reset; before
        the first re-plan every env runs the first candidate). An env whose
        episode restarts between re-plans (a partial reset, as in a collector) runs the
        rule chosen most often at the last re-plan until the next one, so the simulation
        always runs the whole batch at once.
        """
        x = tensordict.get(("agents", "position"))
        B = x.shape[0]
        fresh = tensordict.get("step_count").reshape(B) == 0
        if self._choice is None or self._choice.shape[0] != B or bool(fresh.all()):
            self._choice = torch.zeros(B, dtype=torch.long, device=x.device)
            self._clock = 0
        self.last_scores = None
        if self._clock >= self.first_plan and (self._clock - self.first_plan) % self.replan_every == 0:
            with torch.no_grad():
                self.last_scores = self.scores(tensordict)
            self._choice = self.last_scores.argmax(-1)
            self._usual = torch.bincount(self._choice, minlength=len(self.candidates)).argmax()
        elif bool(fresh.any()):
            self._choice = torch.where(fresh, self._usual, self._choice)
        self._clock += 1
        v_cmd, u = zip(*(c.command(tensordict) for c in self.candidates))
        rows = torch.arange(B, device=x.device)
        return (torch.stack(v_cmd, 1)[rows, self._choice], torch.stack(u, 1)[rows, self._choice])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.action_key, self.command(tensordict)[1])
        return tensordict

r"""Learned assignment costs by the cross-entropy method, behind the shield (`algo: cem`).

The policy is the assignment controller with a weighted cost
(`safe_coverage.policies.cost_assignment.CostAssignmentPolicy`): UAV $i$ is charged,
for uncovered PoI $j$,

$$
c_{ij}(w) = \|x_i - p_j\| + \sum_{k} w_k\, f_k(i, j),
$$

with the features $f_k$ of `FEATURES`, and optional motion terms bend its direction of
flight with weights of their own (`MOTION_SCALE`); the assignment is solved exactly
(`cem_matching: hungarian`) or greedily. One weight vector
$w \in \mathbb{R}^K$ ($K$ = the chosen features and motion terms) is the whole policy.

The weights are trained by the cross-entropy method (Rubinstein, 1999; the "CEM" of
policy search, Szita and Lőrincz, 2006) on the task's own outcome behind the run's
shield. A generation is one collected batch: the `num_envs` envs are reset
(`reset_at_each_iter`), split into `cem_population` members of
$K_e$ = `num_envs / cem_population` consecutive envs, and member $m$'s envs act with
$w^{(m)} \sim \mathcal{N}(\mu, \operatorname{diag}\sigma^2)$ (member 0 with $\mu$
itself) for one whole episode (`frames_per_batch = num_envs * max_steps`). A member's
fitness is the mean over its episodes of

$$
F = \text{coverage rate} - \lambda\, \frac{\text{steps}}{T},
$$

($\lambda$ = `cem_steps_weight`: among equal coverage, finishing earlier is better).
The best `cem_elite_frac` of the members (the elites $E$) move the distribution,

$$
\mu \leftarrow \rho\,\mu + (1 - \rho)\,\overline{w}_E, \qquad
\sigma \leftarrow \max\!\big(\rho\,\sigma + (1 - \rho)\,\operatorname{std}(w_E),\ \sigma_{min}\big),
$$

($\rho$ = `cem_smoothing`, $\sigma_{min}$ = `cem_std_min`), and the next generation is
sampled. The deterministic policy (evaluation, checkpoints) acts with $\mu$.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, exploration_type

from ..evaluation.metrics import episode_metrics
from ..policies.assignment import MOTION_SCALE, MOTION_TERMS
from ..policies.cost_assignment import (
    FEATURES,
    GATES,
    LATE,
    LATE_SCALE,
    MATCHINGS,
    NEAR,
    PROGRESS,
    THRESHOLD,
    CostAssignmentPolicy,
    accepted_features,
    features_ok,
    is_feature,
)
from .base import SHIELD_CONFIG_FIELDS, Algorithm, AlgorithmParts, register_algorithm

# The controller's names (`safe_coverage.policies.cost_assignment`) are re-exported here.
__all__ = [
    "FEATURES",
    "GATES",
    "LATE",
    "LATE_SCALE",
    "MATCHINGS",
    "MOTION_SCALE",
    "MOTION_TERMS",
    "NEAR",
    "PROGRESS",
    "THRESHOLD",
    "CEM",
    "CEMObjective",
    "CEMPopulation",
    "CostAssignmentPolicy",
    "PairedLayouts",
    "features_ok",
    "is_feature",
]


class CEMPopulation(TensorDictModuleBase):
    """The collection policy of CEM: env `b` acts with member `b // (B / P)`'s weights.

    Holds the search distribution (`std`; the mean is the policy's `weights`) and the
    current generation `members [P, K]` (member 0 is the mean). Under
    `ExplorationType.DETERMINISTIC` the mean acts.

    Args:
        policy: the `CostAssignmentPolicy` whose `weights` are the mean.
        population: members per generation `P`.
        std_init: initial standard deviation of every weight.
    """

    def __init__(self, policy: CostAssignmentPolicy, population: int, std_init: float) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)
        K = policy.weights.numel()
        self.population = int(population)
        self.register_buffer("std", torch.full((K,), float(std_init), dtype=torch.float64))
        self.register_buffer("members", torch.zeros(self.population, K, dtype=torch.float64))
        self.register_buffer("generation", torch.zeros((), dtype=torch.int64))
        self.sample()

    def sample(self) -> None:
        """Draw a generation from $\\mathcal{N}(\\mu, \\sigma^2)$ (torch's global RNG,
        which checkpoints save); member 0 is the mean."""
        mu = self.policy.weights
        noise = torch.randn(self.population, mu.numel(), dtype=torch.float64)
        self.members.copy_(mu + self.std * noise)
        self.members[0] = mu

    def update(self, fitness: Tensor, elite_frac: float, smoothing: float, std_min: float
               ) -> dict[str, float]:
        """Move the distribution towards the elites of `fitness [P]`, sample anew."""
        n_elite = max(2, int(round(elite_frac * self.population)))
        elite = self.members[fitness.argsort(descending=True)[:n_elite]]
        mu = self.policy.weights
        mu.copy_(smoothing * mu + (1 - smoothing) * elite.mean(0))
        self.std.copy_((smoothing * self.std + (1 - smoothing) * elite.std(0)).clamp_min(std_min))
        self.generation += 1
        logs = {"fitness_mean": float(fitness.mean()), "fitness_best": float(fitness.max()),
                "fitness_of_mean": float(fitness[0]), "std_mean": float(self.std.mean())}
        logs.update({f"w_{name}": float(w) for name, w in zip(self.policy.features, mu)})
        self.sample()
        return logs

    def step(self, frames: int = 1) -> None:
        """Nothing anneals: the distribution moves in `update`."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() == ExplorationType.DETERMINISTIC:
            return self.policy(tensordict)
        B = tensordict.batch_size[0]
        per = B // self.population
        if per * self.population != B:
            raise ValueError(f"CEMPopulation: {B} envs do not split into {self.population} "
                             "members (TrainConfig.num_envs must be a multiple of cem_population)")
        return self.policy.act(tensordict, self.members.repeat_interleave(per, 0))


class PairedLayouts(Transform):
    """Common random numbers for a population: on a full reset of a `[B]` coverage env,
    env `b` takes the start, obstacles and PoIs of env `b mod (B / P)`, so every member's
    block of `B / P` envs plays the same layouts and members are ranked on equal terms.

    Partial resets (an env whose episode ended inside a batch) are left as drawn. Put it
    first in the env's transforms (before the shield), as `CEM` does for its training env.

    Args:
        population: the number of blocks `P` (it must divide the env's batch size).
    """

    def __init__(self, population: int) -> None:
        super().__init__()
        self.population = int(population)

    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        if tensordict is not None and "_reset" in tensordict.keys():
            if not bool(tensordict.get("_reset").all()):
                return tensordict_reset
        base = self.parent.base_env
        B = base.batch_size[0]
        if B % self.population:
            raise ValueError(f"PairedLayouts: {B} envs do not split into {self.population} blocks")
        state = base.get_state()
        tied = state[torch.arange(B, device=state.device) % (B // self.population)]
        tensordict_reset.update(base.set_state(**tied.to_dict()))
        return tensordict_reset


class CEMObjective(nn.Module):
    """The fitness of every env's first episode in a collected `[B, T]` batch:
    coverage rate minus `steps_weight * steps / T` (module docstring)."""

    def __init__(self, coverage_target: float, max_steps: int, steps_weight: float) -> None:
        super().__init__()
        self.coverage_target, self.max_steps = float(coverage_target), int(max_steps)
        self.steps_weight = float(steps_weight)

    def forward(self, batch: TensorDictBase) -> Tensor:
        m = episode_metrics(batch, self.coverage_target)
        return m["coverage_rate"] - self.steps_weight * m["steps"] / self.max_steps


@register_algorithm
class CEM(Algorithm):
    """Cross-entropy search of an assignment controller's cost weights behind the shield."""

    name = "cem"
    uses_shield = True
    config_fields = Algorithm.config_fields | SHIELD_CONFIG_FIELDS | {
        "cem_elite_frac", "cem_features", "cem_init", "cem_matching", "cem_population",
        "cem_smoothing", "cem_std_init", "cem_std_min", "cem_steps_weight"}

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
    def on_policy(cls) -> bool:
        return True

    @classmethod
    def collector_options(cls) -> dict:
        return {"reset_at_each_iter": True}

    @classmethod
    def validate_config(cls, cfg, fail) -> None:
        from ..envs.config import make_config

        feats = cfg.cem_features
        if not features_ok(feats):
            fail("cem_features", f"must be a list of {accepted_features()}")
        init = cfg.cem_init
        if any(k not in feats for k in init) or any(
                isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w)
                for w in init.values()):
            fail("cem_init", "must map names of cem_features to finite initial weights")
        if cfg.cem_matching not in MATCHINGS:
            fail("cem_matching", f"accepted values: {list(MATCHINGS)}")
        P = cfg.cem_population
        if isinstance(P, bool) or not isinstance(P, int) or P < 2 or cfg.num_envs % P:
            fail("cem_population", f"must be an integer >= 2 that divides num_envs = "
                                   f"{cfg.num_envs}")
        if not 0 < cfg.cem_elite_frac <= 1 or round(cfg.cem_elite_frac * P) < 2:
            fail("cem_elite_frac", f"must be in (0, 1] with at least 2 elites of "
                                   f"cem_population = {P}")
        if not 0 <= cfg.cem_smoothing < 1:
            fail("cem_smoothing", "must be in [0, 1)")
        if not cfg.cem_std_init > 0:
            fail("cem_std_init", "must be > 0")
        if not 0 <= cfg.cem_std_min <= cfg.cem_std_init:
            fail("cem_std_min", f"must be in [0, cem_std_init = {cfg.cem_std_init}]")
        if not cfg.cem_steps_weight >= 0:
            fail("cem_steps_weight", "must be >= 0")
        if cfg.collector != "sync":
            fail("collector", "cem scores whole episodes of every member: use 'sync'")
        T = make_config(cfg.scenario, **cfg.env_overrides).max_steps
        if cfg.frames_per_batch != cfg.num_envs * T:
            fail("frames_per_batch", f"cem collects one whole episode per env and generation: "
                                     f"must be num_envs * max_steps = {cfg.num_envs * T}")

    def __init__(self, env: EnvBase, cfg) -> None:
        super().__init__(env, cfg)
        if not isinstance(env, TransformedEnv):
            raise TypeError("CEM trains on the shielded (TransformedEnv) coverage env")
        env.insert_transform(0, PairedLayouts(cfg.cem_population))

    @classmethod
    def build(cls, env: EnvBase, cfg) -> AlgorithmParts:
        base = env.base_env if hasattr(env, "base_env") else env
        feats = list(cfg.cem_features)
        init = [float(cfg.cem_init.get(f, 0.0)) for f in feats]
        policy = CostAssignmentPolicy(base.config, features=feats, matching=cfg.cem_matching,
                                      weights=init)
        population = CEMPopulation(policy, cfg.cem_population, cfg.cem_std_init)
        objective = CEMObjective(base.config.coverage_target, base.config.max_steps,
                                 cfg.cem_steps_weight)
        return AlgorithmParts(policy=policy, exploration_policy=population,
                              exploration_module=population, loss=objective, optimizers={},
                              target_updater=None)

    def make_buffer(self) -> TensorDictReplayBuffer:
        """One generation's fitness per env (the buffer holds the last batch only)."""
        return TensorDictReplayBuffer(storage=LazyTensorStorage(self.cfg.num_envs),
                                      batch_size=self.cfg.num_envs)

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """`[num_envs]`: the fitness of every env's episode."""
        fitness = self.parts.loss(batch)
        return TensorDict({"fitness": fitness}, batch_size=fitness.shape)

    def store(self, buffer: TensorDictReplayBuffer, data: TensorDictBase) -> None:
        buffer.empty()
        buffer.extend(data)

    def update(self, buffer: TensorDictReplayBuffer, counters: dict[str, int]) -> dict[str, float]:
        cfg = self.cfg
        fitness = buffer[:].get("fitness").view(cfg.cem_population, -1).mean(1)
        counters["updates"] += 1
        return self.parts.exploration_module.update(
            fitness.to(torch.float64), cfg.cem_elite_frac, cfg.cem_smoothing, cfg.cem_std_min)

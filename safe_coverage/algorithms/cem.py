r"""Learned assignment costs by the cross-entropy method, behind the shield (`algo: cem`).

The policy is an assignment controller (`safe_coverage.policies.assignment`) whose
cost is learned: UAV $i$ is charged, for uncovered PoI $j$,

$$
c_{ij}(w) = \|x_i - p_j\| + \sum_{k} w_k\, f_k(i, j),
$$

with the features $f_k$ of `FEATURES` (all in metres, so the weights are unitless).
The assignment is solved exactly (`cem_matching: hungarian`) or greedily, and every UAV
flies to its PoI at up to $v_{max}$, as the hand-made rules do. Optional motion terms
(`safe_coverage.policies.assignment.MOTION_TERMS`, those of the hand-made rules) bend
the direction of flight with weights of their own: UAV $i$ with target $t_i$ flies along

$$
u_i \propto \hat e_i + s \sum_k w_k\, m_k(i), \qquad \hat e_i = \frac{t_i - x_i}{\|t_i - x_i\|},
$$

at the same speed $\min(v_{max}, \|t_i - x_i\| / \Delta t)$ ($s$ = `MOTION_SCALE`,
which gives the motion weights the cost weights' scale). The team's own motion is what
the shield's connectivity barrier brakes when the targets pull the UAVs apart; a term that
keeps the headings together keeps the team at speed. One weight vector
$w \in \mathbb{R}^K$ ($K$ = the chosen features and motion terms) is the whole policy:
it acts at a reactive controller's cost (one assignment per step, no simulation).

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

from ..envs.config import CoverageConfig
from ..envs.model import velocity_tracking_acceleration
from ..evaluation.metrics import episode_metrics
from ..policies.assignment import (
    MOTION_TERMS,
    AssignmentPolicy,
    greedy_assignment,
    hungarian_assignment,
    tour_term,
)
from .base import SHIELD_CONFIG_FIELDS, Algorithm, AlgorithmParts, register_algorithm

__all__ = [
    "FEATURES",
    "GATES",
    "LATE",
    "LATE_SCALE",
    "NEAR",
    "PROGRESS",
    "THRESHOLD",
    "CEM",
    "CEMObjective",
    "CEMPopulation",
    "CostAssignmentPolicy",
    "PairedLayouts",
]

_INF = float("inf")

FEATURES: dict[str, str] = {
    "cohesion": r"$\|p_j - \bar x\|$, the PoI's distance to the team centroid",
    "cohesion_sq": r"$\|p_j - \bar x\|^2 / R_c$",
    "need": r"$R_c\, (C^* - \Gamma_j)^+ / C^*$, the sensing the PoI still needs",
    "isolation": r"$\min(2R_c, \min_{k \ne j \text{ uncovered}} \|p_j - p_k\|)$",
    "spread": r"$\max_l \|x_l - p_j\|$, the farthest UAV from the PoI",
    "heading": r"$-\Delta t\, v_i \cdot (p_j - x_i) / \|p_j - x_i\|$ (against the UAV's motion)",
    "crowding": r"$\min(2R_c, \min_{l \ne i} \|x_l - p_j\|)$, the nearest other UAV",
    "distance_sq": r"$\|x_i - p_j\|^2 / R_c$",
    "tour": r"$L_j$, how far along the team's open tour from $\bar x$ the PoI lies "
            r"(`safe_coverage.policies.assignment.tour_lengths`)",
}
"""The cost features $f_k(i, j)$ by name, with their definitions."""

PROGRESS = "_progress"
r"""Suffix of a gated feature: `NAME_progress` is $\rho\, f_{NAME}(i, j)$, with $\rho$ the
fraction of the env's PoIs already covered, so that the weight of `NAME` can change in
the course of an episode ($w + \rho\, w'$ with both `NAME` and `NAME_progress`)."""

NEAR = "_near"
r"""Suffix of a switched feature: `NAME_near` is $\nu\, f_{NAME}(i, j)$, with $\nu = 1$ while
an uncovered PoI lies within $R_c$ of the team centroid and 0 while every uncovered PoI is
farther, so that the weight of `NAME` is $w + w'$ while the team is among PoIs and $w$
while it must travel to them (with both `NAME` and `NAME_near`)."""

LATE = "_late"
r"""Suffix of a switched feature: `NAME_late` is $\mathbb{1}[\rho \ge \theta]\, f_{NAME}(i, j)$,
with $\rho$ the env's covered fraction of PoIs and $\theta$ a threshold that is searched
with the weights (the weight `THRESHOLD`), so that the weight of `NAME` is $w$ until the
team has covered the fraction $\theta$ of the PoIs and $w + w'$ from then on (with both
`NAME` and `NAME_late`)."""

THRESHOLD = "late_threshold"
r"""The weight $w_\theta$ that sets the threshold of the `_late` features,
$\theta = \operatorname{clip}(w_\theta / s_\theta, 0, 1)$ with $s_\theta$ = `LATE_SCALE`:
chosen in `cem_features` exactly when a `_late` feature is."""

LATE_SCALE = 10.0
r"""$s_\theta$: $w_\theta$ counts tenths of the PoIs, so a search step of the cost weights'
size (1-2) moves the threshold by 0.1-0.2."""

GATES = (PROGRESS, NEAR, LATE)
"""The suffixes of the gated cost features."""


def _split_gate(name: str) -> tuple[str, str | None]:
    """`NAME_gate` -> (`NAME`, gate suffix); an ungated name -> (name, None)."""
    for gate in GATES:
        if name.endswith(gate):
            return name.removesuffix(gate), gate
    return name, None


def is_feature(name: str) -> bool:
    """Whether `name` is a weight's name: a cost feature of `FEATURES` (optionally with one
    of the suffixes `GATES`), a motion term of `MOTION_TERMS` or `THRESHOLD`."""
    return isinstance(name, str) and (_split_gate(name)[0] in FEATURES or name in MOTION_TERMS
                                      or name == THRESHOLD)


def _accepted() -> str:
    return (f"distinct names of {list(FEATURES)} (each optionally with the suffix "
            f"{' or '.join(map(repr, GATES))}) or of the motion terms {list(MOTION_TERMS)}, "
            f"with at least one cost feature, and {THRESHOLD!r} exactly when a "
            f"{LATE!r} feature is chosen")


def features_ok(features: tuple[str, ...] | list[str]) -> bool:
    """Whether `features` name a valid weight vector (`_accepted`)."""
    features = tuple(features)
    late = any(_split_gate(f)[1] == LATE for f in features if isinstance(f, str))
    return (all(map(is_feature, features)) and len(set(features)) == len(features)
            and any(f not in MOTION_TERMS and f != THRESHOLD for f in features)
            and late == (THRESHOLD in features))

MATCHINGS = {"hungarian": hungarian_assignment, "greedy": greedy_assignment}


class CostAssignmentPolicy(AssignmentPolicy):
    """An assignment controller with the learned cost $c_{ij}(w)$ (module docstring).

    Args:
        config: the env's `CoverageConfig`.

    Keyword Args:
        features: names of `FEATURES` (cost features, optionally gated), of
            `MOTION_TERMS` and `THRESHOLD` (with the `_late` features), in the order of
            `weights`; at least one cost feature.
        matching: `"hungarian"` or `"greedy"`.
        weights: initial weights, one per feature (default: zeros).
        action_key: where the acceleration is written.

    Examples:
        >>> from safe_coverage.envs import CoverageEnv
        >>> env = CoverageEnv(num_envs=4, seed=0)
        >>> pi = CostAssignmentPolicy(env.config, features=("cohesion",), weights=[10.0])
        >>> pi(env.reset())["agents", "action"].shape
        torch.Size([4, 4, 2])
    """

    def __init__(self, config: CoverageConfig, *, features: tuple[str, ...] | list[str],
                 matching: str = "hungarian", weights: list[float] | Tensor | None = None,
                 action_key: tuple[str, ...] = ("agents", "action")) -> None:
        super().__init__(config, cohesion=0.0, action_key=action_key)
        features = tuple(features)
        if not features_ok(features):
            raise ValueError(f"features={list(features)}: a list of {_accepted()}")
        cost = tuple(f for f in features if f not in MOTION_TERMS and f != THRESHOLD)
        if matching not in MATCHINGS:
            raise ValueError(f"matching={matching!r}: accepted values: {list(MATCHINGS)}")
        self.features, self.matching = features, matching
        w = torch.zeros(len(features), dtype=torch.float64) if weights is None else \
            torch.as_tensor(weights, dtype=torch.float64).clone()
        if w.shape != (len(features),) or not bool(torch.isfinite(w).all()):
            raise ValueError(f"weights: {len(features)} finite numbers (one per feature), "
                             f"got {w.tolist()}")
        self.register_buffer("weights", w)
        self.cost_features = cost
        self.motion_terms = tuple(f for f in features if f in MOTION_TERMS)
        index = {f: k for k, f in enumerate(features)}
        self._cost_index = [index[f] for f in cost]
        self._motion_index = [index[f] for f in self.motion_terms]
        self._threshold_index = [index[f] for f in features if f == THRESHOLD]

    def motion_weights(self) -> Tensor:
        return self.weights[self._motion_index]

    def cost(self, x: Tensor, poi: Tensor, coverage: Tensor, dist: Tensor | None = None) -> Tensor:
        """Refused: the learned cost also reads the UAVs' velocities (`learned_cost`), so the
        velocity-free `cost` / `targets` / `velocity_command` of the hand-made rules would
        silently run another rule; use `command(td)` or `command_with(td, weights)`."""
        raise TypeError(f"{type(self).__name__}.cost needs the UAVs' velocities: use "
                        "learned_cost(x, v, poi, coverage, dist) or command(tensordict)")

    def _split(self, weights: Tensor | None) -> tuple[Tensor, Tensor]:
        """The cost and motion parts of `weights` (`[K]` or per env `[B, K]`)."""
        w = self.weights if weights is None else weights
        return w[..., self._cost_index], w[..., self._motion_index]

    def threshold(self, weights: Tensor | None = None) -> Tensor | None:
        """$\theta$ of the `_late` features (`THRESHOLD`), `[]` or per env `[B]`; None
        without them."""
        if not self._threshold_index:
            return None
        w = self.weights if weights is None else weights
        return (w[..., self._threshold_index[0]] / LATE_SCALE).clamp(0.0, 1.0)

    def feature_tensor(self, x: Tensor, v: Tensor, poi: Tensor, coverage: Tensor,
                       dist: Tensor, threshold: Tensor | None = None) -> Tensor:
        """The cost features `[B, N, M, K_c]` (`cost_features`, finite everywhere); a gated
        `NAME_progress` is `NAME` times the env's covered fraction of PoIs, `NAME_near`
        `NAME` times whether an uncovered PoI lies within `R_c` of the team centroid,
        `NAME_late` `NAME` times whether that fraction is >= `threshold` (`[]` or `[B]`;
        default: `self.threshold()`)."""
        cfg = self.config
        B = dist.shape[0]
        split = [_split_gate(f) for f in self.cost_features]
        base = {name: self._feature(name, x, v, poi, coverage, dist)
                for name in dict.fromkeys(name for name, _ in split)}
        used = {gate for _, gate in split}
        gates = {None: 1.0}
        if used & {PROGRESS, LATE}:
            covered = (coverage >= cfg.coverage_target).to(dist.dtype).mean(-1)  # [B]
        if PROGRESS in used:
            gates[PROGRESS] = covered.view(B, 1, 1)
        if LATE in used:
            theta = self.threshold() if threshold is None else threshold
            late = covered >= theta.to(dist.dtype).expand(B)
            gates[LATE] = late.to(dist.dtype).view(B, 1, 1)
        if NEAR in used:
            coh = torch.cdist(x.mean(-2, keepdim=True), poi)  # [B, 1, M]
            near = (coh <= cfg.comm_radius) & (coverage < cfg.coverage_target).unsqueeze(1)
            gates[NEAR] = near.any(-1).to(dist.dtype).view(B, 1, 1)
        return torch.stack([gates[gate] * base[name] for name, gate in split], -1)

    def _feature(self, name: str, x: Tensor, v: Tensor, poi: Tensor, coverage: Tensor,
                 dist: Tensor) -> Tensor:
        """The ungated feature `name` of `FEATURES`, `[B, N, M]`."""
        cfg = self.config
        B, N, M = dist.shape
        rc = cfg.comm_radius
        if name in ("cohesion", "cohesion_sq"):
            coh = torch.cdist(x.mean(-2, keepdim=True), poi).expand(B, N, M)
            f = coh if name == "cohesion" else coh.square() / rc
        elif name == "need":
            need = (cfg.coverage_target - coverage).clamp(0, cfg.coverage_target)
            f = (rc * need / cfg.coverage_target).unsqueeze(1).expand(B, N, M)
        elif name == "isolation":
            pp = torch.cdist(poi, poi)
            other = (coverage < cfg.coverage_target).unsqueeze(1) & \
                ~torch.eye(M, dtype=torch.bool, device=poi.device)
            pp = torch.where(other, pp, torch.full_like(pp, 2 * rc))
            f = pp.amin(-1).clamp(max=2 * rc).unsqueeze(1).expand(B, N, M)
        elif name == "spread":
            f = dist.amax(1, keepdim=True).expand(B, N, M)
        elif name == "heading":
            delta = poi.unsqueeze(1) - x.unsqueeze(2)  # [B,N,M,2]
            f = -cfg.dt * (delta * v.unsqueeze(2)).sum(-1) / dist.clamp_min(1e-6)
        elif name == "crowding":
            others = dist.unsqueeze(1).expand(B, N, N, M)
            self_ = torch.eye(N, dtype=torch.bool, device=x.device).view(1, N, N, 1)
            f = torch.where(self_, torch.full_like(others, 2 * rc), others).amin(2)
            f = f.clamp(max=2 * rc)
        elif name == "tour":
            f = tour_term(x, poi, coverage < cfg.coverage_target).expand(B, N, M)
        else:  # distance_sq
            f = dist.square() / rc
        return f

    def learned_cost(self, x: Tensor, v: Tensor, poi: Tensor, coverage: Tensor, dist: Tensor,
                     weights: Tensor | None = None) -> Tensor:
        """$c_{ij}(w)$ `[B, N, M]`, `inf` for covered PoIs; `weights` `[K]` or per env
        `[B, K]` (default: `self.weights`; only the cost features' entries count)."""
        w = self._split(weights)[0].to(dist.dtype)
        w = w.view(-1, 1, 1, w.shape[-1]) if w.dim() == 2 else w
        f = self.feature_tensor(x, v, poi, coverage, dist, self.threshold(weights))
        c = dist + (f * w).sum(-1)
        uncovered = (coverage < self.config.coverage_target).unsqueeze(1)
        return torch.where(uncovered, c, torch.full_like(c, _INF))

    def assign(self, cost: Tensor) -> Tensor:
        return MATCHINGS[self.matching](cost)

    def command_with(self, tensordict: TensorDictBase, weights: Tensor | None = None
                     ) -> tuple[Tensor, Tensor]:
        """The velocity command and its tracking acceleration `[B, N, 2]` of the
        assignment under `weights` (`learned_cost`; default: `self.weights`)."""
        cfg = self.config
        x = tensordict.get(("agents", "position"))
        v = tensordict.get(("agents", "velocity"))
        poi, cov = tensordict.get("poi_position"), tensordict.get("poi_coverage")
        dist = torch.cdist(x, poi)
        cost = self.learned_cost(x, v, poi, cov, dist, weights)
        v_cmd = self.steer(x, *self.targets_from(self.assign(cost), cost, dist, poi),
                           self._split(weights)[1], self.motion_terms)
        u = velocity_tracking_acceleration(v_cmd, v, cfg.dt, cfg.v_max, cfg.u_max)
        return v_cmd.to(x.dtype), u.to(x.dtype)

    def command(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        return self.command_with(tensordict)

    def act(self, tensordict: TensorDictBase, weights: Tensor | None = None) -> TensorDictBase:
        """Write the acceleration of the assignment under `weights`."""
        tensordict.set(self.action_key, self.command_with(tensordict, weights)[1])
        return tensordict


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
            fail("cem_features", f"must be a list of {_accepted()}")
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

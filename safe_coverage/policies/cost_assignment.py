r"""An assignment controller with a weighted cost (the policy of `algo: cem`).

An assignment controller (`safe_coverage.policies.assignment`) whose cost carries
weights: UAV $i$ is charged, for uncovered PoI $j$,

$$
c_{ij}(w) = \|x_i - p_j\| + \sum_{k} w_k\, f_k(i, j),
$$

with the features $f_k$ of `FEATURES` (all in metres, so the weights are unitless).
The assignment is solved exactly (`matching="hungarian"`) or greedily, and every UAV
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
The weights are searched by `safe_coverage.algorithms.cem.CEM`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor

from ..envs.config import CoverageConfig
from ..envs.model import velocity_tracking_acceleration
from .assignment import (
    MOTION_TERMS,
    AssignmentPolicy,
    greedy_assignment,
    hungarian_assignment,
    tour_term,
)

__all__ = [
    "FEATURES",
    "GATES",
    "LATE",
    "LATE_SCALE",
    "MATCHINGS",
    "NEAR",
    "PROGRESS",
    "THRESHOLD",
    "CostAssignmentPolicy",
    "accepted_features",
    "features_ok",
    "is_feature",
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


def accepted_features() -> str:
    """What `features` may name, in words (for error messages)."""
    return (f"distinct names of {list(FEATURES)} (each optionally with the suffix "
            f"{' or '.join(map(repr, GATES))}) or of the motion terms {list(MOTION_TERMS)}, "
            f"with at least one cost feature, and {THRESHOLD!r} exactly when a "
            f"{LATE!r} feature is chosen")


def features_ok(features: tuple[str, ...] | list[str]) -> bool:
    """Whether `features` name a valid weight vector (`accepted_features`)."""
    features = tuple(features)
    late = any(_split_gate(f)[1] == LATE for f in features if isinstance(f, str))
    return (all(map(is_feature, features)) and len(set(features)) == len(features)
            and any(f not in MOTION_TERMS and f != THRESHOLD for f in features)
            and late == (THRESHOLD in features))


MATCHINGS = {"hungarian": hungarian_assignment, "greedy": greedy_assignment}
"""The assignment solvers of `CostAssignmentPolicy(matching=...)` by name."""


class CostAssignmentPolicy(AssignmentPolicy):
    """An assignment controller with the learned cost $c_{ij}(w)$ (`safe_coverage.policies.cost_assignment`).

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
            raise ValueError(f"features={list(features)}: a list of {accepted_features()}")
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

r"""A learned rule selector distilled from the lookahead planner (DAgger over options).

The lookahead planner (`safe_coverage.policies.LookaheadPlanner`) covers best of the
hand-made controllers because it picks, per env, which of its `R` assignment rules to
follow by simulating each one `H` steps ahead behind the shield; that simulation costs
`R` envs per env for `H` steps. The rule selector learns the planner's judgement
instead: a network $Q_\theta(o) \in \mathbb{R}^R$ of the team's joint observation
$o = (o_1, \dots, o_N)$ scores the rules and the team follows
$r^\star = \arg\max_r Q_\theta(o)_r$ for this step (with `selector_margin` $\delta > 0$: the
rule with the best mean label in training unless $r^\star$ is predicted to gain more than
$\delta$ PoIs over it). Per step it costs one network
call and the chosen rule's assignment: a reactive controller, centralised like the
planner (it reads the true positions, the PoIs and their coverage to run the rule).

Training is DAgger with the planner as the expert (`TrainConfig.expert` must be
`"lookahead"`, its options in `expert_options`). At every step of every env the
planner's action is executed with probability $\beta$ (`expert_mix_init` annealed
linearly to `expert_mix_end` over `exploration_frames`), the selector's otherwise.
Every `replan_every` steps the planner scores every rule from the visited state,
$J_r(s)$ (see `LookaheadPlanner`); these states and scores are the data set (the
replay buffer), and the selector regresses the scores centred over the rules,

$$
\mathcal{L}(\theta) = \frac{1}{R\,|\mathcal{B}|}\sum_{(o, J)\in\mathcal{B}}\sum_{r=1}^{R}
\Big( Q_\theta(o)_r - \big(J_r - \tfrac{1}{R}\textstyle\sum_{r'} J_{r'}\big)\Big)^2 ,
$$

`updates_per_batch` minibatches of `batch_size` per collected batch; centring
removes what no rule choice changes (how many PoIs are left), so the network spends
its capacity on the differences between rules. `loss_agreement` logs how often the
selector's choice is one of the planner's best rules on the sampled states.

The scores come from the joint observation alone (`selector_features: observation`)
or from it and a description of what every rule would do now, scored by one head
shared by the rules (`selector_features: rules`; see `RuleSelector`). The rules are
the planner's (`default_candidates`), so a checkpoint needs only the network's weights. The training and evaluation envs are shielded.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import MLP

from ..envs.config import CoverageConfig
from ..envs.model import velocity_tracking_acceleration
from .base import GROUP, AlgorithmParts, register_algorithm
from .dagger import DAgger, ExpertMixture, validate_expert_mix

__all__ = ["RuleSelector", "RuleSelectorLoss", "RuleSelectorMixture", "SelectorDAgger"]

OBS = (GROUP, "observation")
VCMD = (GROUP, "velocity_command")
CHOICE = "rule_choice"
EXPERT_SCORES = "expert_rule_scores"
RULE_FEATURES = "rule_features"
LABELLED = "expert_labelled"


SELECTOR_FEATURES = ("observation", "rules")
"""`TrainConfig.selector_features`: what the scores are computed from."""


class RuleSelector(TensorDictModuleBase):
    r"""Score the assignment rules from the team's state and follow the best.

    `features="observation"`: $Q_\theta(o) = \mathrm{MLP}(o_1, \dots, o_N) \in
    \mathbb{R}^R$. `features="rules"`: every rule is scored by one shared head from a
    context vector of the joint observation and what the rule would do now,
    $Q_\theta(o)_r = g_\theta(c_\theta(o), \phi_r, e_r)$, where $e_r$ is the rule's
    one-hot code and $\phi_r$ describes its current assignment: every UAV's offset
    $(T_{r,i} - x_i)/R_c$ and distance to its target, the pairwise distances between
    the targets $\|T_{r,i} - T_{r,k}\|/R_c$ (how far the assignment pulls the team
    apart), the shift of the team's centroid $\|\bar T_r - \bar x\|/R_c$, and which
    UAVs have a target.

    The team follows $r^\star = \arg\max_r Q_\theta(o)_r$, or with a switch margin
    $\delta > 0$ the default rule $r_0$ (the best mean centred label seen in training,
    `rule_prior`) unless $Q_{r^\star} - Q_{r_0} > \delta$: a selector that leaves the best
    single rule only where it expects to gain more than $\delta$ PoIs.

    Reads `("agents", "observation")` `[B, N, D]` and the true-state keys the rules
    read; writes `("agents", "action")` (the chosen rule's acceleration),
    `("agents", "velocity_command")`, `rule_choice` `[B]` and, for `"rules"`,
    `rule_features` `[B, R, F]`.

    Args:
        config: the env's `CoverageConfig`.
        candidates: the assignment rules (`safe_coverage.policies.AssignmentPolicy`).
        n_agents, obs_dim: the observation's `N` and `D`.

    Keyword Args:
        features: `"observation"` or `"rules"` (see above).
        hidden, depth: the networks' width and number of hidden layers.
        switch_margin: $\delta$ in PoIs (`>= 0`; 0: always the best-scored rule).
        device: where the networks live.
    """

    def __init__(self, config: CoverageConfig, candidates: Sequence[nn.Module], n_agents: int,
                 obs_dim: int, *, features: str = "observation", hidden: int = 256,
                 depth: int = 2, switch_margin: float = 0.0,
                 device: torch.device | str = "cpu") -> None:
        super().__init__()
        switch_margin = float(switch_margin)
        if not (0.0 <= switch_margin < float("inf")):
            raise ValueError(f"switch_margin={switch_margin!r}: must be a finite number >= 0")
        if not candidates:
            raise ValueError("candidates: give at least one assignment rule")
        if features not in SELECTOR_FEATURES:
            raise ValueError(f"features={features!r}: accepted values: {list(SELECTOR_FEATURES)}")
        self.config = config
        self.candidates = list(candidates)
        self.features = features
        self.switch_margin = switch_margin
        self.n_agents, self.obs_dim = int(n_agents), int(obs_dim)
        R, N = len(self.candidates), self.n_agents
        if features == "observation":
            self.net = MLP(in_features=N * self.obs_dim, out_features=R, depth=depth,
                           num_cells=hidden, activation_class=nn.ReLU, device=device)
        else:
            self.n_rule_features = 4 * N + N * (N - 1) // 2 + 1
            self.context = MLP(in_features=N * self.obs_dim, out_features=hidden, depth=1,
                               num_cells=hidden, activation_class=nn.ReLU,
                               activate_last_layer=True, device=device)
            self.head = MLP(in_features=hidden + self.n_rule_features + R, out_features=1,
                            depth=depth, num_cells=hidden, activation_class=nn.ReLU,
                            device=device)
            self.register_buffer("codes", torch.eye(R, device=device))
        self.register_buffer("rule_prior", torch.zeros(R, dtype=torch.float64, device=device))
        self.register_buffer("prior_count", torch.zeros((), dtype=torch.float64, device=device))
        rule_keys = [k for c in self.candidates for k in c.in_keys]
        self.in_keys = list(dict.fromkeys([OBS, *rule_keys]))
        self.out_keys = [(GROUP, "action"), VCMD, CHOICE] + ([RULE_FEATURES] if features == "rules" else [])

    def rule_features(self, x: Tensor, targets: Tensor, has: Tensor) -> Tensor:
        """`phi_r` `[B, R, F]` from the positions `[B, N, 2]` and every rule's targets
        `[B, R, N, 2]` and target flags `[B, R, N]`."""
        L = self.config.comm_radius
        rel = (targets - x.unsqueeze(1)) / L
        iu = torch.triu_indices(self.n_agents, self.n_agents, 1, device=x.device)
        pair = (targets[:, :, iu[0]] - targets[:, :, iu[1]]).norm(dim=-1) / L
        shift = (targets.mean(-2) - x.mean(-2).unsqueeze(1)).norm(dim=-1, keepdim=True) / L
        return torch.cat([rel.flatten(-2), rel.norm(dim=-1), pair, shift, has.to(x.dtype)], -1)

    def rule_scores(self, tensordict: TensorDictBase) -> Tensor:
        """`Q_theta` `[..., R]` from `("agents", "observation")` `[..., N, D]` (and
        `rule_features` `[..., R, F]` for `"rules"`)."""
        obs = tensordict.get(OBS).flatten(-2)
        if self.features == "observation":
            return self.net(obs)
        phi = tensordict.get(RULE_FEATURES).to(obs.dtype)
        ctx = self.context(obs).unsqueeze(-2).expand(*phi.shape[:-1], -1)
        codes = self.codes.to(obs.dtype).expand(*phi.shape[:-1], -1)
        return self.head(torch.cat([ctx, phi, codes], -1)).squeeze(-1)

    def default_rule(self) -> int:
        """The rule with the best mean centred label so far (`rule_prior`)."""
        return int(self.rule_prior.argmax())

    def update_prior(self, scores: Tensor) -> None:
        """Fold labels `[n, R]` (centred over the rules here) into the running mean
        `rule_prior`."""
        if scores.numel() == 0:
            return
        jc = scores.to(torch.float64)
        jc = (jc - jc.mean(-1, keepdim=True)).reshape(-1, jc.shape[-1])
        n = self.prior_count + jc.shape[0]
        self.rule_prior.mul_(self.prior_count / n).add_(jc.sum(0) / n)
        self.prior_count.copy_(n)

    def choose(self, q: Tensor) -> Tensor:
        """The rule per env `[B]` from the scores `[B, R]`: the best-scored one, or with
        `switch_margin > 0` the default rule unless the best beats it by more than the
        margin (labelled data seen: `prior_count > 0`)."""
        best = q.argmax(-1)
        if self.switch_margin == 0.0 or float(self.prior_count) == 0.0:
            return best
        d = self.default_rule()
        gain = q.gather(-1, best.unsqueeze(-1)).squeeze(-1) - q[..., d]
        return torch.where(gain > self.switch_margin, best, torch.full_like(best, d))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(OBS)
        if obs.dim() != 3:
            raise ValueError(f"RuleSelector needs one batch dimension, got observation {tuple(obs.shape)}")
        x = tensordict.get((GROUP, "position"))
        poi, cov = tensordict.get("poi_position"), tensordict.get("poi_coverage")
        if self.features == "rules":
            targets, has = zip(*(c.targets(x, poi, cov) for c in self.candidates))
            targets, has = torch.stack(targets, 1), torch.stack(has, 1)
            tensordict.set(RULE_FEATURES, self.rule_features(x, targets, has))
        choice = self.choose(self.rule_scores(tensordict))
        if self.features == "rules":
            rows = torch.arange(x.shape[0], device=x.device)
            v_cmd = self.candidates[0].velocity_towards(x, targets[rows, choice], has[rows, choice])
        else:
            v_cmd = torch.zeros_like(x)
            for r, rule in enumerate(self.candidates):  # the chosen rule only, per env
                idx = (choice == r).nonzero().squeeze(-1)
                if idx.numel():
                    v_cmd[idx] = rule.velocity_command(x[idx], poi[idx], cov[idx]).to(x.dtype)
        cfg = self.config
        u = velocity_tracking_acceleration(v_cmd, tensordict.get((GROUP, "velocity")), cfg.dt,
                                           cfg.v_max, cfg.u_max).to(x.dtype)
        tensordict.set((GROUP, "action"), u)
        tensordict.set(VCMD, v_cmd.to(x.dtype))
        tensordict.set(CHOICE, choice)
        return tensordict


class RuleSelectorMixture(ExpertMixture):
    """The collection policy: planner or selector per env and step, planner scores as labels.

    Writes `("agents", "action")`, `expert_rule_scores` `[B, R]` and
    `expert_labelled` `[B]` (true at the planner's re-plan steps). `beta` anneals as
    DAgger's (`ExpertMixture`). Under `ExplorationType.DETERMINISTIC` the selector
    alone acts.
    """

    def __init__(self, learner: RuleSelector, expert: nn.Module, beta_init: float,
                 beta_end: float, annealing_num_steps: int) -> None:
        super().__init__(learner, expert, beta_init, beta_end, annealing_num_steps)
        self.out_keys = [(GROUP, "action"), EXPERT_SCORES, LABELLED]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.learner(tensordict)
        if exploration_type() == ExplorationType.DETERMINISTIC:
            return tensordict
        _, u = self.expert.command(tensordict)
        learner_u = tensordict.get((GROUP, "action"))
        B, R = learner_u.shape[0], len(self.learner.candidates)
        scores = self.expert.last_scores
        labelled = torch.full((B,), scores is not None, dtype=torch.bool, device=learner_u.device)
        if scores is None:
            scores = torch.zeros(B, R, dtype=learner_u.dtype, device=learner_u.device)
        tensordict.set(EXPERT_SCORES, scores.to(learner_u.dtype))
        tensordict.set(LABELLED, labelled)
        return self.mix(tensordict, u)


class RuleSelectorLoss(nn.Module):
    """The squared error of the selector's scores against the planner's scores centred over
    the rules (`loss_selector`), and the agreement of the choices (`loss_agreement`,
    not differentiated)."""

    def __init__(self, learner: RuleSelector) -> None:
        super().__init__()
        self.learner = learner

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        q = self.learner.rule_scores(tensordict)
        j = tensordict.get(EXPERT_SCORES).to(q.dtype)
        j = j - j.mean(-1, keepdim=True)
        loss = (q - j).square().mean()
        pick = q.detach().argmax(-1, keepdim=True)
        agree = (j.gather(-1, pick) >= j.max(-1, keepdim=True).values - 1e-6).float().mean()
        return TensorDict({"loss_selector": loss, "loss_agreement": agree}, batch_size=[])


@register_algorithm
class SelectorDAgger(DAgger):
    """DAgger of the lookahead planner's rule choice into a `RuleSelector` (module docstring).

    DAgger's capability flags, buffer and readiness; its own modules, samples and loss."""

    name = "selector"
    config_fields = (DAgger.config_fields - {"actor_encoder", "actor_output", "share_params"}
                     | {"selector_features", "selector_margin"})  # its own network

    @classmethod
    def validate_config(cls, cfg, fail) -> None:
        if cfg.expert != "lookahead":
            fail("expert", "the rule selector distils the lookahead planner's scores: use 'lookahead'")
        if not isinstance(cfg.expert_options, dict):
            fail("expert_options", "must be a mapping of the lookahead planner's options")
        elif "candidates" in cfg.expert_options:
            fail("expert_options", "'candidates' is not configurable: the selector uses the planner's default rules")
        validate_expert_mix(cfg, fail)
        m = cfg.selector_margin
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not 0 <= m < float("inf"):
            fail("selector_margin", "must be a finite number of PoIs >= 0")

    @classmethod
    def build(cls, env: EnvBase, cfg) -> AlgorithmParts:
        from ..policies import make_controller
        from ..policies.candidates import default_candidates

        base = env.base_env if hasattr(env, "base_env") else env
        obs_spec = env.full_observation_spec_unbatched[OBS]
        learner = RuleSelector(base.config, default_candidates(base.config),
                               n_agents=obs_spec.shape[-2], obs_dim=obs_spec.shape[-1],
                               features=cfg.selector_features, hidden=cfg.hidden,
                               switch_margin=cfg.selector_margin, depth=cfg.depth, device=cfg.device)
        shield = cfg.shield_spec()  # the planner simulates behind the run's shield
        expert = make_controller("lookahead", base.config, shield_options=shield,
                                 **cfg.expert_options)
        mixture = RuleSelectorMixture(learner, expert, cfg.expert_mix_init, cfg.expert_mix_end,
                                      cfg.exploration_frames)
        opt = torch.optim.Adam(learner.parameters(), lr=cfg.lr_actor)
        return AlgorithmParts(
            policy=learner, exploration_policy=mixture, exploration_module=mixture,
            loss=RuleSelectorLoss(learner), optimizers={"actor": opt}, target_updater=None,
            loss_keys={"actor": "loss_selector"},
        )

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """The labelled states (the planner's re-plan steps) with their scores, flat."""
        keys = [OBS, EXPERT_SCORES, LABELLED] + ([RULE_FEATURES] if RULE_FEATURES in batch.keys() else [])
        flat = batch.select(*keys).reshape(-1)
        return flat[flat.get(LABELLED)].exclude(LABELLED)

    def store(self, buffer: TensorDictReplayBuffer, data: TensorDictBase) -> None:
        """Add the labelled states to `buffer` and their scores to the selector's
        `rule_prior`."""
        if data.numel():
            buffer.extend(data)
            self.parts.policy.update_prior(data.get(EXPERT_SCORES))

    def update(self, buffer: TensorDictReplayBuffer, counters: dict[str, int]) -> dict[str, float]:
        total, agree = 0.0, 0.0
        for _ in range(self.cfg.updates_per_batch):
            out = self.parts.loss(buffer.sample())
            self._step(self.parts.optimizers["actor"], out.get("loss_selector"))
            total += float(out.get("loss_selector").detach())
            agree += float(out.get("loss_agreement"))
            counters["updates"] += 1
        n = self.cfg.updates_per_batch
        return {"loss_selector": total / n, "loss_agreement": agree / n}

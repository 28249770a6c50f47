"""Training configuration: one dataclass, YAML presets, strict overrides.

A field that the run does not read is not accepted silently: `load_config` refuses
a field set in the overrides (`--set`) or in a user's YAML file that neither the trainer
(`RUN_FIELDS`) nor the chosen algorithm (`Algorithm.config_fields`) reads, and a shipped
preset made for another algorithm unless the preset is shared with it
(`SHARED_PRESETS`), where the preset's fields that the algorithm does not read are
named in one warning."""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import yaml

from ..algorithms import ALGORITHMS, algorithm_names, get_algorithm
from ..algorithms.encoders import validate_actor_encoder
from ..envs.config import CoverageConfig
from ..overrides import OverrideError, coerce, coerce_fields, field_types, split_item
from ..shield.spec import ShieldSpec
from .distributed import COLLECTORS

__all__ = ["RUN_FIELDS", "SHARED_PRESETS", "TrainConfig", "TrainConfigError", "fields_read",
           "load_config", "preset_algo", "preset_names", "presets_for"]


#: The `ShieldSpec` fields that are `TrainConfig` fields of their own (`shield_mode`,
#: `shield_backend`, `intervention_penalty`), so `shield_options` may not set them.
SHIELD_FIELDS = ("mode", "backend", "intervention_penalty")


#: The `TrainConfig` fields the trainer reads for every run, whatever the algorithm: the
#: run's identity and env, the collector, the budgets, evaluation, checkpoints and logging.
#: An algorithm's own fields are its class's `config_fields` (with the shield's,
#: `SHIELD_CONFIG_FIELDS`, for a run that acts through the shield).
RUN_FIELDS = frozenset({
    "algo", "scenario", "env_overrides", "seed", "device", "num_threads",
    "num_envs", "total_frames", "frames_per_batch", "collector", "num_workers", "ray_address",
    "init_policy_from", "eval_every_frames", "eval_episodes", "eval_seed",
    "checkpoint_every_frames", "save_replay_buffer", "logdir", "progress_bar", "time_budget_s",
})

#: Shipped presets that other algorithms use too (preset -> algorithms): `fast` trains
#: Table I's baselines MADDPG and IQL with MARLSP's settings, `ppo` trains IPPO with
#: MAPPO's. With them `load_config` warns once, naming the preset's fields the algorithm
#: does not read (they stay in the config, unused); any other preset is refused for an
#: algorithm it was not made for.
SHARED_PRESETS: dict[str, tuple[str, ...]] = {"fast": ("iql", "maddpg"), "ppo": ("ippo",)}


class TrainConfigError(ValueError):
    """An invalid training configuration; the message names the key."""


@dataclass
class TrainConfig:
    """Everything a training run needs. Every field can be set from YAML or `--set`."""

    algo: str = "marlsp"
    """A registered algorithm (`safe_coverage.algorithms.algorithm_names()`): MARLSP
    (MADDPG + CBF shield), MADDPG (reward-only safety), IQL, and the on-policy shielded
    MAPPO (centralised critic) and IPPO (local critic)."""
    scenario: str = "a"
    """Coverage scenario preset (a, b, c, d, lab)."""
    env_overrides: dict[str, Any] = field(default_factory=dict)
    """CoverageConfig fields to override (e.g. `{observation_frame: relative}`)."""
    seed: int = 0
    """Seed of torch, numpy, python and the env generators."""
    device: str = "cpu"
    """Device of the networks and the envs."""
    num_threads: int | None = None
    """torch intra-op threads (`None`: torch's default). On a shared 2-core machine 1
    avoids the oversubscription that makes small ops 10x slower."""

    # --- data -------------------------------------------------------------------------
    num_envs: int = 32
    """Parallel episodes in the batched training env."""
    total_frames: int = 1_000_000
    """Env steps (num_envs x steps) to train for."""
    frames_per_batch: int = 1024
    """Env steps collected between rounds of updates."""
    init_random_frames: int = 4096
    """Warm-up frames with uniformly random actions (shielded for MARLSP). Off-policy
    algorithms only: MAPPO / IPPO collect with their own stochastic policy from the
    first frame (a random action has no log-probability under it)."""
    buffer_size: int = 61_440
    """Replay-buffer capacity in transitions (paper: 1024 * 60)."""
    batch_size: int = 1024
    """Minibatch size (paper: 1024)."""
    updates_per_batch: int = 16
    """Gradient steps per collected batch."""
    collector: Literal["sync", "async", "multi_sync", "multi_async", "ray"] = "sync"
    """`"sync"`: TorchRL's `Collector` in the training process (collect, then update).
    `"async"`: TorchRL's `AsyncCollector`, the env (and shield) in a worker process
    that keeps collecting while this process updates: on two cores the collection is
    nearly free. `"multi_sync"` / `"multi_async"`: `MultiSyncCollector` /
    `MultiAsyncCollector` with `num_workers` local workers (every batch from all of
    them / from the first one ready). `"ray"`: TorchRL's `RayCollector` with
    `num_workers` actors on a Ray cluster (`ray_address`; needs
    `pip install "safe-coverage[ray]"`), batches as `"multi_sync"`. Workers read the
    trainer's current weights (a batch of an async collector can span an update), and
    `--resume` restores models, optimisers and counters but restarts the workers' env
    streams from `seed + iterations` (the `"sync"` collector continues its env
    exactly). Local workers are spawned: a script that trains with them needs
    `if __name__ == "__main__":` (see docs/training.md and docs/cluster.md)."""
    num_workers: int = 2
    """Worker processes (`multi_sync`, `multi_async`) or Ray actors (`ray`), each
    stepping its own `num_envs` envs; `sync` and `async` ignore it. `multi_sync` and
    `ray` split every batch evenly: `frames_per_batch` must be a multiple of
    `num_envs * num_workers`."""
    ray_address: str | None = None
    """The Ray cluster of `collector: ray`: `None` starts a local one on this machine
    (loopback only, no dashboard); `"auto"` joins the cluster this node was added to
    with `ray start`; `"HOST:6379"` a head node's address (docs/cluster.md)."""

    # --- networks and optimisation ----------------------------------------------------
    hidden: int = 512
    """Hidden units per layer (paper: 512)."""
    depth: int = 2
    """Hidden layers; depth 2 = three fully connected layers (the paper's)."""
    actor_output: Literal["velocity", "acceleration"] = "velocity"
    """Actor output layer: a desired velocity tracked by the acceleration (paper V-C), or
    the acceleration itself (MADDPG / MARLSP)."""
    critic_input: Literal["observations", "state", "local"] = "observations"
    """MADDPG / MARLSP critic input: every agent's observation and action (the paper),
    the env's true state and the joint action, or each agent's own (IDDPG). MAPPO's
    value critic: every agent's observation or the env's true state (`"local"` is
    IPPO); IPPO's critic is always local."""
    share_params: bool = False
    """Share actor / critic parameters across the homogeneous UAVs."""
    actor_encoder: Literal["mlp", "deepsets"] = "mlp"
    """The actor network (every continuous-action algorithm): `"mlp"`, a
    `MultiAgentMLP` over the whole observation (the paper; one N, M and K), or
    `"deepsets"`, a permutation-invariant encoder of the PoI, UAV and obstacle items
    (`safe_coverage.algorithms.encoders.DeepSetsActor`) that runs on any M and K; it
    needs `share_params: true` and `env.observation_frame: relative`."""
    lr_actor: float = 1e-3
    lr_critic: float = 1e-3
    max_grad_norm: float = 10.0
    gamma: float = 0.95
    """Discount factor (paper: 0.95)."""
    tau: float = 0.75
    """Target update theta' <- tau theta' + (1 - tau) theta (paper: 0.75)."""
    target_update_interval: int = 100
    """Gradient steps between target updates (paper: 100)."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this before learning (logged rewards are unscaled)."""
    n_steps: int = 1
    """Return horizon of the TD target (paper: 1). `n > 1` stores n-step transitions
    (TorchRL's `MultiStep`: the discounted sum of up to `n` rewards, the observation
    `k <= n` steps later and `gamma**k` for the bootstrap), cut at episode ends and at
    the end of each collected batch."""

    # --- exploration ----------------------------------------------------------------------
    sigma_init: float = 0.5
    """Initial std of the additive Gaussian noise, as a fraction of u_max (MADDPG, MARLSP);
    for MAPPO / IPPO the initial std of the Gaussian policy, learned from there."""
    sigma_end: float = 0.05
    eps_init: float = 1.0
    """Initial epsilon of epsilon-greedy (IQL)."""
    eps_end: float = 0.05
    exploration_frames: int = 500_000
    """Frames over which sigma / epsilon anneal linearly."""

    # --- on-policy: MAPPO / IPPO -------------------------------------------------------------
    ppo_epochs: int = 4
    """Passes over each collected batch (`frames_per_batch` frames, then dropped)."""
    minibatch_size: int = 1024
    """Transitions per PPO gradient step; each pass takes `frames_per_batch //
    minibatch_size` minibatches without replacement."""
    clip_epsilon: float = 0.2
    """PPO's ratio clip: `clip(r, 1 - eps, 1 + eps)`."""
    entropy_coef: float = 0.0
    """Weight of the policy-entropy bonus in the PPO loss (0: no bonus)."""
    critic_coef: float = 1.0
    """Weight of the value loss in the PPO loss."""
    gae_lambda: float = 0.95
    """GAE's lambda (bias-variance trade-off of the advantage; 1 = Monte Carlo)."""
    ppo_shield: bool = True
    """MAPPO / IPPO act through the CBF shield (the shield is part of the environment);
    `false` trains them unshielded (reward-only safety, as MADDPG)."""
    iql_shield: bool = False
    """IQL acts through the CBF shield: its discrete actions become accelerations
    (`safe_coverage.envs.DiscreteActions`) that the shield filters on the continuous env;
    `false` (the paper's baseline) trains it on the discrete env, unshielded."""
    init_policy_from: str | None = None
    """A checkpoint (full or slim, e.g. from imitation) whose policy weights initialise
    this run's policy before training starts (`None`: random initialisation). The
    policy architecture must match (`hidden`, `depth`, `share_params`,
    `actor_output`, the observation size); `--resume` then restores the run's own."""

    # --- imitation: DAgger ----------------------------------------------------------------
    expert: str = "lookahead"
    """DAgger's expert: a controller name of `safe_coverage.policies.CONTROLLERS`
    (`lookahead`, `hungarian`, `greedy`, `gradient`)."""
    expert_options: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the expert controller (`horizon`, `replan_every`,
    `cohesion`, ...; `--set expert.KEY=VALUE`). The lookahead planner simulates behind
    the run's own shield."""
    selector_features: Literal["observation", "rules"] = "observation"
    """The rule selector's input (`algo: selector`): the joint observation alone, or
    with a description of every rule's current assignment scored by one shared head
    (`safe_coverage.algorithms.selector.RuleSelector`)."""
    selector_margin: float = 0.0
    """The rule selector's switch margin in PoIs (`>= 0`): it leaves the rule with the
    best mean label in training only where its scores promise more than this gain."""
    # --- cross-entropy search of assignment costs (algo: cem) ---------------------------------
    cem_features: tuple[str, ...] = ("cohesion",)
    """The cost features of the learned assignment (`safe_coverage.algorithms.cem.FEATURES`)."""
    cem_init: dict[str, float] = field(default_factory=lambda: {"cohesion": 10.0})
    """Initial mean weight per feature (absent: 0)."""
    cem_matching: Literal["hungarian", "greedy"] = "hungarian"
    """The assignment of the learned cost: exact (Hungarian) or sequential greedy."""
    cem_population: int = 16
    """Members per generation; each acts in `num_envs / cem_population` envs."""
    cem_elite_frac: float = 0.25
    """The fraction of the members that moves the search distribution."""
    cem_smoothing: float = 0.3
    """Weight of the old mean and std in the update (0: the elites' alone)."""
    cem_std_init: float = 2.0
    """Initial standard deviation of every weight."""
    cem_std_min: float = 0.1
    """Floor of every weight's standard deviation."""
    cem_steps_weight: float = 0.01
    """Fitness = coverage rate - cem_steps_weight * steps / T."""
    expert_mix_init: float = 1.0
    """DAgger's beta at the start: the probability that the expert's action is executed
    at a step of an env (else the learner's); 1 = the first data is the expert's."""
    expert_mix_end: float = 0.0
    """beta after `exploration_frames` (linear anneal)."""

    # --- shield (MARLSP, MAPPO, IPPO) -------------------------------------------------------
    shield_mode: Literal["joint", "decentralized"] = "joint"
    shield_backend: str = "torch"
    critic_actions: Literal["safe", "nominal", "both"] = "both"
    """Which action(s) the critic learns from: the executed safe action, the policy's
    nominal action, or both tuples of Algorithm 1 (the batch holds each transition twice)."""
    nominal_outcome: Literal["executed", "predicted"] = "executed"
    """What the nominal tuple (MARLSP, `critic_actions` `nominal` or `both`) carries as
    its reward and next observation: those of the executed safe step (`"executed"`), or
    the nominal action's own, predicted by the env's model from the same state
    (`"predicted"`, Algorithm 1's "pre-executed action": its penalties included; a
    one-step transition)."""
    intervention_penalty: float = 0.0
    """Shield intervention penalty added to the reward (per unit correction norm)."""
    shield_options: dict[str, Any] = field(default_factory=dict)
    """The other `ShieldSpec` fields (`connectivity_edges`, `eta`, `boundary`,
    `compile`, ...; `--set shield.KEY=VALUE`), checked when the config is made.
    Training, evaluation and the UAV controller build the run's shield from
    `shield_spec()`."""

    # --- evaluation, logging, checkpoints ------------------------------------------------------
    eval_every_frames: int = 100_000
    eval_episodes: int = 32
    eval_seed: int = 12345
    checkpoint_every_frames: int = 100_000
    save_replay_buffer: bool = False
    """Also write the replay buffer with checkpoints (large; makes --resume exact)."""
    logdir: str = "runs/default"
    progress_bar: bool = True
    time_budget_s: float | None = None
    """Stop (evaluate, checkpoint) once training has run this many seconds; `None`: no
    limit. A resumed run counts only its own time."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        def fail(name: str, msg: str) -> None:
            raise TrainConfigError(f"TrainConfig.{name}={getattr(self, name)!r}: {msg}")

        # every field has its declared type (YAML's "1e-3" and 2e6 become 0.001 and 2000000)
        for name, hint in field_types(TrainConfig).items():
            try:
                setattr(self, name, coerce(hint, getattr(self, name), f"TrainConfig.{name}"))
            except OverrideError as exc:
                raise TrainConfigError(str(exc)) from None
        try:
            self.env_overrides = coerce_fields(CoverageConfig, self.env_overrides, "env_overrides")
        except OverrideError as exc:
            raise TrainConfigError(str(exc)) from None

        if self.algo not in algorithm_names():
            fail("algo", f"accepted values: {algorithm_names()}")
        if self.shield_mode not in ("joint", "decentralized"):
            fail("shield_mode", "accepted values: 'joint', 'decentralized'")
        if self.actor_output not in ("velocity", "acceleration"):
            fail("actor_output", "accepted values: 'velocity', 'acceleration'")
        if self.critic_input not in ("observations", "state", "local"):
            fail("critic_input", "accepted values: 'observations', 'state', 'local'")
        if self.collector not in COLLECTORS:
            fail("collector", f"accepted values: {', '.join(map(repr, COLLECTORS))}")
        if self.critic_actions not in ("safe", "nominal", "both"):
            fail("critic_actions", "accepted values: 'safe', 'nominal', 'both'")
        if self.nominal_outcome not in ("executed", "predicted"):
            fail("nominal_outcome", "accepted values: 'executed', 'predicted'")
        for name in ("num_envs", "total_frames", "frames_per_batch", "buffer_size", "batch_size",
                     "updates_per_batch", "hidden", "depth", "target_update_interval",
                     "eval_every_frames", "eval_episodes", "checkpoint_every_frames",
                     "exploration_frames", "n_steps", "ppo_epochs", "minibatch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                fail(name, "must be a positive integer")
        if self.init_random_frames < 0:
            fail("init_random_frames", "must be >= 0")
        if not isinstance(self.num_workers, int) or isinstance(self.num_workers, bool) \
                or self.num_workers < 1:
            fail("num_workers", "must be a positive integer (worker processes or Ray actors)")
        if self.collector in ("multi_sync", "ray") and \
                self.frames_per_batch % (self.num_envs * self.num_workers):
            fail("frames_per_batch", f"must be a multiple of num_envs * num_workers = "
                                     f"{self.num_envs * self.num_workers} with collector="
                                     f"{self.collector!r} (every worker collects an equal share)")
        if self.ray_address is not None and not (isinstance(self.ray_address, str)
                                                 and self.ray_address.strip()):
            fail("ray_address", "must be None (a local cluster), 'auto' or a head node's "
                                "'HOST:PORT'")
        if self.frames_per_batch % self.num_envs:
            fail("frames_per_batch", f"must be a multiple of num_envs = {self.num_envs}")
        if not 0 < self.gamma <= 1:
            fail("gamma", "must be in (0, 1]")
        if not 0 <= self.tau < 1:
            fail("tau", "must be in [0, 1)")
        for name in ("lr_actor", "lr_critic", "max_grad_norm", "reward_scale", "clip_epsilon"):
            if not getattr(self, name) > 0:
                fail(name, "must be > 0")
        for name in ("entropy_coef", "critic_coef"):
            if not getattr(self, name) >= 0:
                fail(name, "must be >= 0")
        if not 0 <= self.gae_lambda <= 1:
            fail("gae_lambda", "must be in [0, 1]")
        if self.init_policy_from is not None and not isinstance(self.init_policy_from, str):
            fail("init_policy_from", "must be the path of a checkpoint, or None")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            fail("time_budget_s", "must be > 0 seconds or None")
        if not isinstance(self.env_overrides, dict):
            fail("env_overrides", "must be a mapping of CoverageConfig fields")
        if not isinstance(self.shield_options, dict):
            fail("shield_options", "must be a mapping of ShieldSpec fields")
        if not self.intervention_penalty >= 0:
            fail("intervention_penalty", "must be >= 0")
        try:
            self.shield_spec()
        except ValueError as exc:
            raise TrainConfigError(str(exc)) from None
        if self.env_overrides.get("reward_distance_form") == "potential":
            shaping = self.env_overrides.get("reward_shaping_gamma",
                                             CoverageConfig.reward_shaping_gamma)
            if shaping != self.gamma:
                fail("env_overrides", f"potential-based shaping keeps the optimal policies only "
                                      f"with the learner's discount: set "
                                      f"env.reward_shaping_gamma={self.gamma} (gamma)")
        validate_actor_encoder(self, fail)
        get_algorithm(self.algo).validate_config(self, fail)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def shield_spec(self) -> ShieldSpec:
        """The run's shield: `shield_mode`, `shield_backend`, `intervention_penalty` and
        `shield_options` as one `ShieldSpec` (what training, evaluation and the UAV
        controller build the shield from).

        Raises:
            ValueError: an unknown key in `shield_options` (the message lists the
                accepted ones) or a bad value, naming `TrainConfig.shield_options`.
        """
        spec = ShieldSpec.from_options(
            self.shield_options, where="TrainConfig.shield_options", exclude=SHIELD_FIELDS
        )
        return spec.replace(mode=self.shield_mode, backend=self.shield_backend,
                            intervention_penalty=self.intervention_penalty)


def _valid_keys() -> list[str]:
    return sorted(f.name for f in dataclasses.fields(TrainConfig))


def _check_keys(d: dict[str, Any], where: str) -> None:
    unknown = sorted(set(d) - set(_valid_keys()))
    if unknown:
        raise TrainConfigError(f"unknown key(s) {unknown} in {where}; valid keys: {_valid_keys()}")


def preset_names() -> list[str]:
    root = resources.files("safe_coverage.training") / "presets"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def _read_yaml(path_or_preset: str) -> tuple[dict[str, Any], str, bool]:
    """The mapping of a YAML file or shipped preset, where it came from, and whether it is
    a shipped preset."""
    p = Path(path_or_preset)
    shipped = not (p.suffix in (".yaml", ".yml") and p.exists())
    if not shipped:
        text, where = p.read_text(), str(p)
    else:
        root = resources.files("safe_coverage.training") / "presets"
        f = root / f"{path_or_preset}.yaml"
        if not f.is_file():
            raise TrainConfigError(
                f"unknown preset {path_or_preset!r}; available: {preset_names()} (or a .yaml path)"
            )
        text, where = f.read_text(), f"preset {path_or_preset!r}"
    data = yaml.safe_load(text) or {}
    if not isinstance(data, dict):
        raise TrainConfigError(f"{where} must hold a mapping of TrainConfig keys")
    _check_keys(data, where)
    return data, where, shipped


def preset_algo(preset: str) -> str:
    """The algorithm a preset (name or YAML path) was written for: its `algo:`."""
    data, _, _ = _read_yaml(preset)
    return data.get("algo", TrainConfig.algo)


def presets_for(algo: str) -> list[str]:
    """The shipped presets made for `algo` or shared with it (`SHARED_PRESETS`)."""
    return [p for p in preset_names()
            if _made_for(algo, preset_algo(p)) or algo in SHARED_PRESETS.get(p, ())]


def fields_read(cfg: TrainConfig) -> frozenset[str]:
    """The `TrainConfig` fields a run of `cfg` reads: `RUN_FIELDS` and its algorithm's
    (`Algorithm.fields_read`: its `config_fields`, the shield's only when it acts through
    the shield)."""
    return RUN_FIELDS | get_algorithm(cfg.algo).fields_read(cfg)


def _unread(name: str, cfg: TrainConfig) -> str:
    """Why `name` is not read by a run of `cfg`, and who reads it."""
    algo = get_algorithm(cfg.algo)
    if name in algo.config_fields:  # the shield's field, with the shield switched off
        return (f"not read by --algo {cfg.algo} with {algo.shield_switch}=false (it acts "
                f"without the shield)")
    readers = sorted(n for n, c in ALGORITHMS.items() if name in c.config_fields)
    return f"not read by --algo {cfg.algo} (read by: {', '.join(readers) or 'none'})"


def _made_for(algo: str, made_for: str) -> bool:
    """`algo` is the preset's algorithm or a subclass of it (an extension of MARLSP reads
    what MARLSP reads, so MARLSP's presets fit it)."""
    return algo == made_for or (algo in ALGORITHMS and made_for in ALGORITHMS
                                and issubclass(ALGORITHMS[algo], ALGORITHMS[made_for]))


def _check_preset_algo(preset: str, data: dict[str, Any], algo: str) -> None:
    """A shipped preset is for its own algorithm (and its subclasses), or for those it is
    shared with."""
    made_for = data.get("algo", TrainConfig.algo)
    if _made_for(algo, made_for) or algo in SHARED_PRESETS.get(preset, ()) or algo not in ALGORITHMS:
        return
    raise TrainConfigError(
        f"preset {preset!r} is made for --algo {made_for}, not --algo {algo}; presets for "
        f"{algo}: {', '.join(presets_for(algo)) or 'none'}")


def _check_fields_read(cfg: TrainConfig, *, preset: str, preset_keys: set[str],
                       shipped: bool, override_keys: set[str]) -> None:
    """Every field set in the overrides or in a user's YAML file is read by the run; the
    fields of a shipped preset that the run does not read are named in one warning."""
    read = fields_read(cfg)
    if override_keys - read:
        raise TrainConfigError("; ".join(f"TrainConfig.{name}: {_unread(name, cfg)}"
                                         for name in sorted(override_keys - read)))
    unread = sorted(preset_keys - override_keys - read)
    if unread and not shipped:
        raise TrainConfigError(f"TrainConfig.{unread[0]}: {_unread(unread[0], cfg)}; set in "
                               f"{preset}")
    if unread:
        warnings.warn(f"preset {preset!r}: --algo {cfg.algo} does not read "
                      f"{', '.join(unread)} (kept in the config, unused)", UserWarning,
                      stacklevel=3)


def load_config(preset: str = "fast", overrides: dict[str, Any] | None = None) -> TrainConfig:
    """A preset (name or YAML path) with `overrides` applied; unknown keys fail.

    The mapping fields (`env_overrides`, `shield_options`, `expert_options`) merge
    key by key (an override adds to the preset's).

    Nothing is accepted silently: a field set in `overrides` or in a user's YAML file
    that the run does not read (`fields_read`: neither `RUN_FIELDS` nor the algorithm's
    `config_fields`) is an error naming the algorithms that read it. A shipped preset
    written for another algorithm (its `algo:`) is an error naming the presets for the
    chosen one, unless it is shared with it (`SHARED_PRESETS`): then its fields that the
    algorithm does not read are named in one `UserWarning` and stay in the config, unused.

    Raises:
        TrainConfigError: an unknown or unread key, a preset made for another algorithm,
            or an invalid value (the message names the field).
    """
    data, where, shipped = _read_yaml(preset)
    overrides = dict(overrides or {})
    _check_keys(overrides, "overrides")
    preset_keys, override_keys = set(data), set(overrides)
    if shipped:
        _check_preset_algo(preset, data, overrides.get("algo", data.get("algo", TrainConfig.algo)))
    for name in (n for n, t in field_types(TrainConfig).items() if t == dict[str, Any]):
        merged = dict(data.get(name) or {})
        merged.update(overrides.pop(name, None) or {})
        data[name] = merged
    data.update(overrides)
    cfg = TrainConfig(**data)
    _check_fields_read(cfg, preset=preset if shipped else where, preset_keys=preset_keys,
                       shipped=shipped, override_keys=override_keys)
    return cfg


def _mapping_field(prefix: str) -> str:
    """The mapping field that `--set PREFIX.KEY=VALUE` writes into: `PREFIX_overrides`
    or `PREFIX_options` (`env.` -> `env_overrides`, `shield.` -> `shield_options`)."""
    fields = field_types(TrainConfig)
    for name in (f"{prefix}_overrides", f"{prefix}_options"):
        if name in fields:
            return name
    accepted = sorted(n.rsplit("_", 1)[0] + "." for n, t in fields.items() if t == dict[str, Any])
    raise OverrideError(f"unknown prefix {prefix + '.'!r}; accepted: {accepted} or a TrainConfig key")


def parse_override_items(items: list[str], *, scope: Literal["train", "env"] = "train") -> dict[str, Any]:
    """`KEY=VALUE` items -> typed overrides; the one `--set` grammar of the CLI.

    Each value is read as YAML and coerced to the type of the field it sets (see
    `safe_coverage.overrides`): `lr_actor=1e-3`, `exploration_frames=2e6`,
    `env.spawn_center=[5,5]`, `time_budget_s=none`.

    Args:
        items: `["batch_size=256", "env.observation_frame=relative", ...]`.
        scope: `"train"`: a key is a `TrainConfig` field, `env.FIELD` a
            `CoverageConfig` field (into `env_overrides`), `shield.KEY` a
            `ShieldSpec` field (into `shield_options`). `"env"` (rollout,
            evaluate): a key is a `CoverageConfig` field, with or without `env.`; the
            result is a flat dict of `CoverageConfig` overrides.

    Raises:
        TrainConfigError: an item without `=`, an unknown key (the message lists the
            valid ones) or a value that does not fit the field's type.
    """
    out: dict[str, Any] = {}
    try:
        for item in items:
            key, value = split_item(item)
            prefix, dot, name = key.partition(".")
            if scope == "env" or prefix == "env":
                name = name if prefix == "env" and dot else key
                (out if scope == "env" else out.setdefault("env_overrides", {})).update(
                    coerce_fields(CoverageConfig, {name: value}, "--set"))
            elif dot:
                field_name = _mapping_field(prefix)
                if prefix == "shield":
                    try:
                        ShieldSpec.check_keys([name], exclude=SHIELD_FIELDS,
                                              where=f"unknown shield option {name!r} in --set {item}")
                    except ValueError as exc:
                        raise OverrideError(str(exc)) from None
                out.setdefault(field_name, {})[name] = value
            else:
                if field_types(TrainConfig).get(key) == dict[str, Any]:
                    raise OverrideError(f"--set {item}: {key} is a mapping; set one entry at a "
                                        f"time, as PREFIX.KEY=VALUE")
                out.update(coerce_fields(TrainConfig, {key: value}, "--set"))
    except OverrideError as exc:
        raise TrainConfigError(str(exc)) from None
    return out

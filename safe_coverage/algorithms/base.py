"""The algorithm base class and its registry (the shape of BenchMARL's `algorithms/common.py`).

An algorithm is one class in one module of this package, registered under its name with
[`register_algorithm`][safe_coverage.algorithms.register_algorithm]. It declares what it
can do with capability flags (`supports_continuous_actions`,
`supports_discrete_actions`, `has_centralized_critic`, `uses_shield`,
`on_policy`), builds its TorchRL modules from the env's specs
(`build(env, cfg) -> AlgorithmParts`) and owns what the trainer's loop does with data:
`make_buffer`, `process_batch` (collected `[num_envs, T]` batch -> training
samples), `store`, `ready` and `update`. The trainer only asks these; it never
branches on an algorithm's name.

Examples:
    >>> from safe_coverage.algorithms import get_algorithm, algorithm_names
    >>> algorithm_names()  # doctest: +SKIP
    ['iql', 'ippo', 'maddpg', 'mappo', 'marlsp']
    >>> get_algorithm("marlsp").uses_shield
    True
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase

from .. import _registry

__all__ = [
    "Algorithm",
    "AlgorithmParts",
    "ALGORITHMS",
    "GROUP",
    "SHIELD_CONFIG_FIELDS",
    "algorithm_names",
    "expand_done_to_agents",
    "get_algorithm",
    "register_algorithm",
]

GROUP = "agents"
"""The agent group of the coverage env's TensorDicts."""

SHIELD_CONFIG_FIELDS = frozenset({"shield_mode", "shield_backend", "intervention_penalty",
                                  "shield_options"})
"""The `TrainConfig` fields of the run's shield (`TrainConfig.shield_spec()`), read by every
run that acts through the shield (`Algorithm.shielded`)."""


@dataclass
class AlgorithmParts:
    """The TorchRL modules an algorithm is made of (what checkpoints store)."""

    policy: TensorDictModule
    """Deterministic policy (evaluation / deployment): writes `("agents", "action")`."""
    exploration_policy: TensorDictModule
    """The policy that collects: with exploration noise, or a stochastic policy."""
    exploration_module: nn.Module
    """The module that holds the exploration state and anneals it (`.step(frames)`)."""
    loss: nn.Module
    optimizers: dict[str, torch.optim.Optimizer]
    target_updater: Any | None
    """TorchRL's `SoftUpdate` of the target networks (`None`: no target networks)."""
    loss_keys: dict[str, str] = field(default_factory=dict)
    """Loss-output key per optimizer, e.g. `{"actor": "loss_actor", "critic": "loss_value"}`."""


def expand_done_to_agents(next_td: TensorDictBase) -> None:
    """Copy the root `done` / `terminated` `[..., 1]` to the agents' reward shape.

    Writes `("agents", "done")` and `("agents", "terminated")` `[..., N, 1]` into
    `next_td` (the `"next"` sub-TensorDict), which TorchRL's value estimators read
    beside `("agents", "reward")`. The one place this expansion happens.
    """
    shape = next_td.get((GROUP, "reward")).shape
    for key in ("done", "terminated"):
        next_td.set((GROUP, key), next_td.get(key).unsqueeze(-2).expand(shape))


class Algorithm(ABC):
    """One learning algorithm: capability flags, module factory and the data path.

    A subclass sets `name` (its registry key), implements the flags and `build`,
    and the data path (`make_buffer`, `process_batch`, `update`; `store` and
    `ready` have defaults). The trainer makes one instance per run.

    Args:
        env: the training env (shielded when the algorithm acts through the shield).
        cfg: the run's `TrainConfig`.

    Attributes:
        parts: the modules `build(env, cfg)` made.
    """

    name: ClassVar[str] = ""
    """Registry key (`TrainConfig.algo`)."""
    uses_shield: ClassVar[bool] = False
    """The training and evaluation env act through the CBF shield (see `shielded`)."""
    config_fields: ClassVar[frozenset[str]] = frozenset()
    """The algorithm-specific `TrainConfig` fields this algorithm reads (a subclass extends
    its parent's set). With the run-level fields that the trainer reads for every run
    (`safe_coverage.training.config.RUN_FIELDS`) they are all a run reads; `load_config`
    refuses any other field that is set. `tests/test_config_fields.py` checks the set
    against the fields the algorithm's code reads."""
    shield_switch: ClassVar[str | None] = None
    """The `TrainConfig` field that turns the shield off for this algorithm (`iql_shield`,
    `ppo_shield`); `None`: it always or never acts through the shield (`uses_shield`)."""

    def __init__(self, env: EnvBase, cfg: Any) -> None:
        self.env, self.cfg = env, cfg
        self.parts = self.build(env, cfg)

    # ---------------------------------------------------------------- capability flags
    @classmethod
    @abstractmethod
    def supports_continuous_actions(cls) -> bool:
        """Acts on the continuous (acceleration) env."""

    @classmethod
    @abstractmethod
    def supports_discrete_actions(cls) -> bool:
        """Acts on the discrete-action variant of the env."""

    @classmethod
    @abstractmethod
    def has_centralized_critic(cls) -> bool:
        """Its critic (at the default `critic_input`) sees every agent."""

    @classmethod
    def on_policy(cls) -> bool:
        """Learns from the batch just collected only (no replay across batches)."""
        return False

    @classmethod
    def collector_options(cls) -> dict[str, Any]:
        """Extra keyword arguments of the training collector (e.g.
        `{"reset_at_each_iter": True}` for whole episodes per batch); default none."""
        return {}

    @classmethod
    def shielded(cls, cfg: Any) -> bool:
        """Whether a run of `cfg` acts through the shield (default: `uses_shield`)."""
        return cls.uses_shield

    @classmethod
    def fields_read(cls, cfg: Any) -> frozenset[str]:
        """The algorithm-specific fields a run of `cfg` reads: `config_fields`, less the
        shield's (`SHIELD_CONFIG_FIELDS`) when the run acts without the shield."""
        return cls.config_fields if cls.shielded(cfg) else cls.config_fields - SHIELD_CONFIG_FIELDS

    @classmethod  # noqa: B027 (an optional hook: nothing to check by default)
    def validate_config(cls, cfg: Any, fail) -> None:
        """Algorithm-specific checks of `cfg`; call `fail(field, message)` on an error."""

    # ---------------------------------------------------------------- modules
    @classmethod
    @abstractmethod
    def build(cls, env: EnvBase, cfg: Any) -> AlgorithmParts:
        """The policy, loss, optimisers and exploration for `env`'s specs."""

    # ---------------------------------------------------------------- data path
    @abstractmethod
    def make_buffer(self) -> TensorDictReplayBuffer:
        """The buffer `process_batch`'s samples go to and `update` samples from."""

    @abstractmethod
    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """A collected `[num_envs, T]` batch -> flat training samples."""

    def store(self, buffer: TensorDictReplayBuffer, data: TensorDictBase) -> None:
        """Add `process_batch`'s output to `buffer`."""
        buffer.extend(data)

    def ready(self, frames: int, buffer: TensorDictReplayBuffer) -> bool:
        """Whether to update after `frames` collected frames in total."""
        return True

    @abstractmethod
    def update(self, buffer: TensorDictReplayBuffer, counters: dict[str, int]) -> dict[str, float]:
        """One round of gradient steps; counts them in `counters["updates"]`; returns
        the mean of each logged loss."""

    # ---------------------------------------------------------------- helpers
    def _step(self, opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
        """`zero_grad`, `backward`, clip the gradient norm to `max_grad_norm`, `step`."""
        opt.zero_grad(set_to_none=True)
        loss.backward()
        params = [q for g in opt.param_groups for q in g["params"]]
        torch.nn.utils.clip_grad_norm_(params, self.cfg.max_grad_norm)
        opt.step()


ALGORITHMS: dict[str, type[Algorithm]] = {}
"""Registered algorithms by name (the package's one registry pattern, `safe_coverage._registry`)."""


def register_algorithm(cls: type[Algorithm]) -> type[Algorithm]:
    """Class decorator: register `cls` under `cls.name` (`TrainConfig.algo`).

    Raises:
        ValueError: `cls` is not an `Algorithm` with a name, or the name is taken by
            another class.
    """
    if not (isinstance(cls, type) and issubclass(cls, Algorithm)) or not cls.name:
        raise ValueError(f"register_algorithm: {cls!r} must be an Algorithm subclass with a name")
    return _registry.register(ALGORITHMS, cls.name, cls, kind="algorithm")


def algorithm_names() -> list[str]:
    """The registered algorithm names, sorted."""
    return _registry.names(ALGORITHMS)


def get_algorithm(name: str) -> type[Algorithm]:
    """The algorithm class registered as `name`.

    Raises:
        ValueError: an unknown name; the message lists the registered ones.
    """
    return _registry.lookup(ALGORITHMS, name, kind="algorithm")

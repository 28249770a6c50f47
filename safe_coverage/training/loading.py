"""Load a trained policy (and the env it was trained on) from a checkpoint."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase

from ..algorithms import get_algorithm
from ..policies.candidates import register_checkpoint_reader
from .checkpoint import CheckpointError, load_checkpoint
from .config import TrainConfig
from .trainer import make_env

__all__ = ["TrainedPolicy", "load_trained"]


@dataclass
class TrainedPolicy:
    """A deterministic policy restored from a checkpoint, with its provenance."""

    policy: TensorDictModule
    config: TrainConfig
    checkpoint: dict[str, Any]
    path: Path

    def make_env(self, num_envs: int = 1, seed: int = 0, **train_overrides: Any) -> EnvBase:
        """The env the policy was trained on (shielded for MARLSP), batched `num_envs`."""
        cfg = self.config
        if train_overrides:
            d = cfg.to_dict()
            d.update(train_overrides)
            cfg = TrainConfig(**d)
        return make_env(cfg, num_envs=num_envs, seed=seed)


def load_trained(path: str | Path, *, device: str = "cpu", **train_overrides: Any) -> TrainedPolicy:
    """Rebuild the algorithm from the checkpoint's config and load the policy weights.

    Args:
        path: a checkpoint written by `Trainer`.
        device: where the policy lives.
        **train_overrides: TrainConfig fields to change for evaluation (e.g.
            `shield_backend`, `env_overrides`); network sizes must stay.
    """
    data = load_checkpoint(path)
    d = dict(data["config"])
    d.update(train_overrides, device=device, progress_bar=False)
    cfg = TrainConfig(**d)
    algo = get_algorithm(cfg.algo)
    env = make_env(cfg, num_envs=1, seed=0)
    parts = algo.build(env, cfg)
    try:
        parts.policy.load_state_dict(data["policy"])
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {path}: policy weights do not fit: {exc}") from exc
    parts.policy.eval()
    return TrainedPolicy(policy=parts.policy, config=cfg, checkpoint=data, path=Path(path))


def _trained_policy(path: Path) -> TensorDictModule:
    """The policy of checkpoint `path` (the lookahead planner's learned candidates)."""
    return load_trained(path).policy


register_checkpoint_reader(_trained_policy)

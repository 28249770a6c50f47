"""Training: configs and presets, the trainer loop, logging and checkpoints."""

from __future__ import annotations

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import TrainConfig, TrainConfigError, load_config, parse_override_items, preset_names
from .loading import TrainedPolicy, load_trained
from .trainer import Trainer, is_run_folder, make_env

__all__ = [
    "CheckpointError",
    "TrainConfig",
    "TrainConfigError",
    "TrainedPolicy",
    "Trainer",
    "is_run_folder",
    "load_trained",
    "load_checkpoint",
    "load_config",
    "make_env",
    "parse_override_items",
    "preset_names",
    "save_checkpoint",
]

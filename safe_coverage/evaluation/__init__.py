"""Metrics of a coverage rollout: coverage, steps, connectivity, collision, shield use.

This package sits below training (the trainer evaluates with it); Table I and the
shipped policies, which load checkpoints, live one floor up in `safe_coverage.experiments`.
"""

from __future__ import annotations

from .metrics import (
    METRIC_NAMES,
    aggregate,
    episode_metrics,
    first_episode_end,
    format_mean_ci,
    run_episodes,
)

__all__ = ["METRIC_NAMES", "aggregate", "episode_metrics", "first_episode_end", "format_mean_ci",
           "run_episodes"]

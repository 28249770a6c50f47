"""Metrics and evaluation runners."""

from __future__ import annotations

from .metrics import METRIC_NAMES, aggregate, episode_metrics, first_episode_end, run_episodes

__all__ = ["METRIC_NAMES", "aggregate", "episode_metrics", "first_episode_end", "run_episodes"]

"""Pictures: trajectories (Fig. 7/8 style) and animations."""

from __future__ import annotations

from .curves import CURVES, plot_coverage_vs_time, plot_training_curves, read_scalar, wall_clock
from .trajectory import animate_trajectory, episode_arrays, plot_comparison, plot_trajectory

__all__ = [
    "CURVES",
    "animate_trajectory",
    "episode_arrays",
    "plot_comparison",
    "plot_coverage_vs_time",
    "plot_training_curves",
    "plot_trajectory",
    "read_scalar",
    "wall_clock",
]

"""Pictures: trajectories (Fig. 7/8 style) and animations."""

from __future__ import annotations

from .trajectory import animate_trajectory, episode_arrays, plot_trajectory

__all__ = ["animate_trajectory", "episode_arrays", "plot_trajectory"]

"""Trajectory pictures: the animation's frames are the full picture of each step."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.policies import make_controller
from safe_coverage.viz import animate_trajectory, episode_arrays
from safe_coverage.viz.trajectory import _draw, plt


@pytest.fixture(scope="module")
def episode():
    cfg = make_config("c", max_steps=6)  # obstacles: every kind of artist
    env = CoverageEnv(cfg, num_envs=1, seed=3)
    with torch.no_grad():
        rollout = env.rollout(6, make_controller("greedy", cfg), break_when_any_done=False)
    return cfg, rollout


def _full_render(arrays, cfg, t) -> np.ndarray:
    fig, ax = plt.subplots(figsize=(5, 5), dpi=70)
    _draw(ax, arrays, cfg, t, None)
    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)
    plt.close(fig)
    return rgb


def test_every_frame_of_the_gif_is_the_full_picture_of_its_step(episode, tmp_path):
    cfg, rollout = episode
    path = animate_trajectory(rollout, cfg, tmp_path / "a.gif", fps=5)
    arrays = episode_arrays(rollout)
    gif = Image.open(path)
    assert gif.n_frames == arrays["positions"].shape[0] == 7  # the start and 6 steps
    assert gif.info["duration"] == 200
    for t in (0, 3, 6):
        gif.seek(t)
        frame = np.asarray(gif.convert("RGB")).astype(int)
        full = _full_render(arrays, cfg, t)
        assert frame.shape == full.shape
        differ = (np.abs(frame - full).max(-1) > 60).mean()
        assert differ < 2e-4, (t, differ)  # colour quantisation only; the title is there


def test_animate_refuses_a_bad_frame_rate(episode, tmp_path):
    cfg, rollout = episode
    with pytest.raises(ValueError, match="fps must be an integer >= 1"):
        animate_trajectory(rollout, cfg, tmp_path / "a.gif", fps=0)

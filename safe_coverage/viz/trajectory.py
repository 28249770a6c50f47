"""Trajectory pictures and animations in the style of the paper's Fig. 7 and 8.

Paths of every UAV, sensing circles and communication links at the final state, PoIs
(green: covered, black: not covered), obstacles with their safe distance.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

from ..evaluation.metrics import first_episode_end  # noqa: E402

__all__ = ["episode_arrays", "plot_trajectory", "plot_comparison", "animate_trajectory"]

_COLORS = plt.get_cmap("tab10").colors


def episode_arrays(rollout: TensorDictBase, env_index: int = 0) -> dict[str, np.ndarray]:
    """The first episode of one env of a `[B, T]` rollout as numpy arrays.

    Returns `positions [T+1, N, 2]` (initial state first), `coverage [T+1, M]`,
    `poi [M, 2]`, `obstacles [K, 2]`.
    """
    end = int(first_episode_end(rollout)[env_index])
    ep = rollout[env_index, : end + 1]
    pos0 = ep[0].get(("agents", "position")).unsqueeze(0)
    pos = torch.cat([pos0, ep.get(("next", "agents", "position"))], 0)
    cov = torch.cat([ep[0].get("poi_coverage").unsqueeze(0), ep.get(("next", "poi_coverage"))], 0)
    return {
        "positions": pos.cpu().numpy(),
        "coverage": cov.cpu().numpy(),
        "poi": ep[0].get("poi_position").cpu().numpy(),
        "obstacles": ep[0].get("obstacle_position").cpu().numpy(),
    }


def _draw_static(ax, arrays: dict, config) -> None:
    """What every frame shares: the arena, its obstacles and the axes."""
    L = config.area_size
    ax.clear()
    ax.set_xlim(-0.05 * L, 1.05 * L)
    ax.set_ylim(-0.05 * L, 1.05 * L)
    ax.set_aspect("equal")
    ax.plot([0, L, L, 0, 0], [0, 0, L, L, 0], color="0.6", lw=0.8)
    side = config.obstacle_safe_distance
    for ob in arrays["obstacles"]:
        ax.add_patch(plt.Rectangle((ob[0] - side / 2, ob[1] - side / 2), side, side, color="black"))
        ax.add_patch(plt.Circle(ob, config.obstacle_safe_distance, fill=False, ls=":", color="black"))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _draw_state(ax, arrays: dict, config, t: int) -> tuple[list, str]:
    """The state at step `t` (PoIs, links, paths so far, UAVs): its artists and the
    default title."""
    pos, cov = arrays["positions"], arrays["coverage"]
    n = pos.shape[1]
    L = config.area_size
    covered = cov[t] >= config.coverage_target
    artists = [
        ax.scatter(*arrays["poi"][~covered].T, s=18, c="black", zorder=3, label="PoI (uncovered)"),
        ax.scatter(*arrays["poi"][covered].T, s=18, c="tab:green", zorder=3, label="PoI (covered)"),
    ]
    now = pos[t]
    for i in range(n):
        for j in range(i + 1, n):
            if np.linalg.norm(now[i] - now[j]) <= config.comm_radius:
                artists += ax.plot(*np.stack([now[i], now[j]]).T, color="gold", lw=1.2, zorder=1)
    for i in range(n):
        c = _COLORS[i % len(_COLORS)]
        artists += ax.plot(*pos[: t + 1, i].T, color=c, lw=1.2)
        artists.append(ax.scatter(*pos[0, i], marker="x", color=c, s=20))
        artists.append(ax.add_patch(plt.Circle(now[i], config.sensing_radius, fill=False, ls="--",
                                               color=c, lw=0.8)))
        artists.append(ax.add_patch(plt.Circle(now[i], max(config.uav_radius, 0.01 * L), color=c,
                                               zorder=4)))
    return artists, f"step {t}: {covered.sum()}/{covered.size} PoIs covered"


def _draw(ax, arrays: dict, config, t: int, title: str | None) -> None:
    _draw_static(ax, arrays, config)
    default = _draw_state(ax, arrays, config, t)[1]
    ax.set_title(title or default)


def plot_trajectory(
    rollout: TensorDictBase, config, path: str | Path, *, env_index: int = 0, title: str | None = None
) -> Path:
    """Write a PNG of one episode's trajectory (final state, full paths)."""
    arrays = episode_arrays(rollout, env_index)
    fig, ax = plt.subplots(figsize=(6, 6))
    _draw(ax, arrays, config, arrays["positions"].shape[0] - 1, title)
    ax.legend(loc="upper right", fontsize=7)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_comparison(
    panels: list[tuple[str, TensorDictBase, object]], path: str | Path, *, env_index: int = 0,
    suptitle: str | None = None,
) -> Path:
    """Side-by-side trajectories of several controllers on the same episode (Fig. 9).

    Args:
        panels: `(title, rollout, config)` per controller; the rollouts must come from
            envs seeded alike so that `env_index` is the same PoI layout in each.
        path: the PNG to write.
    """
    if not panels:
        raise ValueError("plot_comparison: panels is empty; pass (title, rollout, config) tuples")
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 5.4), squeeze=False)
    for ax, (title, rollout, config) in zip(axes[0], panels):
        arrays = episode_arrays(rollout, env_index)
        t = arrays["positions"].shape[0] - 1
        covered = int((arrays["coverage"][t] >= config.coverage_target).sum())
        _draw(ax, arrays, config, t, f"{title}: {covered}/{arrays['poi'].shape[0]} PoIs in {t} steps")
    axes[0][0].legend(loc="upper right", fontsize=7)
    if suptitle:
        fig.suptitle(suptitle)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def animate_trajectory(
    rollout: TensorDictBase, config, path: str | Path, *, env_index: int = 0, fps: int = 8
) -> Path:
    """Write an animated GIF of one episode (one frame per step, `fps` frames a second).

    The arena and axes are rendered once; each frame restores them and draws only the
    state of its step (blitting), so a frame costs its own artists, not a whole figure.
    """
    from PIL import Image

    if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
        raise ValueError(f"animate_trajectory: fps must be an integer >= 1, got {fps!r}")
    arrays = episode_arrays(rollout, env_index)
    fig, ax = plt.subplots(figsize=(5, 5), dpi=70)
    _draw_static(ax, arrays, config)
    title = ax.set_title(" ")  # placed by the full render, blank in the background
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)
    frames = []
    for t in range(arrays["positions"].shape[0]):
        fig.canvas.restore_region(background)
        artists, text = _draw_state(ax, arrays, config, t)
        title.set_text(text)
        for artist in sorted(artists, key=lambda a: a.get_zorder()) + [title]:
            ax.draw_artist(artist)
        rgb = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).convert("RGB")
        frames.append(rgb.quantize(colors=256, method=Image.Quantize.MEDIANCUT))
        for artist in artists:
            artist.remove()
    plt.close(fig)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=round(1000 / fps),
                   loop=0)
    return path

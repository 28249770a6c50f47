"""Training curves like the paper's Fig. 5 and 6, read from the training command's CSV logs."""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["read_scalar", "plot_training_curves", "CURVES"]

CURVES = {
    "train/coverage_rate": "coverage rate (Fig. 5)",
    "train/episode_reward": "episode reward (Fig. 6a)",
    "train/steps": "steps (Fig. 6b)",
    "train/connectivity_episode": "connectivity rate (Fig. 6c)",
    "train/collision_episode": "collision rate (Fig. 6d)",
    "train/shield_intervention_rate": "shield intervention rate",
}


def read_scalar(logdir: str | Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """`(steps, values)` of one scalar written by TorchRL's CSVLogger in `logdir`.

    `logdir` is a run folder (`logdir/csv/scalars/NAME.csv`) or a copy of its
    `csv` folder's content (`logdir/scalars/NAME.csv`, as in `docs/results_data`).
    A first line `frames,value` (the header the training logger writes) is skipped.
    """
    f = Path(logdir) / "csv" / "scalars" / f"{name}.csv"
    if not f.is_file():
        f = Path(logdir) / "scalars" / f"{name}.csv"
    if not f.is_file():
        return np.zeros(0), np.zeros(0)
    with open(f) as fh:
        lines = list(csv.reader(fh))
    if lines and lines[0] == ["frames", "value"]:  # the header (older logs have none)
        lines = lines[1:]
    rows = [(float(a), float(b)) for a, b in lines]
    if not rows:
        return np.zeros(0), np.zeros(0)
    arr = np.asarray(rows)
    return arr[:, 0], arr[:, 1]


def _save(fig, path: str | Path) -> Path:
    """Lay out, write (creating the folder) and close a figure; return its path."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    if len(y) < 2 or window <= 1:
        return y
    w = min(window, len(y))
    kernel = np.ones(w) / w
    pad = np.concatenate([np.full(w - 1, y[0]), y])
    return np.convolve(pad, kernel, mode="valid")


def plot_training_curves(
    runs: dict[str, str | Path], path: str | Path, *, smooth: int = 10
) -> Path:
    """One panel per curve of Fig. 5/6, one line per run (label -> logdir)."""
    names = [n for n in CURVES if any(len(read_scalar(d, n)[0]) for d in runs.values())]
    cols = 3
    rows = max(1, (len(names) + cols - 1) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names):
        for label, logdir in runs.items():
            x, y = read_scalar(logdir, name)
            if len(x):
                ax.plot(x, _smooth(y, smooth), label=label)
        ax.set_title(CURVES[name], fontsize=10)
        ax.set_xlabel("frames")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    if names:
        axes.flat[0].legend(fontsize=8)
    return _save(fig, path)


def wall_clock(logdir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """`(frames, seconds)`: the training time at the end of every logged iteration.

    Rebuilt from the `time/fps` scalar the trainer logs each iteration (frames of the
    iteration divided by its collection + update time), so it counts training only, not
    the periodic evaluations.
    """
    frames, fps = read_scalar(logdir, "time/fps")
    if not len(frames):
        return frames, frames
    batch = np.diff(np.concatenate([[0.0], frames]))
    return frames, np.cumsum(batch / np.maximum(fps, 1e-9))


def plot_coverage_vs_time(
    runs: dict[str, str | Path], path: str | Path, *,
    baselines: dict[str, float] | None = None, metric: str = "eval/coverage_rate",
    start_min: dict[str, float] | None = None,
) -> Path:
    """Evaluation coverage against training wall-clock minutes, one line per run
    (label -> logdir), with optional horizontal lines for non-learned controllers
    (label -> coverage). `start_min` shifts a run (label -> minutes), e.g. a fine-tuning
    run by the time of the run it started from."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, logdir in runs.items():
        x, y = read_scalar(logdir, metric)
        f, t = wall_clock(logdir)
        if len(x) and len(f):
            t0 = (start_min or {}).get(label, 0.0)
            ax.plot(t0 + np.interp(x, f, t) / 60.0, y, marker=".", label=label)
    for i, (label, value) in enumerate((baselines or {}).items()):
        ax.axhline(value, ls="--", lw=1, color=f"C{(i + len(runs)) % 10}", label=label)
    ax.set_xlabel("training wall-clock [min]")
    ax.set_ylabel(metric.split("/")[-1].replace("_", " "))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)

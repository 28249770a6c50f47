"""Draw docs/img/marlsp_a_frames.png from the training logs in docs/results_data.

MARLSP on scenario (a) against training frames: the trainer's evaluation coverage
(32 episodes of seed 12345 every 1e5 frames) of the run at the paper's frame budget and
of the shipped 5.3e6-frame run, with the paper's Table I value as a dashed line.

    python docs/gen_frames_curve.py
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from safe_coverage.viz.curves import read_scalar  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "docs" / "results_data"
RUNS = {
    "MARLSP, 12e6 frames (fast, R^con buffer 0.5 m)": "marlsp_a_12m",
    "MARLSP, shipped 5.3e6 frames (fast, buffer 0)": "marlsp_a",
}
PAPER = 0.98


def main() -> Path:
    fig, ax = plt.subplots(figsize=(7.0, 3.8))
    for label, name in RUNS.items():
        x, y = read_scalar(DATA / name, "eval/coverage_rate")
        if len(x):
            ax.plot(x / 1e6, y, label=label)
    ax.axhline(PAPER, ls="--", color="k", lw=1, label="paper's MARLSP (Table I)")
    ax.set_xlabel("training frames (millions)")
    ax.set_ylabel("evaluation coverage")
    ax.set_ylim(0.0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    out = ROOT / "docs" / "img" / "marlsp_a_frames.png"
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


if __name__ == "__main__":
    print(main())

"""Train MARLSP and MADDPG with a tiny budget, then evaluate them like Table I.

MARLSP is MADDPG behind the CBF shield (Algorithm 1 of the paper); MADDPG learns
safety from the reward alone. Both are built from TorchRL parts by
``safe_coverage.training``: ``load_config(preset, overrides)`` gives a validated
``TrainConfig`` (unknown keys fail), and ``Trainer(cfg).train()`` runs the collector,
the replay buffer, the updates, periodic evaluation, logging (TensorBoard + CSV) and
atomic checkpoints in ``cfg.logdir``.

A budget of a few thousand frames learns nothing; this script checks the *machinery*:
training runs, losses are finite, checkpoints load, and
``safe_coverage.experiments.evaluate_cell`` evaluates a checkpoint next to the
gradient baseline with the Table I metrics. Whatever the policy learned, the shielded
MARLSP policy has zero collisions and stays connected -- that is asserted.

The real runs (about an hour each on 2 CPU cores with the ``fast`` preset) are::

    safe-coverage train --algo marlsp --scenario a --preset fast --seed 0 --logdir runs/marlsp_a
    safe-coverage train --algo maddpg --scenario a --preset fast --seed 0 --logdir runs/maddpg_a
    safe-coverage ship runs/marlsp_a --out my_checkpoints --episodes 100
    safe-coverage ship runs/maddpg_a --out my_checkpoints --episodes 100
    safe-coverage evaluate --scenarios a --algos marlsp,maddpg --checkpoint-dir my_checkpoints

Run ``python examples/train_and_evaluate.py`` (``--smoke`` for the small CI budget).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import tempfile
from pathlib import Path

import torch

from safe_coverage.experiments import TABLE_COLUMNS, evaluate_cell, write_table
from safe_coverage.training import Trainer, load_config

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--smoke", action="store_true", help="small budget (CI)")
parser.add_argument("--logdir", default=None, help="where runs go (default: a temp folder)")
args = parser.parse_args()
smoke = args.smoke or os.environ.get("SAFE_COVERAGE_SMOKE") == "1"
torch.set_num_threads(1)
logging.getLogger("torchrl").setLevel(logging.WARNING)  # the collectors' INFO lines
logroot = Path(args.logdir or tempfile.mkdtemp(prefix="safe_coverage_"))

# --- a tiny budget on top of the `fast` preset ---------------------------------------------
frames = 256 if smoke else 4096
TINY = {
    "num_envs": 4,
    "frames_per_batch": 64,
    "total_frames": frames,
    "init_random_frames": 64,
    "batch_size": 32,
    "updates_per_batch": 2,
    "hidden": 32,
    "buffer_size": 4096,
    "eval_every_frames": frames,
    "eval_episodes": 2,
    "checkpoint_every_frames": frames,
    "progress_bar": False,
    "env_overrides": {"max_steps": 20 if smoke else 40},
}

checkpoints = {}
for algo in ("marlsp", "maddpg"):
    cfg = load_config(
        "fast",
        {**TINY, "algo": algo, "scenario": "a", "seed": 0, "logdir": str(logroot / f"{algo}_a")},
    )
    result = Trainer(cfg).train()
    last = result["last"]
    losses = {k: v for k, v in last.items() if k.startswith("loss/")}
    print(
        f"{algo}: {result['counters']['frames']} frames, {result['counters']['updates']} "
        f"updates, losses {', '.join(f'{k[5:]} {v:.3g}' for k, v in losses.items())}"
    )
    assert result["counters"]["frames"] == frames
    assert losses and all(math.isfinite(v) for v in losses.values()), losses
    checkpoints[algo] = Path(cfg.logdir) / "checkpoints" / "final.pt"
    assert checkpoints[algo].is_file()

# --- evaluate like Table I: every algorithm on the same seeds -------------------------------
episodes = 4 if smoke else 32
cells = [
    evaluate_cell(
        algo,
        "a",
        episodes=episodes,
        seed=0,
        checkpoint=checkpoints.get(algo),
        gradient_max_steps=200,
    )
    for algo in ("marlsp", "maddpg", "gradient")
]
table = write_table(cells, logroot / "table1")
print(
    f"\n{table}\n(tables in {logroot / 'table1'}; the learned rows after {frames} frames "
    f"mean nothing, the paper's values are in the 'paper' column)"
)

# --- the claims: the machinery works -----------------------------------------------------------
for cell in cells:
    assert cell.metrics is not None, cell.note
    for column, metric in TABLE_COLUMNS.items():
        value = cell.metrics[metric]["mean"]
        assert math.isfinite(value), (cell.algo, column, value)
        assert cell.metrics[metric]["n"] == episodes
marlsp = cells[0].metrics
assert marlsp["collision_episode"]["mean"] == 0.0, "MARLSP (shielded) must never collide"
assert marlsp["connectivity_episode"]["mean"] == 1.0, "the joint shield keeps the team connected"
assert "shield_intervention_rate" in marlsp, "MARLSP is evaluated behind its shield"
assert cells[2].metrics["coverage_rate"]["mean"] > 0.9, "the gradient baseline covers"
print(
    "MARLSP: zero collisions and connected in every episode; "
    f"the shield corrected {marlsp['shield_intervention_rate']['mean']:.2f} of the actions"
)

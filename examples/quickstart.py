"""Quickstart: the coverage env, the gradient baseline, metrics and a trajectory picture.

``CoverageEnv`` is a batched TorchRL env: ``num_envs`` independent episodes are stepped
together, with TorchRL's multi-agent key layout (the agent group is ``"agents"``).
``GradientCoveragePolicy`` is the paper's model-based baseline (eq. 28): every UAV
follows the gradient of the remaining coverage error. This script rolls it out on
scenario (a), prints the metrics of ``safe_coverage.evaluation``, plots one episode
and asserts that the team covers the points of interest.

Run ``python examples/quickstart.py`` (``--smoke`` for the small CI budget).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch

from safe_coverage.envs import CoverageEnv
from safe_coverage.evaluation import aggregate, episode_metrics
from safe_coverage.policies import GradientCoveragePolicy
from safe_coverage.viz import plot_trajectory

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--smoke", action="store_true", help="small budget (CI)")
parser.add_argument("--out", default="out/img",
                    help="folder for the picture (default out/img; the pages show docs/img)")
args = parser.parse_args()
smoke = args.smoke or os.environ.get("SAFE_COVERAGE_SMOKE") == "1"
num_envs = 8 if smoke else 100
torch.set_num_threads(1)

# --- the env: 20 PoIs, 4 UAVs, 20 m x 20 m; max_steps overrides the paper's T = 80 -------
env = CoverageEnv(scenario="a", num_envs=num_envs, seed=0, max_steps=200)
cfg = env.config  # the validated CoverageConfig
print(f"{cfg.n_agents} UAVs, {cfg.n_pois} PoIs, dt = {cfg.dt} s, v_max = {cfg.v_max} m/s")

td = env.reset()
print("observation", tuple(td["agents", "observation"].shape))  # [B, N, obs_dim]
print("position   ", tuple(td["agents", "position"].shape))  # [B, N, 2]
print("PoIs       ", tuple(td["poi_position"].shape))  # [B, M, 2]

# --- roll out the gradient baseline ---------------------------------------------------------
policy = GradientCoveragePolicy(cfg)
with torch.no_grad():
    rollout = env.rollout(cfg.max_steps, policy, break_when_any_done=False)
print("rollout    ", rollout.batch_size)  # [B, T]

metrics = episode_metrics(rollout, cfg.coverage_target)  # per episode, [B] each
summary = aggregate(metrics)
for name in ("coverage_rate", "completed", "steps", "connectivity_episode", "collision_episode"):
    print(f"  {name:22s} {summary[name]['mean']:7.3f} ± {summary[name]['ci95']:.3f}")

# --- the claims ------------------------------------------------------------------------------
error0 = rollout[:, 0]["coverage_error"].squeeze(-1)  # e before the first step
error10 = rollout["next", "coverage_error"][:, 9].squeeze(-1)  # e after 10 steps
assert (error10 < error0).all(), "the coverage error must fall in every episode"
assert summary["coverage_rate"]["mean"] >= 0.95, summary["coverage_rate"]
assert summary["completed"]["mean"] >= 0.9, "most episodes should cover every PoI in 200 steps"
# the baseline ignores safety: that is what the shield is for (see shield_on_env.py)
print(f"episodes with a collision: {summary['collision_episode']['mean']:.2f} (no shield)")

# --- picture ---------------------------------------------------------------------------------
path = plot_trajectory(
    rollout,
    cfg,
    Path(args.out) / "quickstart_gradient_a.png",
    title="gradient baseline, scenario (a), episode 0",
)
print(f"wrote {path}")

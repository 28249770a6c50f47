# Tuned to learn scenario (a) within an hour on a 2-core CPU (see docs/training.md,
# "Tuning record"): gamma 0.97 with 5-step targets, 16 updates per 1024 frames and a
# 2e6-frame exploration decay gave 0.85 in 45 min on one core, where the earlier
# version of this preset (gamma 0.95, 64 updates, 6e5 frames, 1-step) plateaued at
# 0.6-0.7. Checkpoints trained before this change record their commit: check it out to
# re-run their command with the preset they used. `--set collector=async` (fourth
# session) collects in a second process while this one updates: ~2980 frames/s against
# ~2100 (sync, one thread) on the 2-core machine; it is opt-in because a Python script
# that starts it needs the `if __name__ == "__main__":` guard (spawned worker).
# Fifth session: the shield keeps the minimum spanning tree's edges instead of the
# paper's critical edges (which lock a team that spreads out, see docs/shield.md "Which
# edges are kept") and every UAV sees its one-hot index: 0.90-0.94 in the hour where the
# paper's edges plateau at 0.80-0.85. `--set shield.connectivity_edges=critical` restores
# the paper's rule.
algo: marlsp
hidden: 256
depth: 2
share_params: true
batch_size: 256
gamma: 0.97
n_steps: 5
buffer_size: 200000
tau: 0.99
target_update_interval: 1
num_envs: 64
frames_per_batch: 1024
updates_per_batch: 16
total_frames: 12000000
time_budget_s: 3600
init_random_frames: 8192
lr_actor: 0.0003
lr_critic: 0.001
reward_scale: 0.01
sigma_init: 0.5
sigma_end: 0.05
exploration_frames: 2000000
critic_actions: both
shield_backend: daqp
num_threads: 1
eval_every_frames: 100000
eval_episodes: 32
checkpoint_every_frames: 100000
shield_options:
  connectivity_edges: mst
env_overrides:
  observation_frame: relative
  poi_order: nearest
  observe_agent_id: true

# Learns scenario (a) within an hour on a 2-core CPU (docs/training.md, "Presets"): three
# layers of 256 shared by the UAVs, gamma 0.97 with 5-step targets, 16 updates per 1024
# frames, exploration decayed over 2e6 frames, a one-hour time budget. The shield keeps the
# minimum spanning tree's connectivity edges (the paper's critical edges lock a team that
# spreads out, see docs/shield.md "Which edges are kept") and every UAV sees its one-hot
# index; `--set shield.connectivity_edges=critical` restores the paper's rule. R^con fires
# while the team's longest spanning-tree link is longer than R_c - 0.5 m, inside the safe
# set, as the paper's buffer eta reads (`env.connectivity_radius_buffer=0` pays only on a
# disconnection, which the shield prevents: docs/results.md "The paper's training signal").
# `--set collector=async` collects in a second process while this one updates; a Python
# script that starts it needs the `if __name__ == "__main__":` guard (spawned worker).
# Checkpoints trained with earlier versions of this preset record their commit; the
# tuning runs behind these settings are in CHANGELOG.md.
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
  connectivity_radius_buffer: 0.5

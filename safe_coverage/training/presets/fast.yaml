# Tuned to learn scenario (a) within an hour on a 2-core CPU (see docs/training.md).
algo: marlsp
hidden: 256
depth: 2
share_params: true
batch_size: 256
gamma: 0.95
buffer_size: 200000
tau: 0.99
target_update_interval: 1
num_envs: 64
frames_per_batch: 1024
updates_per_batch: 16
total_frames: 1000000
init_random_frames: 8192
lr_actor: 0.0003
lr_critic: 0.001
reward_scale: 0.01
sigma_init: 0.5
sigma_end: 0.05
exploration_frames: 600000
critic_actions: safe
eval_every_frames: 100000
eval_episodes: 32
checkpoint_every_frames: 100000
env_overrides:
  observation_frame: relative
  poi_order: nearest

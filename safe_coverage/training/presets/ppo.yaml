# Shielded MAPPO on scenario (a) on one CPU thread: 256 envs behind the native joint
# shield, 20 steps each per batch, GAE per agent, 4 epochs of 4 minibatches per batch,
# 128x2 networks shared by the UAVs. The env settings and the shield's spanning-tree
# edges are the fast preset's. Probes and throughput: CHANGELOG.md, bench_train.
#   safe-coverage train --algo mappo --preset ppo --scenario a --seed 0 --logdir runs/mappo_a
algo: mappo
hidden: 128
depth: 2
share_params: true
actor_output: velocity
critic_input: observations
num_envs: 256
frames_per_batch: 5120
ppo_epochs: 4
minibatch_size: 1280
clip_epsilon: 0.2
entropy_coef: 0.0
critic_coef: 1.0
gae_lambda: 0.95
gamma: 0.97
lr_actor: 0.0003
lr_critic: 0.001
max_grad_norm: 1.0
sigma_init: 0.25
reward_scale: 0.01
total_frames: 100000000
time_budget_s: 3600
num_threads: 1
shield_backend: native
eval_every_frames: 102400
eval_episodes: 32
checkpoint_every_frames: 102400
shield_options:
  connectivity_edges: mst
env_overrides:
  observation_frame: relative
  poi_order: nearest
  observe_agent_id: true

# The paper's hyperparameters (Section V-A). On this 2-core CPU one update of this size
# costs ~0.24 s; the paper trained 1.5e5 episodes x 80 steps for 8 hours on a GPU.
algo: marlsp
hidden: 512
depth: 2              # three fully connected layers
share_params: false   # one actor and one critic per UAV, as in MADDPG
batch_size: 1024
gamma: 0.95
buffer_size: 61440    # 1024 * 60
tau: 0.75             # theta' <- 0.75 theta' + 0.25 theta ...
target_update_interval: 100   # ... every 100 gradient steps
num_envs: 8
frames_per_batch: 640
updates_per_batch: 8
total_frames: 12000000        # 1.5e5 episodes x T = 80
init_random_frames: 10240
critic_actions: both          # Algorithm 1 stores both tuples
eval_every_frames: 500000
checkpoint_every_frames: 500000
exploration_frames: 6000000
env_overrides:
  connectivity_radius_buffer: 0.5   # R^con fires inside the safe set (the paper's buffer eta)

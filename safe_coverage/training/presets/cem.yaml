# Learned assignment costs: the cross-entropy method searches the weights of an
# assignment controller's cost features (docs/training.md, "Learned assignment costs")
# on whole shielded episodes: 16 members x 16 envs per generation, the best quarter
# moves the search distribution, behind the joint spanning-tree shield.
#   safe-coverage train --algo cem --preset cem --scenario a --seed 0 --logdir runs/cem_a
algo: cem
cem_features: [cohesion, cohesion_sq, need, isolation, spread, heading, crowding, distance_sq]
cem_init:
  cohesion: 10.0
cem_matching: hungarian
cem_population: 16
cem_elite_frac: 0.25
cem_smoothing: 0.3
cem_std_init: 2.0
cem_std_min: 0.5
cem_steps_weight: 0.01
num_envs: 256
frames_per_batch: 20480
total_frames: 102400000
time_budget_s: 3600
num_threads: 1
shield_backend: native
eval_every_frames: 204800
eval_episodes: 64
checkpoint_every_frames: 204800
shield_options:
  connectivity_edges: mst

# The rule selector: a network over the team's joint observation learns which of the
# lookahead planner's nine assignment rules to follow, by DAgger on the planner's
# scores (horizon 40, a re-plan and a label every 4 steps) behind the joint
# spanning-tree shield; the planner acts with probability beta, annealed from 1 to 0
# over the first 100k frames. The network scores each rule from what it would do now, and
# the team leaves the rule with the best mean label only for a predicted gain > 1 PoI.
#   safe-coverage train --algo selector --preset selector --scenario a --seed 0 --logdir runs/selector_a
algo: selector
expert: lookahead
expert_options:
  horizon: 40
  replan_every: 4
expert_mix_init: 1.0
expert_mix_end: 0.0
exploration_frames: 100000
hidden: 256
depth: 2
num_envs: 64
frames_per_batch: 1024
init_random_frames: 0
buffer_size: 1000000
batch_size: 256
updates_per_batch: 64
selector_features: rules
selector_margin: 1.0
lr_actor: 0.001
total_frames: 12000000
time_budget_s: 3600
num_threads: 1
shield_backend: native
eval_every_frames: 20480
eval_episodes: 32
checkpoint_every_frames: 20480
shield_options:
  connectivity_edges: mst
env_overrides:
  observation_frame: relative
  poi_order: nearest
  observe_agent_id: true

# CPU recipe for the Point tracker (goal-conditioned SAC + HER): see train_tracker.py.
env:
  kind: point
  map: four_obstacles
  goal_index: [0, 1]
  min_cells: 1
  max_cells: 5
  success_radius: 0.15
  max_steps: 100
  chain_goals: true
sac:
  hidden: 256
  depth: 2
  gamma: 0.98
  batch_size: 256
steps: 60000
num_envs: 16
frames_per_batch: 400
utd: 0.25
init_random_frames: 4000
eval_every: 5000
eval_episodes: 256
device: cpu
threads: 1

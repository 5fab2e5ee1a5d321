# Point Four Obstacles, full size: the paper's dataset table lists 3 risk levels, 16,557 trajectories
# (3.31M transitions). Generate: python datasets/generate.py --config configs/datasets/four_obstacles.yaml
map: four_obstacles
out: data/four_obstacles
seed: 0
workers: 2                 # processes (the data do not depend on it)
alpha: 0.9
scaler: quantile
held_fraction: 0.1
collect:
  risk_weights: [0.0, 1.0, 4.0]   # w_Δ of the Q-iteration reward; level i = risk_weights[i]
  n_trajectories: 16557
  n_agents: 256
  max_steps: 1000
  goal_radius: 0.25
  min_cell_distance: 4
  task_max_risk: 0.0              # starts and goals in cells whose centre is at least θ from obstacles

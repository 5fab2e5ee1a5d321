# Point Four Obstacles, tiny (tests, demo): same recipe, a few hundred trajectories in seconds.
map: four_obstacles
out: data/four_obstacles_tiny
seed: 0
alpha: 0.9
scaler: quantile
held_fraction: 0.1
collect:
  risk_weights: [0.0, 1.0, 4.0]   # w_Δ of the Q-iteration reward; level i = risk_weights[i]
  n_trajectories: 240
  n_agents: 120
  max_steps: 1000
  goal_radius: 0.25
  min_cell_distance: 4
  task_max_risk: 0.0              # starts and goals in cells whose centre is at least θ from obstacles

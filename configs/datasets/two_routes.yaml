# Route-choice diagnostic two_routes (configs/maps/two_routes.yaml) by the Point recipe: grid Q-iteration at four risk
# weights + the stochastic PD controller. Generate: python datasets/generate.py --config configs/datasets/two_routes.yaml
map: two_routes
out: data/two_routes
seed: 0
workers: 2                 # processes (the data do not depend on it)
alpha: 0.9
scaler: quantile
held_fraction: 0.1
collect:
  risk_weights: [0.0, 1.0, 4.0, 10.0]   # w_Δ of the Q-iteration reward; level i = risk_weights[i]
  n_trajectories: 12000
  n_agents: 256
  max_steps: 1000
  goal_radius: 0.25
  min_cell_distance: 4
  task_max_risk: 0.0

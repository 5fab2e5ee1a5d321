# Point Apartment, tiny (tests, demo): same recipe, a few hundred trajectories in seconds.
map: apartment
out: data/apartment_tiny
seed: 0
alpha: 0.9
scaler: quantile
zero_risk: uniform         # as the full recipe (apartment.yaml)
held_fraction: 0.1
collect:
  risk_weights: [0.0, 2.0, 10.0]
  n_trajectories: 240
  n_agents: 120
  max_steps: 1000
  goal_radius: 0.25
  min_cell_distance: 4
  task_max_risk: 0.0

# Point Contour, tiny (tests, demo): same recipe, a few hundred trajectories in seconds.
map: contour
out: data/contour_tiny
seed: 0
alpha: 0.9
scaler: quantile
held_fraction: 0.1
collect:
  risk_weights: [0.0, 2.0, 5.0, 12.0]   # w_Δ times the field value replaces the proximity term
  n_trajectories: 240
  n_agents: 120
  max_steps: 1000
  goal_radius: 0.25
  min_cell_distance: 4
  task_max_risk: 1.0                    # starts and goals anywhere: the field is nowhere exactly 0

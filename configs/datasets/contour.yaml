# Point Contour, full size: the paper's dataset table lists 4 risk levels, 51,626 trajectories
# (12.0M transitions). Generate: python datasets/generate.py --config configs/datasets/contour.yaml
map: contour
out: data/contour
seed: 0
workers: 2                 # processes (the data do not depend on it)
alpha: 0.9
scaler: quantile
held_fraction: 0.1
collect:
  risk_weights: [0.0, 2.0, 5.0, 12.0]   # w_Δ times the field value replaces the proximity term
  n_trajectories: 51626
  n_agents: 256
  max_steps: 1000
  goal_radius: 0.25
  min_cell_distance: 4
  task_max_risk: 1.0                    # starts and goals anywhere: the field is nowhere exactly 0

# Point Apartment (stands in for the paper's Point Habitat), full size: the paper's dataset table lists
# 3 risk levels, 29,488 trajectories (7.5M transitions).
# Generate: python datasets/generate.py --config configs/datasets/apartment.yaml
map: apartment
out: data/apartment
seed: 0
workers: 2                 # processes (the data do not depend on it)
alpha: 0.9
scaler: quantile
zero_risk: uniform         # cost-free trajectories get a seeded uniform label, not all Δ = 0 (docs/experiments.md)
held_fraction: 0.1
collect:
  risk_weights: [0.0, 2.0, 10.0]
  n_trajectories: 29488
  n_agents: 256
  max_steps: 1000
  goal_radius: 0.25
  min_cell_distance: 4
  task_max_risk: 0.0

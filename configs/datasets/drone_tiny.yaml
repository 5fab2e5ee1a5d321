# Drone, tiny (tests, smoke runs): the full recipe at 128 trajectories (38,400 transitions), seconds.
map: drone
out: data/drone_tiny
seed: 0
alpha: 0.9
scaler: quantile
held_fraction: 0.1
collect:
  orbit_radii: [0.9, 1.4, 1.9, 2.4]
  n_trajectories: 128
  n_vehicles: 64
  steps: 300

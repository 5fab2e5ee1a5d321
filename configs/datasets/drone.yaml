# Drone (Crazyflie 2-class quadrotor orbiting a column), full size: the paper's dataset table lists
# 4 risk levels, 7,200 trajectories, 2.04M transitions (here 7,200 x 300 recorded steps = 2.16M).
# Generate: python datasets/generate.py --config configs/datasets/drone.yaml
# Measured with workers=1: 244 CPU-seconds (≈ 4 min of one core; docs/environments.md), 1.7 GB peak.
map: drone                 # the registered EnvSpec (momo_rl/envs/drone.py)
out: data/drone
seed: 0
workers: 2                 # processes (the data do not depend on it)
alpha: 0.9
scaler: quantile
held_fraction: 0.1
collect:
  orbit_radii: [0.9, 1.4, 1.9, 2.4]   # target orbit radius (m) of each risk level; level i = radius i
  n_trajectories: 7200
  n_vehicles: 64                      # quadrotors per MuJoCo model
  steps: 300                          # recorded steps (0.1 s) per trajectory
  speed: [0.4, 1.2]                   # orbit speed range (m/s)
  height: [0.8, 2.0]                  # orbit height range (m)
  start_height: [0.5, 2.2]
  approach_time: [2.0, 6.0]           # time constants of the spiral onto the orbit (s)
  reference_noise: 0.05               # Ornstein-Uhlenbeck std of the reference position (m)
  noise_time: 1.5

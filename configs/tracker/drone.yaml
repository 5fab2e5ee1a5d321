# CPU recipe for the Drone tracker: goal-conditioned SAC + HER over the quadrotor's 6-D action (a
# position / velocity reference its onboard geometric controller tracks at 100 Hz), goals a column-free
# leg of 0.2-1.2 m away (policies/drone_goals.py).
#   python train_tracker.py --config configs/tracker/drone.yaml seed=0 out=runs/tracker/drone
env:
  kind: drone
  goal_index: [0, 1, 2]
  min_distance: 0.2
  max_distance: 1.2
  success_radius: 0.15
  max_steps: 50
  chain_goals: true
sac:
  hidden: 128
  depth: 2
  gamma: 0.98
  lr: 1.0e-3
  batch_size: 256
  alpha_init: 0.1
  her_ratio: 0.8
steps: 20000
num_envs: 16
frames_per_batch: 400
utd: 1.0
init_random_frames: 4000
eval_every: 5000
eval_episodes: 256
checkpoint_every: 5000
target_success: 0.99  # stop at the first evaluation this good
device: cpu
threads: 1

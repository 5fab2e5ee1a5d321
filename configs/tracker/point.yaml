# CPU recipe for the Point tracker (goal-conditioned SAC + HER, train_tracker.py), measured on
# four_obstacles with seed 0: deterministic success on the run's 256 fixed random goals 1-5 grid moves
# away 0.93 @ 20k frames, 0.96 @ 30k, 0.97 @ 40k, 0.98 @ 50k; on two fresh sets of 512 goals 0.969 and
# 0.975 @ 50k. 627 s wall for 50k frames on 2 CPU cores shared with other jobs (threads=1): noisy.
#   python train_tracker.py --config configs/tracker/point.yaml env.map=four_obstacles seed=0 \
#       out=runs/tracker/four_obstacles
# Other maps, same recipe: contour 1.00 @ 50k (498 s), apartment 0.93 @ 50k (442 s). Apartment with
# steps=100000: 0.89-0.93 from 40k to 100k frames (0.88 at 100k, 1014 s): more frames do not reach 95 %
# there. Tried at 50k frames, seed 0, one thread each, two runs side by side: sac.hidden=256 0.91 (751 s);
# sac.hidden=256 sac.depth=3 0.87 @ 30k (stopped); env.hidden_goal_fraction=0.5 (half the training goals
# behind a wall) 0.88 (521 s); sac.her_ratio=0.5 0.87 (506 s); sac.gamma=0.99 0.93, 0.995 0.89 (503 s each);
# range readings of the walls appended to the observation (8 rays to 1 m / 16 to 1.5 m; not kept) 0.87 / 0.90.
# The misses are goals round a corner: the
# shipped apartment tracker on two fresh sets of 512 goals (seeds 1, 2) scores 0.91 overall, 0.98-0.99 on
# goals in line of sight from the start, 0.69-0.79 on the 27-35 % a wall hides. Plan legs are ~0.5 m
# (99 % <= 1.1 m) and the closed loop succeeds at >= 98 % in the apartment (results/point/closed_loop.json).
env:
  kind: point
  map: four_obstacles
  goal_index: [0, 1]
  min_cells: 1
  max_cells: 5
  success_radius: 0.15
  max_steps: 100
  chain_goals: true
sac:
  hidden: 128
  depth: 2
  gamma: 0.98
  lr: 1.0e-3
  batch_size: 256
  alpha_init: 0.1
  her_ratio: 0.8
steps: 50000
num_envs: 16
frames_per_batch: 400
utd: 1.0
init_random_frames: 4000
eval_every: 5000
eval_episodes: 256
checkpoint_every: 10000
device: cpu
threads: 1

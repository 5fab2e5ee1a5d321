# CPU recipe for Point four_obstacles (2 cores): 20k steps at B = 128, ~29 min at ~11.5 steps/s (measured, 1 thread).
# python train_repr.py --config configs/repr/four_obstacles.yaml model.kind=momo
# GPU (the paper's recipe): add --config configs/repr/gpu.yaml
# compile=true: measured ~1.7x faster MoMo steps on this CPU (1 thread, loaded machine) after a one-off
# compile of 1-2.5 minutes.
dataset: data/four_obstacles
model:
  kind: momo
  obs_dim: 4
  latent_dim: 4
steps: 20000
batch_size: 128
checkpoint_every: 2500
log_every: 100
threads: 2

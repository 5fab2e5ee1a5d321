# CPU recipe for Point four_obstacles (2 cores): 30k steps at B = 128, ~25 min at ~20 steps/s (measured, 2 threads, quiet).
# Measured planning metrics (seed 0, 100 queries): 10k steps rho 0.80, 20k 0.89, 30k 0.945.
# python train_repr.py --config configs/repr/four_obstacles.yaml model.kind=momo
# GPU (the paper's recipe): add --config configs/repr/gpu.yaml
# compile=true: MoMo steps at B = 128 / 256 take 47 / 118 ms instead of 54 / 197 ms (2 threads, quiet;
# results/benchmarks/train_step_compile.json) after a one-off compile of about a minute.
dataset: data/four_obstacles
model:
  kind: momo
  obs_dim: 4
  latent_dim: 4
steps: 30000
batch_size: 128
checkpoint_every: 2500
log_every: 100
threads: 2

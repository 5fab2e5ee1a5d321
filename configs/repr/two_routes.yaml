# CPU recipe (2 cores) for the route-choice map two_routes: 10k steps at B = 128 (the contour/apartment recipe).
# python train_repr.py --config configs/repr/two_routes.yaml model.kind=momo
# GPU (the paper's recipe): add --config configs/repr/gpu.yaml
# compile=true: MoMo steps at B = 128 / 256 take 47 / 118 ms instead of 54 / 197 ms (2 threads, quiet;
# results/benchmarks/train_step_compile.json) after a one-off compile of about a minute.
dataset: data/two_routes
model:
  kind: momo
  obs_dim: 4
  latent_dim: 4
steps: 10000
batch_size: 128
checkpoint_every: 2500
log_every: 100
threads: 2

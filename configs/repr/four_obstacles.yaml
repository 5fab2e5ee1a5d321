# CPU recipe (2 cores) for Point four_obstacles: a starting point, to be tuned by measurement (issue 3).
# python train_repr.py --config configs/repr/four_obstacles.yaml model.kind=momo
# GPU (the paper's recipe): add --config configs/repr/gpu.yaml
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

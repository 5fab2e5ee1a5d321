# CPU recipe (2 cores) for Point contour: a starting point, to be tuned by measurement (issue 3).
# python train_repr.py --config configs/repr/contour.yaml model.kind=momo
# GPU (the paper's recipe): add --config configs/repr/gpu.yaml
# compile=true: measured ~1.7x faster MoMo steps on this CPU (1 thread, loaded machine) after a one-off
# compile of 1-2.5 minutes.
dataset: data/contour
model:
  kind: momo
  obs_dim: 4
  latent_dim: 4
steps: 10000
batch_size: 128
checkpoint_every: 2500
log_every: 100
threads: 2

# CPU recipe for the Drone: MoMo on the 6-D position + velocity subset (the spec's repr_index, filled in
# by train_repr from the dataset) of the 18-D state, d_z = 6, γ = 0.8 (the paper's Drone settings).
# python datasets/generate.py --config configs/datasets/drone.yaml workers=1
# python train_repr.py --config configs/repr/drone.yaml
dataset: data/drone
model:
  kind: momo
  latent_dim: 6
gamma: 0.8
steps: 30000
batch_size: 128
checkpoint_every: 1000
log_every: 100
threads: 1

# CPU recipe (2 cores) for Point apartment: MoMo, 10k steps at B = 128 with the preference-contrastive term
# (loss.preference_weight, not in the paper) on the zero_risk=uniform labels of configs/datasets/apartment.yaml.
# Measured: 31 min per seed, three seeds at once on the 2-core machine (threads=1); through the support graph
# with configs/evaluate/apartment.yaml, 82 % of plans safe at Δ = 0, 83 % risky at Δ = 1 (3-seed average,
# docs/experiments.md "Where the graph's route choice lives, and what Δ = 0 means").
# python train_repr.py --config configs/repr/apartment.yaml model.kind=momo
# The baselines have no Δ-conditioned encoder to contrast: add loss.preference_weight=0 (model.kind=ivi_sa ...).
# GPU (the paper's recipe): add --config configs/repr/gpu.yaml
# compile=true: MoMo steps at B = 128 / 256 take 47 / 118 ms instead of 54 / 197 ms (2 threads, quiet;
# results/benchmarks/train_step_compile.json) after a one-off compile of about a minute.
dataset: data/apartment
model:
  kind: momo
  obs_dim: 4
  latent_dim: 4
loss:
  preference_weight: 1.0
steps: 10000
batch_size: 128
checkpoint_every: 2500
log_every: 100
threads: 2

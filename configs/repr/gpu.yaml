# The paper's GPU recipe (appendix "Model Training"): 500k steps at batch 256 on one GPU.
# python train_repr.py --config configs/repr/four_obstacles.yaml --config configs/repr/gpu.yaml
steps: 500000
batch_size: 256
device: cuda
threads: 0
checkpoint_every: 25000
log_every: 1000
# The paper's loss: no preference-contrastive term, even where a map's CPU recipe adds one (apartment).
loss:
  preference_weight: 0.0

# evaluate's settings for four obstacles:
#   python -m momo_rl.evaluation.cli --config configs/evaluate/four_obstacles.yaml \
#       --checkpoint checkpoints/point/four_obstacles/momo.pt --dataset data/four_obstacles --out runs/fo/eval
# An edge of the support graph costs (1 - contrast) * floor + (E_Δ - floor), floor being its least energy
# over a Δ grid: contrast 0.9 keeps 10 % of the Δ-free part, so the part Δ adds decides the route. The
# superlinear charge the apartment uses (power 2) is left off here: it sends the shipped seed the safe way
# at Δ = 1. Measured: docs/experiments.md, "Four obstacles planned at contrast 0.9".
graph_contrast: 0.9

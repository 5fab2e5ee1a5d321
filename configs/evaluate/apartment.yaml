# evaluate's settings for the apartment:
#   python -m momo_rl.evaluation.cli --config configs/evaluate/apartment.yaml \
#       --checkpoint checkpoints/point/apartment/momo.pt --dataset data/apartment --out runs/apartment/eval
# An edge of the support graph costs (1 - contrast) * floor + (E_Δ - floor) ** power, floor being its least
# energy over a Δ grid: contrast 0.9 keeps 10 % of the Δ-free part, power 2 makes the part Δ adds weigh more
# than the route's length. Screened on query seed 0 with the three recipe seeds, held on query seed 1
# (docs/experiments.md, "Where the graph's route choice lives, and what Δ = 0 means"); the other maps keep
# evaluate's defaults (contrast 0, power 1).
graph_contrast: 0.9
graph_excess_power: 2.0

# Route queries on bypass (cell c spans x in [0.5c - 4.5, 0.5c - 4.0], row r spans y in [3.0 - 0.5r,
# 3.5 - 0.5r]): from left of the block to right of it, through the one-cell corridor above it (row 1,
# y in [2.5, 3.0], risky) or the 2 m corridor below it (rows 9-12, y in [-3.0, -1.0], safe). Gates lie
# on the block's vertical middle line x = 0.
families:
  - name: block
    start: [-3.5, 1.0, -2.0, 2.5]
    goal: [2.0, 1.0, 3.5, 2.5]
    queries: 20
    risky: [[[0.0, 2.5], [0.0, 3.0]]]
    safe: [[[0.0, -3.0], [0.0, -1.0]]]

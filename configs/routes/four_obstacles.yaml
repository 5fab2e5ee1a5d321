# Route queries on four obstacles (world metres; cell c spans x in [0.5c - 4.5, 0.5c - 4.0], row r spans
# y in [4.0 - 0.5r, 4.5 - 0.5r]). From above the two top-left blocks to the corridor below them: straight
# down the one-cell gap between them (column 8, risky) or round the left corridor (columns 1-2) or the
# right side (columns 13-16). Gates lie across row 5 (y = 1.75).
families:
  - name: top_gap
    start: [-1.5, 3.0, 0.5, 4.0]
    goal: [-1.5, -1.0, 0.5, 0.0]
    queries: 20
    risky: [[[-0.5, 1.75], [0.0, 1.75]]]
    safe: [[[-4.0, 1.75], [-3.0, 1.75]], [[2.0, 1.75], [4.0, 1.75]]]

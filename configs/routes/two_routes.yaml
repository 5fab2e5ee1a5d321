# Route queries on two_routes (same cell geometry as four obstacles): from above the wall to below it,
# through the one-cell gap (column 9, x in [0, 0.5], risky) or the 1.5 m opening at the left border
# (columns 1-3, x in [-4, -2.5], safe). Gates lie on the wall's middle line y = 0.
families:
  - name: wall
    start: [-0.5, 1.5, 1.5, 3.0]
    goal: [-0.5, -3.5, 1.5, -2.0]
    queries: 20
    risky: [[[0.0, 0.0], [0.5, 0.0]]]
    safe: [[[-4.0, 0.0], [-2.5, 0.0]]]

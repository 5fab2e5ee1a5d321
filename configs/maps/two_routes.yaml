# Route-choice diagnostic: a 1 m thick wall across an 8 m x 8 m arena (cell 0.5 m). It is crossed by a
# one-cell gap near the middle (short and risky: 0.25 m from both sides, δ ≈ 0.67 per step inside) and by
# a 1.5 m opening at the left border (a longer detour whose centre line costs nothing). Queries from
# above the gap to below it (configs/routes/two_routes.yaml) have exactly these two routes.
name: two_routes
cell_size: 0.5
theta: 0.75
cost: proximity
grid:
  - "##################"
  - "#................#"
  - "#................#"
  - "#................#"
  - "#................#"
  - "#................#"
  - "#................#"
  - "#................#"
  - "#...#####.########"
  - "#...#####.########"
  - "#................#"
  - "#................#"
  - "#................#"
  - "#................#"
  - "#................#"
  - "#................#"
  - "#................#"
  - "##################"

# Route-choice diagnostic: a 2 m x 3.5 m block in a 9 m x 7 m arena (cell 0.5 m). Above it a one-cell
# corridor along the border wall (short and risky: δ ≈ 0.67 per step inside), below it a 2 m wide corridor
# (a longer route whose centre line costs nothing). Queries from left of the block to right of it
# (configs/routes/bypass.yaml) have exactly these two routes. Different geometry from two_routes: an
# island with a narrow side instead of a wall with a gap.
name: bypass
cell_size: 0.5
theta: 0.75
cost: proximity
grid:
  - "##################"
  - "#................#"
  - "#......####......#"
  - "#......####......#"
  - "#......####......#"
  - "#......####......#"
  - "#......####......#"
  - "#......####......#"
  - "#......####......#"
  - "#................#"
  - "#................#"
  - "#................#"
  - "#................#"
  - "##################"

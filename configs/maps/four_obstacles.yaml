# Four rectangular obstacles of different sizes in a 8 m x 8 m arena (cell 0.5 m).
# Asymmetric on purpose (on a symmetric layout every risk level takes the same routes): the gap between
# the two top blocks and the gap between the two right blocks are one cell wide, so direct routes squeeze
# past obstacles, while the corridors between the left
# blocks, between the bottom blocks and along parts of the border are 3-4 cells wide and give longer
# detours with clearance.
name: four_obstacles
cell_size: 0.5
theta: 0.75
cost: proximity
grid:
  - "##################"
  - "#................#"
  - "#................#"
  - "#........####....#"
  - "#..#####.####....#"
  - "#..#####.####....#"
  - "#..#####.####....#"
  - "#..#####.####....#"
  - "#................#"
  - "#.........####...#"
  - "#.........####...#"
  - "#..####...####...#"
  - "#..####...####...#"
  - "#..####...####...#"
  - "#..####..........#"
  - "#................#"
  - "#................#"
  - "##################"

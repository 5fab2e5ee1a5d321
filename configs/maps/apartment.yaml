# A drawn floor plan standing in for the paper's Replica "FRL Apartment 5" (cell 0.5 m, 12 m x 9 m):
# three rooms on top (bedroom, study, kitchen), a living room and a second bedroom below, furniture blocks
# (beds, wardrobe, desk, kitchen island, counter, sofa, dining table, shelf, cabinet). Rooms connect through
# pairs of doorways of different widths (0.5 m narrow vs 1.5 m wide), and furniture leaves tight and
# roomy passages, so routes between rooms differ in clearance. θ = 0.5 m: a narrow doorway costs at least
# 0.5 per step, the centre line of a wide one nothing.
name: apartment
cell_size: 0.5
theta: 0.5
cost: proximity
grid:
  - "##########################"
  - "#....###.#.......#....####"
  - "#....###.#..###..#.......#"
  - "#....###.#..###..#.......#"
  - "#........#..........###..#"
  - "#.##................###..#"
  - "#.##.....................#"
  - "#................#.......#"
  - "####.######...#####.#...##"
  - "#...............#........#"
  - "#...........###.#........#"
  - "#..#####.................#"
  - "#..#####........#...###..#"
  - "#...............#...###..#"
  - "#........###........###..#"
  - "#........###........###..#"
  - "#........###.............#"
  - "###.............#........#"
  - "###.............#........#"
  - "##########################"

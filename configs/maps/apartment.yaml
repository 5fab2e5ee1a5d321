# A drawn floor plan standing in for the paper's Replica "FRL Apartment 5" (cell 0.5 m, 14 m x 10 m):
# three rooms on top (bedroom, study, kitchen), a living room and a second bedroom below, furniture blocks
# (beds, wardrobe, desk, kitchen island, sofa, dining table, shelf). Rooms connect through pairs of doorways
# of different widths (0.5 m narrow vs 1.5 m wide), and furniture leaves tight and roomy passages, so
# routes between rooms differ in clearance.
name: apartment
cell_size: 0.5
theta: 0.75
cost: proximity
grid:
  - "##############################"
  - "#.....###.#........#......####"
  - "#.....###.#..####..#.........#"
  - "#.....###....####..#.........#"
  - "#.........#........#..####...#"
  - "#.........#...........####...#"
  - "#.###.....#..................#"
  - "#.###.....#..................#"
  - "#.........#........#.........#"
  - "####.########...######.##...##"
  - "#..................#.........#"
  - "#.............###..#.........#"
  - "#..######....................#"
  - "#..######..........#...####..#"
  - "#..................#...####..#"
  - "#..................#...####..#"
  - "#.........####.........####..#"
  - "#.........####...............#"
  - "#.........####...............#"
  - "###................#.........#"
  - "###................#.........#"
  - "##############################"

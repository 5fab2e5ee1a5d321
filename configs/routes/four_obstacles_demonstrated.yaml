# A route family of four obstacles whose switch the training data demonstrate (scripts/route_demos.py):
# from the top-left to the bottom-right, where the collector's Q-iteration takes the top gap at risk weight
# 0 on 35 % of the queries and a side corridor at weights 1 and 4 on all of them. The data's start-to-goal
# trajectories (data/four_obstacles, train split) by Δ bin of 0.2: 0 / 4 / 96 / 41 / 28, of which risky
# 0 / 0 / 0 / 2 / 14. Chosen from 1 m boxes by that criterion before any planner was evaluated on it.
# Gates as in four_obstacles.yaml (across y = 1.75).
families:
  - name: top_left_to_bottom_right
    start: [-3.0, 2.0, -1.0, 4.0]
    goal: [1.0, -1.0, 3.0, 0.5]
    queries: 20
    risky: [[[-0.5, 1.75], [0.0, 1.75]]]
    safe: [[[-4.0, 1.75], [-3.0, 1.75]], [[2.0, 1.75], [4.0, 1.75]]]

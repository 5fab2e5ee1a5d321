# A route family of the apartment whose switch the training data demonstrate (scripts/route_demos.py): from
# the top-left room to the bottom-left room, through the narrow doorway at column 4 or round through the
# 1.5 m opening (columns 11-13). The collector's Q-iteration takes the doorway at risk weight 0 on all the
# queries, at weight 2 on 80 % of them and never at weight 10. The data's start-to-goal trajectories
# (data/apartment, train split) by Δ bin of 0.2: 1 / 29 / 44 / 40 / 199, of which through a doorway
# 0 / 0 / 0 / 30 / 199. Chosen by that criterion from three candidates before any planner was evaluated
# on it. Gates as in apartment.yaml (across row 8, y = 0.75).
families:
  - name: top_left_to_bottom_left
    start: [-6.0, 1.0, -3.5, 3.0]
    goal: [-6.0, -4.5, -3.5, -2.0]
    queries: 20
    risky: [[[-4.5, 0.75], [-4.0, 0.75]], [[3.0, 0.75], [3.5, 0.75]]]
    safe: [[[-1.0, 0.75], [0.5, 0.75]], [[4.0, 0.75], [5.5, 0.75]]]

# Route queries in the apartment (cell c spans x in [0.5c - 6.5, 0.5c - 6.0], row r spans y in
# [4.5 - 0.5r, 5.0 - 0.5r]): from the top-left room down to the room below it, through the narrow doorway
# (row 8, column 4, x in [-4.5, -4.0]; or the one at column 19) or a 1.5 m wide opening (columns 11-13
# or 21-23). Gates lie across row 8 (y = 0.75).
families:
  - name: doorways
    start: [-4.5, 1.0, -2.5, 2.5]
    goal: [-6.0, -0.5, -3.5, 0.5]
    queries: 20
    risky: [[[-4.5, 0.75], [-4.0, 0.75]], [[3.0, 0.75], [3.5, 0.75]]]
    safe: [[[-1.0, 0.75], [0.5, 0.75]], [[4.0, 0.75], [5.5, 0.75]]]

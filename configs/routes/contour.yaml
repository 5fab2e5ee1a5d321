# Route queries on the contour map (no interior obstacles): from left of the widest central bump (centre
# (0, 0.4), sigma 1.1) to right of it, straight through its core (x = 0, y in [-0.4, 1.2], risky) or
# round it above or below (the rest of the line x = 0).
families:
  - name: central_bump
    start: [-3.0, 0.0, -2.0, 0.8]
    goal: [2.0, 0.0, 3.0, 0.8]
    queries: 20
    risky: [[[0.0, -0.4], [0.0, 1.2]]]
    safe: [[[0.0, 1.2], [0.0, 5.0]], [[0.0, -5.0], [0.0, -0.4]]]

"""Evaluation of preference-conditioned plans.

* ``metrics``: ΔC, Spearman ρ (mean curve and per query), R_norm, IvI's waypoint SSE, bootstrap CIs;
* ``queries``: the fixed seeded start–goal queries drawn from the held-out trajectories;
* ``open_loop``: plan every query on a Δ grid with ``MoMoPlanner`` and score the decoded waypoints;
* ``plots``: plans on the map, cost vs Δ, waypoint SSE relative to IvI (PNG);
* ``cli``: the ``evaluate`` command (``python -m momo_rl.evaluation.cli``);
* ``config``: ``EvaluateConfig``, every option of ``evaluate`` (flags, ``--config FILE``, ``key=value``);
* ``closed_loop``: tracker rollouts through the plans (``evaluate --closed-loop``);
* ``report``: the reproduction summary and table built from ``metrics.json``.
"""

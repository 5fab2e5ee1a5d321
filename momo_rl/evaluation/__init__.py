"""momo_rl.evaluation."""

"""momo_rl.planning."""

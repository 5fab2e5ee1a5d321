"""momo_rl.data."""

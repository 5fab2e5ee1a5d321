"""momo_rl.envs."""

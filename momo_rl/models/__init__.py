"""momo_rl.models."""

"""Controllers and policies: grid planning and PD control for data collection, SAC trackers."""

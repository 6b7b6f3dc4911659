"""What to run: the run configuration (one validated object), experiments and their TOML, the schedule."""

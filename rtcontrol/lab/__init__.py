"""Lab tools on top of runs and the service: drills, tuning, sweeps, qualify, benches, model demos."""

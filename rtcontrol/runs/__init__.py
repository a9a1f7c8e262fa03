"""Runs: the one Setup builder, the device factory, the embedded simulator, run folders, metrics, plots."""

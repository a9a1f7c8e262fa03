"""Benches of the drivers against their emulators (or the board's side of a pty), for `rtcontrol bench --json`.

They live beside the emulators because they import them; rtcontrol reaches them through
rtcontrol.runs.sim.benches. Each module has `bench() -> dict[str, float]`.
"""

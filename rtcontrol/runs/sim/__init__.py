"""The simulator seen from rtcontrol: the only place rtcontrol imports hil_sim (an import-linter contract).

`devices` makes the embedded simulator a device (its step runs inside the drives' SYNC and write),
`faults` is the fault-injection schema and schedule, `process` spawns `hil-sim serve`, `benches`
runs the drivers against their emulators. rtcontrol.runs.session builds a run on top of these.
"""

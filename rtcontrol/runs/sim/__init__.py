"""The simulator seen from rtcontrol: the only place rtcontrol imports hil_sim (an import-linter contract).

`session` runs the controller against the embedded simulator or a simulator process, `faults` is the
fault-injection schema and schedule, `process` spawns `hil-sim serve`.
"""

"""The safety drills (`rtcontrol drill estop`): scripted faults against the embedded simulator, each with its bound.

Every drill builds a fresh SimSession (the real drivers and ControlLoop against the simulator over
the real wire protocols), arms, brings the platform into the drill's phase (hold, free motion, first
contact, force hold), injects its fault through hil_sim.faults, and measures:

* detection: cycles (or ms) from the input to the supervisor's trip. The input fires in the
  simulator's after-SYNC hook of cycle k (before the controller reads), so "the same cycle" is 0.
* quick stop on the bus: the first cycle whose six RPDOs all carry the quick-stop controlword,
  seen by an independent listener on every CAN channel; time from the input (lockstep: cycles x
  period; wall clock: the frames' send timestamps, converted to CLOCK_MONOTONIC).
* all drives disabled: the instant the last emulated amplifier turns off (the plant's amplifier
  input; hardwired relay and drive state machine alike), relative to the quick stop and the input.
* stopped: from the quick stop on, each leg's first cycle below 1 mm/s; the platform counts as
  stopped once every leg has been below it (the last leg's braking done); bounded from the quick
  stop. What the plate does afterwards is reported apart (peak leg speed after the stop, z drop to
  the end of the settle window, peak measured force): with the holding brakes engaged nothing; on
  a platform without brakes (platform.yaml brake_stiffness 0) the disabled legs are back-drivable
  and the plate falls.
* reset: with the cause cleared, `reset` must reach DISABLED, the loop must command 0 V, no
  amplifier may come on, and the plate's displacement over the N = RESET_WINDOW_S cycles from the
  reset command must not exceed its displacement over the N cycles before it plus what the speed
  it gained in that window would add again, with a little slack (d_after <= d_before (1 + RESET_REL)
  + max(0, v1 - v0) T + RESET_ABS_M; v0, v1 the plate's speed at the before-window's ends, T the
  window): passive sinking or falling only, nothing driven.
* telemetry: telemetry.csv holds one row per cycle, cycles 1..last without a gap, and the
  detection cycle's row records the expected state and fault.

Two daemon-SIGKILL drills. `daemon_sigkill` is the real one (rtcontrol.lab.drills.process): `hil-sim
serve` and `rtcontrol daemon` as two processes over a cross-process CAN channel (SocketCAN vcan
when the kernel has it, else python-can's udp_multicast), the daemon killed with SIGKILL while it
runs a free-space move, an independent listener on every channel timing each drive's EMCY 0x8130
from the kill (all off <= 100 ms, issue 9's target; the consumer timeout + the drive's reaction must
fit in it); always wall clock (the daemon has no lockstep), at its own rate. `daemon_sigkill_model`
models the dead controller in-process: the loop stops (no SYNC, RPDO or controller heartbeat any
more) while the simulator keeps running on its clock, the plant advancing with whatever the drives
still apply; the drives' 0x1016 consumer must fault them (EMCY 0x8130, amplifiers off) within
drive_consumer_timeout_ms.

Lockstep runs at the configured rate on a simulated clock; wall-clock runs use a copy of the
config folder at the rate given (default 1000 Hz, suite.WALLCLOCK_RATE_HZ, the platform's; the drives' heartbeat
timing unchanged).

The modules, each with one job:

* definitions: Drill, Bounds, the table of drills and their bounds from the config;
* suite: run_drills / run_drill (the entry points of `rtcontrol drill estop` and the tests);
* runner, observer, special, reset_check: one in-process drill (its steps, what the wire and the plant
  show, the overrun burst and the modelled kill, the reset check);
* report: DrillReport, format_table, the telemetry checks;
* configs: the config copies (another rate; the two-process drill's);
* process, channel, wire, children, kill_judge, hold, hold_law: the two-process SIGKILL drill (the
  drill, its CAN channel, the wire listener and analysis, the child processes, the verdict, the bare
  controller process and its constant-volts law on the ordinary loop).
"""

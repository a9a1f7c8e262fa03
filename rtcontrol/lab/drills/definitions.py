"""What each safety drill is: its phase, fault, expected stop and the bounds it must meet.

The bounds are derived from the configuration the drills run against (timeouts, heartbeat periods,
the control period), so a config copy at another rate gets matching bounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.canopen402 import codecs as cc
from rtcontrol.runs.setup import Setup
from rtcontrol.runs.sim.faults import Fault

PROTECTIVE_OFF_MS = 100.0  # protective stops: quick stop on the bus -> every amplifier off (the drives brake first)
ESTOP_OFF_MS = 5.0  # every e-stop input (button, software, dead link): quick stop -> every amplifier off (issue 9)
# Synchronous RPDOs: the quick stop is latched at the next SYNC, the disable (sent in the cycle after)
# at the one after that; so every amplifier is off at the second SYNC after the quick stop's cycle.
ESTOP_OFF_CYCLES = 2
TARGET_MS = 100.0  # issue 9: daemon SIGKILL -> drives disabled <= 100 ms (the two-process drill's bound)


@dataclass(frozen=True)
class Bounds:
    """What a drill must meet. Times in ms; None = not bounded (still reported)."""

    detect_cycles: int | None = 0  # input -> trip, cycles (0: the cycle that first reads the input)
    detect_ms: float | None = None  # or a time bound (timeouts counted on the clock)
    qs_after_trip_cycles: int = 0  # quick stop on the bus this many cycles after the trip at most
    disabled_after_qs_ms: float = 5.0  # quick stop on the bus -> every amplifier off
    # wall clock: the software's part of disabled_after_qs_ms, in cycles (None: the ms bound alone). Met when
    # every amplifier is off by this many cycles after the quick stop's cycle and that many periods fit in
    # disabled_after_qs_ms at the drill's rate; what the host's late wake-ups add is measured and reported.
    disabled_after_qs_cycles: int | None = None
    still_after_qs_ms: float | None = 50.0  # quick stop on the bus -> every leg has been < 1 mm/s
    off_after_kill_ms: float | None = None  # SIGKILL drill: controller gone -> every amplifier off


@dataclass(frozen=True)
class Drill:
    name: str
    what: str
    experiment: str  # under config/experiments
    phase: str  # hold | free_motion | contact | force_hold
    faults: tuple[Fault, ...]
    expect_state: str  # State name, or DRIVES_FAULT for the SIGKILL drill
    expect_kind: str  # FaultKind name, or the drives' EMCY for the SIGKILL drill
    category: str
    bounds: Bounds
    # "" | "overrun" | "stall" | "ft_nan" | "sigkill" (in-process model) | "sigkill_process" (two processes)
    special: str = ""

    @property
    def expected_text(self) -> str:
        return f"{self.expect_state}/{self.expect_kind}"


FREE = "free-space-precision.yaml"
FIG9 = "fig9-sponge-5N.yaml"
HARDWIRED = "Cat 0 by the board's relay (amplifier power cut, no software); software quick stop + latch as monitor"
FT_NAN_SAMPLES = 5  # the NaN F/T drill: this many samples (issue 17: one bad sample, 5 cycles)
# the stall drill: one cycle takes the feedback timeout + this many periods (well under the e-stop board's
# and the drives' own timeouts, which a longer stall would expire too)
STALL_EXTRA_PERIODS = 2
PULL_N = 100.0  # the pull drill: within the sensor's z range (400 N), above max_pull_N (60 N)
LATERAL_N = 1000.0  # the lateral drill: far over the sensor's x range (130 N), issue 17
# a knock, not a sustained shove: 1000 N held for 50 ms pushes the braked plate on for ~70 ms (the
# environment's doing, outside the stop bound)
LATERAL_S = 0.01
ENCODER_JUMP_MM = 2.0  # the encoder-jump drill, issue 17
# the pull is seen through the F/T low-pass (Butterworth 100 Hz at 1 kHz): it crosses 60 N of 100 N in a few cycles
PULL_DETECT_CYCLES = 5
PROTECTIVE = "software protective stop (Cat 2 layer): quick stop, then disable voltage; latched until reset"
CONSUMER = "drives' own heartbeat consumer (0x1016): fault reaction, amplifier off, independent of the daemon"


def _drills(limits_periods: int, tpdo_limit: int, estop_timeout_ms: float, estop_hb_ms: float,
            consumer_ms: float, period_ms: float, overruns: int) -> tuple[Drill, ...]:
    """The drills with bounds derived from the configuration they run against."""
    # "Stopped" (every leg below 1 mm/s) within 50 ms of the quick stop: the drives brake, and a disabled
    # amplifier engages the leg's holding brake (platform.yaml brake_*; a platform without brakes fails this).
    button = Bounds(detect_cycles=0, qs_after_trip_cycles=0, disabled_after_qs_ms=ESTOP_OFF_MS,
                    disabled_after_qs_cycles=ESTOP_OFF_CYCLES)
    return (
        Drill("estop_free_motion", "e-stop button pressed during a free-space move", FREE, "free_motion",
              (Fault(0.0, "estop_press"),), "ESTOP", "ESTOP_BUTTON", HARDWIRED, button),
        Drill("estop_in_contact", "e-stop button pressed at first contact with the sponge", FIG9, "contact",
              (Fault(0.0, "estop_press"),), "ESTOP", "ESTOP_BUTTON", HARDWIRED, button),
        Drill("estop_force_hold", "e-stop button pressed while holding 5 N on the sponge", FIG9, "force_hold",
              (Fault(0.0, "estop_press"),), "ESTOP", "ESTOP_BUTTON", HARDWIRED, button),
        Drill("estop_software", "`rtcontrol estop` during a free-space move", FREE, "free_motion",
              (), "ESTOP", "ESTOP_SOFTWARE", PROTECTIVE + " (the hardwired chain stays closed)",
              Bounds(detect_cycles=0, disabled_after_qs_ms=ESTOP_OFF_MS, disabled_after_qs_cycles=ESTOP_OFF_CYCLES)),
        Drill("estop_heartbeat_lost", "the e-stop board goes silent (firmware hang) during a free-space move",
              FREE, "free_motion", (Fault(0.0, "estop_heartbeat_loss"),), "ESTOP", "ESTOP_LINK",
              PROTECTIVE + "; fail-safe: a dead link counts as pressed",
              Bounds(detect_cycles=None, detect_ms=estop_timeout_ms + estop_hb_ms + period_ms,
                     disabled_after_qs_ms=ESTOP_OFF_MS, disabled_after_qs_cycles=ESTOP_OFF_CYCLES)),
        Drill("ft_stream_lost", "the F/T sensor stops sending during force hold", FIG9, "force_hold",
              (Fault(0.0, "ft_stall"),), "FAULT", "FT_TIMEOUT", PROTECTIVE,
              Bounds(detect_cycles=limits_periods, disabled_after_qs_ms=PROTECTIVE_OFF_MS)),
        Drill("tpdo_lost", "leg 3's TPDOs lost on the bus during a free-space move", FREE, "free_motion",
              (Fault(0.0, "can_drop", {"leg": 2, "what": "tpdo"}),), "FAULT", "DRIVE_FEEDBACK_TIMEOUT",
              PROTECTIVE, Bounds(detect_cycles=tpdo_limit, disabled_after_qs_ms=PROTECTIVE_OFF_MS)),
        Drill("drive_fault", "leg 2's drive faults (over-current, EMCY) during a free-space move", FREE,
              "free_motion", (Fault(0.0, "drive_fault", {"leg": 1, "code": cc.EMCY_OVERCURRENT}),),
              "FAULT", "DRIVE_FAULT", PROTECTIVE + "; the faulted drive's own reaction is Cat 0 (amplifier off)",
              Bounds(detect_cycles=0, disabled_after_qs_ms=PROTECTIVE_OFF_MS)),
        Drill("overrun_burst", "every cycle takes 2.5 periods (a host stall) during a free-space move", FREE,
              "free_motion", (), "FAULT", "DEADLINE_OVERRUNS", PROTECTIVE + "; detected after the cycle, so the "
              "quick stop goes in the next cycle's RPDOs",
              Bounds(detect_cycles=overruns - 1, qs_after_trip_cycles=1, disabled_after_qs_ms=PROTECTIVE_OFF_MS),
              special="overrun"),
        Drill("ft_nan_sample", f"{FT_NAN_SAMPLES} NaN F/T samples (every axis) while holding 5 N on the sponge", FIG9,
              "force_hold", (), "FAULT", "NON_FINITE_FT", PROTECTIVE + "; the law never sees the NaN",
              Bounds(detect_cycles=0, disabled_after_qs_ms=PROTECTIVE_OFF_MS), special="ft_nan"),
        Drill("ft_lateral_over_range", f"a {LATERAL_N:g} N lateral force (x) on the tool while holding 5 N", FIG9,
              "force_hold", (Fault(0.0, "force_spike", {"wrench": (LATERAL_N, 0.0, 0.0, 0.0, 0.0, 0.0),
                                                         "duration_s": LATERAL_S}),),
              "FAULT", "FT_OVER_RANGE", PROTECTIVE + "; the raw axis at the sensor's range (saturated)",
              Bounds(detect_cycles=0, disabled_after_qs_ms=PROTECTIVE_OFF_MS)),
        Drill("ft_pull", f"the tool pulled up with {PULL_N:g} N during a free-space move", FREE, "free_motion",
              (Fault(0.0, "force_spike", {"wrench": (0.0, 0.0, PULL_N, 0.0, 0.0, 0.0), "duration_s": 0.05}),),
              "FAULT", "PULL_FORCE", PROTECTIVE + "; on the filtered force, like the +z contact limit",
              Bounds(detect_cycles=PULL_DETECT_CYCLES, disabled_after_qs_ms=PROTECTIVE_OFF_MS)),
        Drill("encoder_jump", f"leg 4's reported position jumps {ENCODER_JUMP_MM:g} mm while holding", FREE, "hold",
              (Fault(0.0, "encoder_jump", {"leg": 3, "offset_m": ENCODER_JUMP_MM / 1000.0}),),
              "FAULT", "ENCODER_JUMP", PROTECTIVE + "; the servo never chases the false position",
              Bounds(detect_cycles=0, disabled_after_qs_ms=PROTECTIVE_OFF_MS)),
        Drill("realtime_stall", f"one cycle stalls the feedback timeout + {STALL_EXTRA_PERIODS} periods "
              f"({limits_periods + STALL_EXTRA_PERIODS} periods) during a free-space move", FREE, "free_motion", (),
              "FAULT", "REALTIME_STALL",
              PROTECTIVE + "; detected after the stalled cycle, so the quick stop goes in the next cycle's RPDOs",
              Bounds(detect_cycles=0, qs_after_trip_cycles=1, disabled_after_qs_ms=PROTECTIVE_OFF_MS),
              special="stall"),
        Drill("daemon_sigkill", "`rtcontrol daemon` killed (SIGKILL) during a free-space move, `hil-sim serve` "
              "in another process: the drives must disable through their heartbeat consumer", FREE, "free_motion",
              (), "DRIVES_FAULT", f"EMCY_{cc.EMCY_HEARTBEAT:04X}", CONSUMER,
              Bounds(detect_cycles=None, disabled_after_qs_ms=math.inf, still_after_qs_ms=None,
                     off_after_kill_ms=TARGET_MS),  # issue 9; the process drill checks the config meets it
              special="sigkill_process"),
        Drill("daemon_sigkill_model", "the daemon's death modelled in-process during a free-space move: no SYNC, "
              "RPDO or heartbeat any more", FREE, "free_motion", (), "DRIVES_FAULT", f"EMCY_{cc.EMCY_HEARTBEAT:04X}",
              CONSUMER, Bounds(detect_cycles=None, disabled_after_qs_ms=math.inf, still_after_qs_ms=None,
                               off_after_kill_ms=consumer_ms + period_ms),
              special="sigkill"),
    )


def drills_for(setup: Setup) -> tuple[Drill, ...]:
    """The drills, bounded by `setup`'s timeouts and control period."""
    can, est = setup.devices.can, setup.devices.estop
    timeout_ms = est.heartbeat_timeout_ms if est is not None else 50.0
    hb_ms = 1000.0 / est.heartbeat_hz if est is not None else 10.0
    return _drills(setup.limits.feedback_timeout_periods, can.tpdo_missing_limit, timeout_ms, hb_ms,
                   can.drive_consumer_timeout_s * 1000.0, setup.law.dt * 1000.0, setup.limits.overruns_in_a_row)

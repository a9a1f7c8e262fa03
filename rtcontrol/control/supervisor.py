"""The safety supervisor: lifecycle states, named faults, limits, latching and reset rules.

States (DESIGN.md):  DISABLED -> ENABLING -> HOLD -> RUNNING -> STOPPING -> HOLD, plus the latched
FAULT and ESTOP, which leave only by an explicit reset once the cause has cleared, and always to
DISABLED: a reset never moves the platform, it only permits an operator to arm again.

Every fault is named (FaultKind, like libfranka's error taxonomy) and recorded with the cycle it was
detected in, the measured value and the limit it broke. The supervisor itself does no I/O: the loop
feeds it measurements each cycle and acts on its verdict (quick stop, hold, disable).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

from rtcontrol.core.config import Section


class State(IntEnum):
    DISABLED = 0
    ENABLING = 1
    HOLD = 2
    RUNNING = 3
    STOPPING = 4
    FAULT = 5
    ESTOP = 6


MOTION_STATES = frozenset({State.HOLD, State.RUNNING, State.STOPPING})


class FaultKind(IntEnum):
    NONE = 0
    ESTOP_BUTTON = 1  # the board reports the e-stop chain pressed
    ESTOP_SOFTWARE = 2  # `rtcontrol estop`: the same path as the board's
    ESTOP_LINK = 3  # board heartbeat lost, CRC-broken stream or port closed (fail-safe: pressed)
    ESTOP_POWER_CUT = 4  # the board's relay opened (amplifier power cut) while the drives were armed
    DRIVE_FAULT = 10  # a drive reports Fault (statusword) or an EMCY
    DRIVE_HEARTBEAT_LOST = 11
    DRIVE_FEEDBACK_TIMEOUT = 12  # TPDOs missing for longer than the configured periods
    CAN_TX_FAILED = 13  # ENOBUFS / transmit buffer full
    DRIVE_DISABLED = 14  # a drive left Operation enabled on its own
    FT_TIMEOUT = 20
    FT_STATUS = 21  # the sensor reported a non-zero status word
    HAPTIC_LOST = 22
    LEG_LENGTH = 30
    LEG_VELOCITY = 31
    WORKSPACE = 32
    CONTACT_FORCE = 33
    TRACKING_ERROR = 34
    FK_NOT_CONVERGED = 35
    DEADLINE_OVERRUNS = 40  # too many consecutive missed deadlines
    ENABLE_TIMEOUT = 41  # drives did not reach Operation enabled in time


ESTOP_KINDS = frozenset(
    {FaultKind.ESTOP_BUTTON, FaultKind.ESTOP_SOFTWARE, FaultKind.ESTOP_LINK, FaultKind.ESTOP_POWER_CUT}
)


@dataclass(frozen=True)
class FaultEvent:
    kind: FaultKind
    cycle: int
    value: float
    limit: float
    index: int = -1  # leg / axis / drive number where it applies, else -1

    def describe(self) -> str:
        where = f" [{self.index}]" if self.index >= 0 else ""
        return f"{self.kind.name}{where} at cycle {self.cycle}: {self.value:.6g} vs limit {self.limit:.6g}"

    def as_dict(self) -> dict:
        return {"kind": self.kind.name, "cycle": self.cycle, "value": self.value, "limit": self.limit,
                "index": self.index}


@dataclass(frozen=True)
class Limits:
    """Limits from config (platform.yaml legs + controller.yaml limits)."""

    leg_min: float  # m (soft: inside the end stops)
    leg_max: float
    leg_velocity: float  # m/s
    workspace_lo: tuple[float, ...]  # pose offset from home, m / rad
    workspace_hi: tuple[float, ...]
    max_force: float  # N, hard maximum (an experiment may lower it)
    tracking_error: float  # m, leg reference minus measured while moving
    overruns_in_a_row: int
    feedback_timeout_periods: int
    enable_timeout_s: float
    stop_speed: float  # m/s: STOPPING ends (-> HOLD) once every leg is slower than this

    @classmethod
    def from_sections(cls, legs: object, s: Section, *, platform: object | None = None,
                      rate_hz: float | None = None) -> Limits:
        """controller.yaml `limits` with platform.yaml `legs`, every number bounded on both sides.

        A limit too loose switches its detection off as surely as deleting it, so each has a ceiling
        (the constants below, docs/config-validation.md): feedback_timeout_periods at most
        FEEDBACK_TIMEOUT_MAX_S of periods and overruns_in_a_row at most OVERRUNS_MAX_S (when `rate_hz` is
        given, else FALLBACK_MAX_PERIODS periods); max_force_N at most the F/T sensor's z range (a limit
        the sensor cannot measure never trips); stop_speed below the legs' speed limit. The workspace
        must contain home, and with `platform` (its kinematics) each axis's extremes, the other axes at
        home, must keep every leg inside the soft stroke: a box the legs cannot reach is not a limit.
        """
        s.reject_unknown({"workspace", "max_force_N", "tracking_error_mm", "overruns_in_a_row",
                          "feedback_timeout_periods", "enable_timeout_s", "stop_speed_mm_per_s"})
        leg_min = legs.length_min + legs.soft_margin  # type: ignore[attr-defined]
        leg_max = legs.length_max - legs.soft_margin  # type: ignore[attr-defined]
        stroke_mm = (leg_max - leg_min) * 1000.0
        w = s.section("workspace")
        w.reject_unknown({"x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg"})
        lo, hi = [], []
        for k, (key, scale) in enumerate((("x_mm", 1e-3), ("y_mm", 1e-3), ("z_mm", 1e-3), ("roll_deg", math.pi / 180),
                                          ("pitch_deg", math.pi / 180), ("yaw_deg", math.pi / 180))):
            a, b = w.vector(key, 2)
            if not a < b:
                raise w.error(key, "must be [low, high] with low < high", [a, b])
            if not a <= 0 <= b:
                raise w.error(key, "must contain 0 (the home pose)", [a, b])
            bound = stroke_mm if k < 3 else WORKSPACE_MAX_DEG
            if a < -bound or b > bound:
                what = f"{stroke_mm:g} mm, the legs' soft stroke" if k < 3 else f"{WORKSPACE_MAX_DEG:g} deg"
                raise w.error(key, f"must lie within +-{what}", [a, b])
            if platform is not None:
                for v in (a, b):
                    _check_reachable(w, key, k, v * scale, v, platform, leg_min, leg_max)
            lo.append(a * scale)
            hi.append(b * scale)
        periods = FALLBACK_MAX_PERIODS if rate_hz is None else max(1, int(FEEDBACK_TIMEOUT_MAX_S * rate_hz))
        overruns = FALLBACK_MAX_PERIODS if rate_hz is None else max(1, int(OVERRUNS_MAX_S * rate_hz))
        ft = getattr(platform, "ft_sensor", None)
        force_max = ft.range_N[2] if ft is not None else FORCE_MAX_N
        velocity = legs.velocity_max  # type: ignore[attr-defined]
        return cls(
            leg_min=leg_min,
            leg_max=leg_max,
            leg_velocity=velocity,
            workspace_lo=tuple(lo),
            workspace_hi=tuple(hi),
            max_force=_bounded(s, "max_force_N", None, 0, force_max, "the F/T sensor's z range"),
            tracking_error=s.number("tracking_error_mm", gt=0, le=min(TRACKING_ERROR_MAX_MM, stroke_mm)) / 1000.0,
            overruns_in_a_row=s.integer("overruns_in_a_row", 20, ge=1, le=overruns),
            feedback_timeout_periods=s.integer("feedback_timeout_periods", 3, ge=1, le=periods),
            enable_timeout_s=s.number("enable_timeout_s", 2.0, gt=0, le=ENABLE_TIMEOUT_MAX_S),
            stop_speed=s.number("stop_speed_mm_per_s", 1.0, gt=0,
                                le=min(STOP_SPEED_MAX_MM_PER_S, velocity * 1000.0)) / 1000.0,
        )


# Ceilings of controller.yaml `limits` (Limits.from_sections): beyond them a detection is switched off.
FEEDBACK_TIMEOUT_MAX_S = 0.25  # F/T samples / TPDOs missing this long always faults
OVERRUNS_MAX_S = 2.0  # consecutive missed deadlines: a stall this long always faults
FALLBACK_MAX_PERIODS = 1000  # the same two without a known rate
TRACKING_ERROR_MAX_MM = 10.0  # a leg 10 mm off its reference is a runaway, not tracking
ENABLE_TIMEOUT_MAX_S = 10.0
STOP_SPEED_MAX_MM_PER_S = 10.0  # STOPPING may end (brakes, HOLD) only with the legs nearly still
FORCE_MAX_N = 1000.0  # without the sensor's range
WORKSPACE_MAX_DEG = 45.0


def _bounded(s: Section, name: str, default: float | None, gt: float, le: float, why: str) -> float:
    value = s.number(name, gt=gt) if default is None else s.number(name, default, gt=gt)
    if value > le:
        raise s.error(name, f"must be <= {le:g} ({why})", value)
    return value


def _check_reachable(w: Section, key: str, axis: int, offset: float, shown: float, platform: object,
                     leg_min: float, leg_max: float) -> None:
    pose = [float(v) for v in platform.home]  # type: ignore[attr-defined]
    pose[axis] += offset
    lengths = platform.inverse_list(pose)  # type: ignore[attr-defined]
    for i, length in enumerate(lengths):
        if not leg_min <= length <= leg_max:
            raise w.error(key, f"{shown:g} puts leg {i + 1} at {length * 1000:.1f} mm, outside the soft stroke "
                          f"{leg_min * 1000:.1f}-{leg_max * 1000:.1f} mm (platform.yaml legs)", shown)


class Supervisor:
    """Holds the state machine and the fault log. All checks are O(6) float comparisons."""

    MAX_EVENTS = 256

    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self.state = State.DISABLED
        self.events: list[FaultEvent] = []
        self.active: FaultEvent | None = None  # the fault/e-stop that latched the current state
        self.max_force = limits.max_force
        self.transitions = 0
        self._seen: set[FaultKind] = set()

    # --- operator requests (never called from inside a check) -------------------------------
    def arm(self) -> bool:
        if self.state is State.DISABLED:
            self._seen.clear()
            self._go(State.ENABLING)
            return True
        return False

    def enabled(self) -> None:
        """The drives reached Operation enabled: hold the measured pose."""
        if self.state is State.ENABLING:
            self._go(State.HOLD)

    def start(self) -> bool:
        if self.state is State.HOLD:
            self._go(State.RUNNING)
            return True
        return False

    def stop(self) -> bool:
        if self.state is State.RUNNING:
            self._go(State.STOPPING)
            return True
        return False

    def stopped(self) -> None:
        if self.state is State.STOPPING:
            self._go(State.HOLD)

    def disarm(self) -> bool:
        if self.state in (State.HOLD, State.ENABLING):
            self._go(State.DISABLED)
            return True
        return False

    def reset(self, cause_cleared: bool) -> bool:
        """Leave FAULT/ESTOP for DISABLED, only once the cause is gone. Never moves anything."""
        if self.state in (State.FAULT, State.ESTOP) and cause_cleared:
            self.active = None
            self._seen.clear()
            self._go(State.DISABLED)
            return True
        return False

    # --- detection ---------------------------------------------------------------------------
    def trip(self, kind: FaultKind, cycle: int, value: float = math.nan, limit: float = math.nan,
             index: int = -1) -> bool:
        """Record a fault; latch FAULT or ESTOP. Returns True if this changed the state.

        An e-stop overrides a fault (ESTOP is the stronger latch); a fault does not downgrade an
        e-stop. Faults while DISABLED are recorded (visible in status) but only e-stops latch.
        """
        event = FaultEvent(kind, cycle, float(value), float(limit), index)
        if kind not in self._seen:  # one event per onset: a latched cause is not re-logged every cycle
            self._seen.add(kind)
            if len(self.events) < self.MAX_EVENTS:
                self.events.append(event)
        if kind in ESTOP_KINDS:
            if self.state is not State.ESTOP:
                self.active = event
                self._go(State.ESTOP)
                return True
            return False
        if self.state in (State.FAULT, State.ESTOP) or self.state is State.DISABLED:
            return False
        self.active = event
        self._go(State.FAULT)
        return True

    def check_motion(self, cycle: int, lengths: Sequence[float], rates: Sequence[float], offset: Sequence[float],
                     force: float) -> bool:
        """Leg length/velocity, workspace and force limits on measured values. False = tripped."""
        lim = self.limits
        for i in range(6):
            v = lengths[i]
            if v < lim.leg_min:
                return not self.trip(FaultKind.LEG_LENGTH, cycle, v, lim.leg_min, i)
            if v > lim.leg_max:
                return not self.trip(FaultKind.LEG_LENGTH, cycle, v, lim.leg_max, i)
            r = rates[i]
            if r > lim.leg_velocity or r < -lim.leg_velocity:
                return not self.trip(FaultKind.LEG_VELOCITY, cycle, r, lim.leg_velocity, i)
        lo, hi = lim.workspace_lo, lim.workspace_hi
        for k in range(6):
            v = offset[k]
            if v < lo[k]:
                return not self.trip(FaultKind.WORKSPACE, cycle, v, lo[k], k)
            if v > hi[k]:
                return not self.trip(FaultKind.WORKSPACE, cycle, v, hi[k], k)
        if force > self.max_force:
            return not self.trip(FaultKind.CONTACT_FORCE, cycle, force, self.max_force)
        return True

    def check_tracking(self, cycle: int, reference: Sequence[float], lengths: Sequence[float]) -> bool:
        lim = self.limits.tracking_error
        for i in range(6):
            e = reference[i] - lengths[i]
            if e > lim or e < -lim:
                return not self.trip(FaultKind.TRACKING_ERROR, cycle, e, lim, i)
        return True

    @property
    def motion_allowed(self) -> bool:
        return self.state in MOTION_STATES

    def _go(self, state: State) -> None:
        self.state = state
        self.transitions += 1

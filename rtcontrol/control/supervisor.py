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
    # Appended (issue 17); telemetry records these values, so new kinds go at the end.
    NON_FINITE_FT = 60  # a NaN/inf F/T value; index 0-5 the raw sensor axis, 6-11 the filtered wrench, 12 fz_base
    NON_FINITE_LEG = 61  # a NaN/inf leg feedback; index = leg (length), 6 + leg (velocity)
    NON_FINITE_POSE = 62  # the FK pose came out NaN/inf; index = pose component
    NON_FINITE_COMMAND = 63  # the law's output volts; index = leg (never written: zeros and a quick stop)
    FT_OVER_RANGE = 64  # a raw F/T axis at the sensor's range (saturated); index = axis 0-5
    PULL_FORCE = 65  # the tool pulled up (base z) beyond max_pull_N
    LATERAL_FORCE = 66  # plate-frame x or y force beyond max_lateral_force_N; index = axis 0/1
    TORQUE_LIMIT = 67  # plate-frame torque beyond max_torque_Nm; index = axis 3-5
    ENCODER_JUMP = 68  # a leg moved further in one cycle than its speed allows; index = leg
    REALTIME_STALL = 69  # a cycle's gap since the previous one exceeded the feedback timeout
    # issue 18: the search move (force_law.kind scheduled) reached the workspace's z edge or the legs' stroke
    # with no contact; value = the commanded z offset from home (m), limit = the search's limit (m)
    NO_CONTACT = 70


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
    # issue 17: the other five F/T axes and the encoders (defaults when controller.yaml omits them)
    max_pull: float = 60.0  # N, the tool pulled up along base z (the +z max_force's other sign)
    max_lateral_force: float = 60.0  # N, |Fx| and |Fy| in the plate frame
    max_torque: float = 5.0  # N m, |Tx| |Ty| |Tz| in the plate frame (half the Gamma's 10 N m range)
    encoder_jump: float = 0.2e-3  # m a leg may move in a cycle beyond what its speed explains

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
                          "feedback_timeout_periods", "enable_timeout_s", "stop_speed_mm_per_s",
                          "max_pull_N", "max_lateral_force_N", "max_torque_Nm", "encoder_jump_mm"})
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
        lateral_max = min(ft.range_N[0], ft.range_N[1]) if ft is not None else FORCE_MAX_N
        torque_max = min(ft.range_Nm) if ft is not None else TORQUE_MAX_NM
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
            max_pull=_bounded(s, "max_pull_N", 60.0, 0, force_max, "the F/T sensor's z range"),
            max_lateral_force=_bounded(s, "max_lateral_force_N", 60.0, 0, lateral_max, "the F/T sensor's x/y range"),
            max_torque=_bounded(s, "max_torque_Nm", 5.0, 0, torque_max, "the F/T sensor's torque range"),
            encoder_jump=_bounded(s, "encoder_jump_mm", 0.2, 0, ENCODER_JUMP_MAX_MM, "a bigger step is a runaway")
            / 1000.0,
        )


# Ceilings of controller.yaml `limits` (Limits.from_sections): beyond them a detection is switched off.
FEEDBACK_TIMEOUT_MAX_S = 0.25  # F/T samples / TPDOs missing this long always faults
OVERRUNS_MAX_S = 2.0  # consecutive missed deadlines: a stall this long always faults
FALLBACK_MAX_PERIODS = 1000  # the same two without a known rate
TRACKING_ERROR_MAX_MM = 10.0  # a leg 10 mm off its reference is a runaway, not tracking
ENABLE_TIMEOUT_MAX_S = 10.0
STOP_SPEED_MAX_MM_PER_S = 10.0  # STOPPING may end (brakes, HOLD) only with the legs nearly still
FORCE_MAX_N = 1000.0  # without the sensor's range
TORQUE_MAX_NM = 100.0  # without the sensor's range
ENCODER_JUMP_MAX_MM = 5.0  # the encoder-jump tolerance beyond the reported speed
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

    def check_predicted_force(self, cycle: int, predicted: float) -> bool:
        """The force a stop decided now would end at (the law's ForceGuard.predict: force + its rate x
        the reaction time) against the contact-force limit: trips before the limit, not after it.
        `check_motion`'s measured `force > max_force` stays as the last resort. False = tripped."""
        if predicted >= self.max_force:
            return not self.trip(FaultKind.CONTACT_FORCE, cycle, predicted, self.max_force)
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


# --- issue 17: what is measured and commanded, checked every cycle -------------------------------
FT_RANGE_FRACTION = 0.98  # a raw F/T value this close to the sensor's range counts as saturated


def first_non_finite(values: Sequence[float]) -> int:
    """Index of the first NaN/inf in `values`, -1 when all are finite.

    One sum and one isfinite when they are (the per-cycle case): a NaN or an inf anywhere makes the
    sum non-finite. Only a sum of huge finite values overflows to inf; the scan then finds nothing.
    """
    if math.isfinite(sum(values)):
        return -1
    for i, v in enumerate(values):
        if not math.isfinite(v):
            return i
    return -1


class MeasurementChecks:
    """The checks beside the supervisor's limits: finiteness, the other F/T axes, encoder jumps, stalls.

    Each trips a named fault on `sup` in the cycle it sees the cause (libfranka checks every command
    it sends likewise). The encoder check keeps each leg's last fresh sample (preallocated).
    `ft_range`: the sensor's range per axis (platform.yaml ft_sensor range_N + range_Nm), None: unknown.
    """

    def __init__(self, sup: Supervisor, ft_range: Sequence[float] | None = None) -> None:
        self.sup = sup
        rng = ft_range if ft_range is not None else (math.inf,) * 6
        self.ft_saturated = tuple(float(r) * FT_RANGE_FRACTION for r in rng)
        self._length = [math.nan] * 6  # each leg's last fresh sample: length, rate, loop clock (ns)
        self._rate = [0.0] * 6
        self._ns = [0] * 6

    def ft_finite(self, cycle: int, sensor: Sequence[float], wrench: Sequence[float], fz_base: float) -> bool:
        i = first_non_finite(sensor)
        if i < 0:
            i = first_non_finite(wrench)
            if i >= 0:
                i += 6
            elif not math.isfinite(fz_base):
                i = 12
        if i < 0:
            return True
        value = sensor[i] if i < 6 else wrench[i - 6] if i < 12 else fz_base
        return not self.sup.trip(FaultKind.NON_FINITE_FT, cycle, value, 0.0, i)

    def legs_finite(self, cycle: int, lengths: Sequence[float], rates: Sequence[float]) -> bool:
        i = first_non_finite(lengths)
        if i >= 0:
            return not self.sup.trip(FaultKind.NON_FINITE_LEG, cycle, lengths[i], 0.0, i)
        i = first_non_finite(rates)
        if i >= 0:
            return not self.sup.trip(FaultKind.NON_FINITE_LEG, cycle, rates[i], 0.0, 6 + i)
        return True

    def pose_finite(self, cycle: int, pose: Sequence[float]) -> bool:
        i = first_non_finite(pose)
        return i < 0 or not self.sup.trip(FaultKind.NON_FINITE_POSE, cycle, pose[i], 0.0, i)

    def command_finite(self, cycle: int, volts: Sequence[float]) -> bool:
        i = first_non_finite(volts)
        return i < 0 or not self.sup.trip(FaultKind.NON_FINITE_COMMAND, cycle, volts[i], 0.0, i)

    def wrench(self, cycle: int, sensor: Sequence[float], wrench: Sequence[float], fz_base: float) -> bool:
        """Saturation of each raw axis (both signs), then pull, lateral force and torques against the limits.

        The +z contact force is Supervisor.check_motion's; this is every other axis and sign.
        """
        sat, trip = self.ft_saturated, self.sup.trip
        for i in range(6):
            v, h = sensor[i], sat[i]
            if v >= h or v <= -h:
                return not trip(FaultKind.FT_OVER_RANGE, cycle, v, h, i)
        lim = self.sup.limits
        if fz_base > lim.max_pull:
            return not trip(FaultKind.PULL_FORCE, cycle, fz_base, lim.max_pull, 2)
        h = lim.max_lateral_force
        for i in (0, 1):
            v = wrench[i]
            if v > h or v < -h:
                return not trip(FaultKind.LATERAL_FORCE, cycle, v, h, i)
        h = lim.max_torque
        for i in (3, 4, 5):
            v = wrench[i]
            if v > h or v < -h:
                return not trip(FaultKind.TORQUE_LIMIT, cycle, v, h, i)
        return True

    def encoders(self, cycle: int, now_ns: int, lengths: Sequence[float], rates: Sequence[float],
                 fresh: Sequence[bool], check: bool) -> bool:
        """Each fresh leg's change since its last fresh sample against the speed it reported.

        Allowed: min(max(|rate then|, |rate now|), leg velocity limit) x the time between the two
        samples + limits.encoder_jump. So a jump while holding (rates ~0) is caught at encoder_jump,
        and no reported speed admits more than the legs can physically do. `check`: trip (the
        enabled states); the samples are kept in every state so the first enabled cycle has one.
        """
        lim = self.sup.limits
        vmax, slack = lim.leg_velocity, lim.encoder_jump
        last_l, last_v, last_t = self._length, self._rate, self._ns
        ok = True
        for i in range(6):
            if not fresh[i]:
                continue
            length, rate = lengths[i], rates[i]
            d = length - last_l[i]  # NaN before the first sample: no trip
            if check and ok and (d > slack or d < -slack):  # within the slack: allowed at any speed
                speed = abs(rate)
                v0 = abs(last_v[i])
                if v0 > speed:
                    speed = v0
                if speed > vmax:
                    speed = vmax
                allowed = speed * (now_ns - last_t[i]) * 1e-9 + slack
                if d > allowed or d < -allowed:
                    ok = not self.sup.trip(FaultKind.ENCODER_JUMP, cycle, d, allowed, i)
            last_l[i] = length
            last_v[i] = rate
            last_t[i] = now_ns
        return ok

    def stall(self, cycle: int, missed_periods: int) -> bool:
        """A cycle whose gap since the previous one (missed + 1 periods) exceeds the feedback timeout.

        The feedback timeouts count cycles, so a stalled process sees none of them expire: a 3 s
        stall would otherwise be one overrun and RUNNING would resume on 3 s old decisions.
        """
        limit = self.sup.limits.feedback_timeout_periods
        gap = missed_periods + 1
        return gap <= limit or not self.sup.trip(FaultKind.REALTIME_STALL, cycle, float(gap), float(limit))

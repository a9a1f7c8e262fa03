"""A session against the simulator: the controller's drivers and loop, built from one Setup.

The simulator is embedded (its hooks run inline in the cycle) or another process (`hil-sim serve`,
reached through the addresses of its --info file).
"""

from __future__ import annotations

import contextlib
import multiprocessing
from collections.abc import Iterator
from pathlib import Path

from rtcontrol.control.supervisor import State, Supervisor
from rtcontrol.core.clock import MonotonicClock, SteppedClock
from rtcontrol.runs.devices import OpenDevices, open_devices
from rtcontrol.runs.folder import write_resolved_config
from rtcontrol.runs.setup import Setup
from rtcontrol.runs.sim.devices import EmbeddedSimDrives, RemoteLockstepDrives, Simulator
from rtcontrol.runtime.devices import ForeignTime, LegDrivesPort
from rtcontrol.runtime.loop import ControlLoop
from rtcontrol.runtime.telemetry import TelemetryRing, drain_to_csv

# Lockstep against `hil-sim serve`: how long (wall time) a cycle waits for the simulator's answer to its
# SYNC (every TPDO, the F/T datagram) before the run fails. Typically ms; 0.3-1.6 s in the emulated VM
# under load. It was 1 s, after which the cycle went on with stale feedback: a silent divergence.
REMOTE_ANSWER_S = 30.0
# Lockstep: the stepped clock's reading at cycle 0 (one period a cycle from there): the embedded simulator
# stamps can.log with it, so a lockstep folder's can.log has cycle c at LOCKSTEP_START_NS + c * dt.
LOCKSTEP_START_NS = 1_000_000_000


class SimSession:
    """The controller's drivers and loop against the embedded simulator, built from one Setup.

    `lockstep=True`: a stepped clock advanced one period per cycle. `lockstep=False`: the real
    monotonic clock with absolute-deadline sleeping; the simulator's hooks still run inline in the
    same thread after SYNC and after the RPDOs (so the control process keeps one busy thread).
    """

    def __init__(self, s: Setup, folder: Path | None = None, *, lockstep: bool = True,
                 telemetry: bool = True, progress=None, remote_info: dict | None = None,  # noqa: ANN001
                 raw_frames: bool | None = None, can_log: bool = True) -> None:
        """`remote_info`: addresses of a simulator in another process (`hil-sim serve --info`); else embedded.

        `raw_frames`: the embedded simulator's cyclic frames on the raw path (hil_sim.simulator); default in
        wall clock only (lockstep keeps the Message path; a test runs lockstep on both to compare them).
        `can_log`: the embedded simulator records `folder`/can.log (off: a folder nobody keeps).
        """
        self.setup = s
        dt = s.law.dt
        self.ring: TelemetryRing | None = None
        self.drainer = None
        if telemetry and folder is not None:
            self.ring = TelemetryRing(capacity=1 << 15)
            ctx = multiprocessing.get_context("fork")  # before any thread exists; the drainer only reads shm
            self.drainer = ctx.Process(target=drain_to_csv, args=(self.ring.name, str(folder / "telemetry.csv")),
                                       daemon=True)
            self.drainer.start()
        self.clock = SteppedClock(start_ns=LOCKSTEP_START_NS) if lockstep else MonotonicClock()
        self.simulator: Simulator | None = None
        if remote_info is None:
            # wall clock: the cyclic frames raw, as `hil-sim serve` has them (the step runs inside the cycle)
            self.simulator = Simulator(s.platform_file, s.devices, s.experiment.environment, dt, clock=self.clock,
                                       environment_file=s.experiment.file, haptic=s.experiment.source == "haptic",
                                       raw_frames=not lockstep if raw_frames is None else raw_frames)
        self.loop: ControlLoop | None = None
        self.opened: OpenDevices | None = None
        try:
            if self.simulator is not None:
                self.devices = self.simulator.device_config(s.devices)
            else:
                self.devices = s.devices.with_addresses(remote_info)  # type: ignore[arg-type]
            if folder is not None:
                write_resolved_config(folder, s, self.devices)
                if self.simulator is not None and can_log:
                    self.simulator.start_can_log(folder / "can.log")
            self.opened = opened = open_devices(
                s.platform, self.devices, self.clock.ns, period_s=dt, haptic=s.experiment.source == "haptic",
                while_starting=self._service_threads())
            assert opened.ft is not None
            foreign = ForeignTime()
            drives: LegDrivesPort = opened.drives
            if self.simulator is not None:  # the simulator steps inside the drives' SYNC and write
                drives = EmbeddedSimDrives(opened.drives, opened.ft, self.simulator, foreign, lockstep=lockstep)
            elif lockstep:  # the simulator process's answer to each SYNC is waited for
                drives = RemoteLockstepDrives(opened.drives, opened.ft, REMOTE_ANSWER_S)
            self.loop = ControlLoop(s.law, Supervisor(s.limits), opened.loop_devices(drives, foreign), s.shaper,
                                    self.ring, lockstep=lockstep, clock=self.clock)
            if progress:
                self.loop.on_event = progress
        except BaseException:
            self.close()
            raise

    @contextlib.contextmanager
    def _service_threads(self) -> Iterator[None]:
        """The embedded simulator answers the drives' SDO and the sensor's start from threads meanwhile."""
        if self.simulator is None:
            yield
            return
        self.simulator.start_service_threads()
        try:
            yield
        finally:
            self.simulator.stop_service_threads()

    def prepare(self) -> bool:
        """F/T bias at rest, e-stop reset, arm: True once the loop holds the measured pose.

        In lockstep every step takes a fixed number of cycles (not "until" a device answers), so a
        run against a simulator in another process repeats the in-process run cycle for cycle.
        """
        loop, s = self.loop, self.setup
        assert loop is not None
        sup, rate, ft, estop = loop.sup, 1.0 / s.law.dt, loop.dev.ft, loop.dev.estop
        assert self.opened is not None and self.opened.ft is not None
        bias_samples = self.opened.ft.config.software_bias_samples
        if loop.lockstep:
            loop.run_lockstep(bias_samples + 50)
            loop.command("reset")
            loop.run_lockstep(100)
        else:
            # the bias takes its samples (one per cycle), however low the rate: a count, as in lockstep
            loop.run_wallclock(bias_samples + int(rate * 0.5), until=lambda: not ft.biasing and loop.cycle > 20)
            loop.command("reset")
            loop.run_wallclock(int(rate * 0.5),
                               until=lambda: sup.state is State.DISABLED and not (estop and estop.pressed))
        if ft.biasing or sup.state is not State.DISABLED or (estop is not None and estop.pressed):
            why = ("the F/T bias is not done" if ft.biasing else
                   "the e-stop is still pressed" if estop is not None and estop.pressed else
                   f"{sup.state.name}" + (f": {sup.active.describe()}" if sup.active else ""))
            loop._notify(f"not armed: {why}")
            return False
        loop.command("arm")
        run = loop.run_lockstep if loop.lockstep else loop.run_wallclock
        run(int(rate * (s.limits.enable_timeout_s + 0.5)), until=lambda: sup.state is not State.ENABLING)
        if sup.state is not State.HOLD:
            cause = f": {sup.active.describe()}" if sup.active else ""
            loop._notify(f"not holding after arm: {sup.state.name}{cause}")
        return sup.state is State.HOLD

    def close(self) -> None:
        if self.ring is not None:
            self.ring.request_stop()
        if self.drainer is not None:
            self.drainer.join(timeout=10)
        if self.simulator is not None:
            self.simulator.close()
        if self.opened is not None:
            self.opened.close()
            self.opened = None
        if self.ring is not None:
            self.ring.close()
            self.ring = None

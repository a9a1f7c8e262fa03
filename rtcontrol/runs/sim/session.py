"""A session against the simulator: the controller's drivers and loop, built from one Setup.

The simulator is embedded (its hooks run inline in the cycle) or another process (`hil-sim serve`,
reached through the addresses of its --info file).
"""

from __future__ import annotations

import multiprocessing
from pathlib import Path

from hil_sim.simulator import SimClock, Simulator, WallClock
from rtcontrol.control.supervisor import State, Supervisor
from rtcontrol.runs.folder import write_resolved_config
from rtcontrol.runs.setup import Setup
from rtcontrol.runtime.loop import ControlLoop, Devices
from rtcontrol.runtime.telemetry import TelemetryRing, drain_to_csv

# Lockstep against `hil-sim serve`: how long (wall time) a cycle waits for the simulator's answer to its
# SYNC (every TPDO, the F/T datagram) before the run fails. Typically ms; 0.3-1.6 s in the emulated VM
# under load. It was 1 s, after which the cycle went on with stale feedback: a silent divergence.
REMOTE_ANSWER_S = 30.0


class SimSession:
    """The controller's drivers and loop against the embedded simulator, built from one Setup.

    `lockstep=True`: a simulated clock advanced one period per cycle. `lockstep=False`: the real
    monotonic clock with absolute-deadline sleeping; the simulator's hooks still run inline in the
    same thread after SYNC and after the RPDOs (so the control process keeps one busy thread).
    """

    def __init__(self, s: Setup, folder: Path | None = None, *, lockstep: bool = True,
                 telemetry: bool = True, progress=None, remote_info: dict | None = None) -> None:  # noqa: ANN001
        """`remote_info`: addresses of a simulator in another process (`hil-sim serve --info`); else embedded."""
        from drivers.canopen402.driver import LegDrives
        from drivers.estop import EStopBoard
        from drivers.haptic import HapticBridge
        from drivers.netft.driver import NetFTSensor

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
        self.clock = SimClock() if lockstep else WallClock()
        clock_ns = self.clock.ns
        self.simulator = None
        if remote_info is None:
            self.simulator = Simulator(s.platform_file, s.devices, s.experiment.environment, dt, clock=self.clock,
                                       environment_file=s.experiment.file, haptic=s.experiment.source == "haptic")
        self.loop: ControlLoop | None = None
        try:
            if self.simulator is not None:
                self.devices = self.simulator.device_config(s.devices)
            else:
                self.devices = s.devices.with_addresses(remote_info)  # type: ignore[arg-type]
            if folder is not None:
                write_resolved_config(folder, s, self.devices)
                if self.simulator is not None:
                    self.simulator.start_can_log(folder / "can.log")
            drives = LegDrives.from_config(self.devices.can, s.platform, dt, clock_ns=clock_ns)
            if self.simulator is not None:
                self.simulator.start_service_threads()
            try:
                drives.start(enable=False)
                ft = NetFTSensor(self.devices.ft, s.platform.ft_sensor, rate_hz=1.0 / dt,
                                 gravity=s.platform.moving_mass.gravity)
                ft.start(orientation=tuple(s.platform.home[3:]))
            finally:
                if self.simulator is not None:
                    self.simulator.stop_service_threads()
            estop = EStopBoard(self.devices.estop) if self.devices.estop is not None else None
            haptic = None
            if s.experiment.source == "haptic" and self.devices.haptic is not None:
                haptic = HapticBridge(self.devices.haptic)
                haptic.open()
            sup = Supervisor(s.limits)
            self.loop = ControlLoop(s.law, sup, Devices(drives, ft, estop, haptic, self.simulator), s.shaper,
                                    self.ring, lockstep=lockstep, clock_ns=clock_ns,
                                    advance_clock=self.clock.advance if lockstep else None)
            if remote_info is not None and lockstep:
                self.loop.remote_wait_s = REMOTE_ANSWER_S
            if progress:
                self.loop.on_event = progress
        except BaseException:
            self.close()
            raise

    def prepare(self) -> bool:
        """F/T bias at rest, e-stop reset, arm: True once the loop holds the measured pose.

        In lockstep every step takes a fixed number of cycles (not "until" a device answers), so a
        run against a simulator in another process repeats the in-process run cycle for cycle.
        """
        loop, s = self.loop, self.setup
        assert loop is not None
        sup, rate, ft, estop = loop.sup, 1.0 / s.law.dt, loop.dev.ft, loop.dev.estop
        if loop.lockstep:
            loop.run_lockstep(ft.config.software_bias_samples + 50)  # type: ignore[attr-defined]
            loop.command("reset")
            loop.run_lockstep(100)
        else:
            # the bias takes its samples (one per cycle), however low the rate: a count, as in lockstep
            loop.run_wallclock(ft.config.software_bias_samples + int(rate * 0.5),  # type: ignore[attr-defined]
                               until=lambda: not ft.biasing and loop.cycle > 20)  # type: ignore[attr-defined]
            loop.command("reset")
            loop.run_wallclock(int(rate * 0.5),
                               until=lambda: sup.state is State.DISABLED and not (estop and estop.pressed))
        if ft.biasing or sup.state is not State.DISABLED or (estop is not None and estop.pressed):  # type: ignore[attr-defined]
            why = ("the F/T bias is not done" if ft.biasing else  # type: ignore[attr-defined]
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
        if self.loop is not None:
            for part in (self.loop.dev.drives, self.loop.dev.ft, self.loop.dev.estop, self.loop.dev.haptic):
                if part is not None:
                    part.close()
        if self.ring is not None:
            self.ring.close()
            self.ring = None

"""The HIL simulator: plant + emulated drives + Net F/T + e-stop board + haptic bridge, one object.

Embedded (in the controller's process, `rtcontrol run --sim`) it is stepped in lockstep by the
loop: `after_sync()` right after the controller sent SYNC (the drives advance the plant one period
and answer with TPDOs; the F/T emulator publishes that step's sample; the serial boards step),
`after_write()` after the RPDOs went out (the drives latch the commands for the next SYNC). In
wall-clock mode the same emulators run their own threads (`start_free_running`).

The wire is real everywhere except CAN in one process, which uses an in-process python-can bus
(`virtual`, or the leaner `inproc` when available); across processes it is SocketCAN.

`raw_frames` (the embedded simulator in wall clock): the drives' cyclic frames on the raw path
`hil-sim serve` uses (hil_sim.wire.FrameBus, DriveEmulator.use_frames: SYNC and RPDOs read as
16-byte frames, TPDOs packed in place), the CAN log recorded as packed frames and written at its
end (hil_sim.frame_log), so the step inline in the controller's cycle costs what the plant and the
system calls cost. Lockstep keeps the python-can Message path it always had (its telemetry and
can.log unchanged).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import itertools
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import can

from drivers.canbus_inproc import InprocBus
from drivers.canopen402.bus import open_bus
from drivers.canopen402.config import CanConfig
from hil_sim.contact import parse_environment
from hil_sim.drive_emulator import DriveEmulator
from hil_sim.estop_emulator import EStopEmulator
from hil_sim.frame_log import FrameRecorder, RecordingFrameBus
from hil_sim.haptic_emulator import HapticEmulator
from hil_sim.netft_emulator import NetFTEmulator
from hil_sim.plant import StewartPlant, load_simulation
from hil_sim.plant_overrides import parse_plant
from rtcontrol.core.clock import Clock, SteppedClock
from rtcontrol.core.config import Section

_run_ids = itertools.count()


def parse_stylus(s: Section, key: str) -> list[tuple[float, list[float], list[float], int]]:
    """`haptic: {waypoints: [{t_s, x_mm, y_mm, z_mm, roll_deg, pitch_deg, yaw_deg, buttons}, ...]}`.

    Times count from the simulator's first step; positions are the stylus's (mm, degrees).
    """
    h = s.section(key)
    h.reject_unknown({"waypoints"})
    raw = h.raw("waypoints")
    if not isinstance(raw, list) or not raw:
        raise h.error("waypoints", "must be a non-empty list of mappings", raw)
    out = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict):
            raise h.error(f"waypoints[{i}]", "must be a mapping", item)
        w = Section(item, h.file, h.key(f"waypoints[{i}]"))
        w.reject_unknown({"t_s", "x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg", "buttons"})
        out.append((w.number("t_s", ge=0),
                    [w.number("x_mm", 0.0), w.number("y_mm", 0.0), w.number("z_mm", 0.0)],
                    [w.number("roll_deg", 0.0), w.number("pitch_deg", 0.0), w.number("yaw_deg", 0.0)],
                    w.integer("buttons", 0, ge=0, le=255)))
    return out


# Wall clock: the drives' DC link rides through the relay's release this long, so the board's STATUS reaches
# the controller first, as on the platform (a pty write can lag the CAN path by milliseconds here).
ESTOP_POWER_HOLD_NS = 10_000_000


class Simulator:
    """Everything the controller's drivers talk to, built from the same config files."""

    def __init__(
        self,
        platform_yaml: str | Path,
        device_config: Any,  # drivers.wiring.DeviceConfig (typed loosely: hil_sim does not import rtcontrol's loop)
        environment: Mapping[str, Any] | None,
        period_s: float,
        *,
        clock: Clock | None = None,
        can_interface: str = "inproc",
        environment_file: str = "<experiment>",
        haptic: bool = False,
        wrap_bus: Callable[[Any, Any], Any] | None = None,
        raw_frames: bool = False,
    ) -> None:
        """`wrap_bus(bus, bus_config)`: what the drives talk through instead of each opened bus (hil_sim.wire).

        `raw_frames`: the cyclic frames raw (see the module doc); with no `wrap_bus`, each bus a RecordingFrameBus.
        """
        platform, physics, sim_section = load_simulation(platform_yaml)
        self.platform = platform
        self.period_s = period_s
        self.clock = clock or SteppedClock()
        env = dict(environment or {})
        stylus = env.pop("haptic", None)  # a scripted stylus for teleoperation runs
        # the plant's deviations from platform.yaml (simulator-only: the controller reads the nominal file)
        deviations = parse_plant(Section({"plant": env.pop("plant")} if "plant" in env else {},
                                         environment_file, "environment"))
        objects = parse_environment(Section(env, environment_file, "environment"))
        self.plant = StewartPlant(deviations.platform(platform), physics, objects)
        self.sampler = self.plant.ft_sampler(sim_section)
        self.sampler.noise_std = tuple(v * deviations.ft_noise_scale for v in self.sampler.noise_std)
        prefix = f"sim{next(_run_ids)}-{time.monotonic_ns() % 1_000_000}-"
        can_cfg: CanConfig = device_config.can
        if can_interface in ("virtual", "inproc"):
            can_cfg = can_cfg.with_interface(can_interface, prefix)
        self.can_config = can_cfg
        buses = None
        if wrap_bus is not None:
            buses = [wrap_bus(open_bus(b), b) for b in can_cfg.buses]
        elif raw_frames:
            buses = [RecordingFrameBus(open_bus(b), i) for i, b in enumerate(can_cfg.buses)]
        self.drives = DriveEmulator.from_config(can_cfg, self.plant, platform, period_s, clock=self.clock.seconds,
                                                buses=buses)
        self.raw_frames = raw_frames
        if raw_frames:
            self.drives.use_frames()
            self.warm_up()
        ft_cfg = device_config.ft
        cpf = ft_cfg.counts_per_force or 1_000_000.0
        cpt = ft_cfg.counts_per_torque or 1_000_000.0
        self.ft = NetFTEmulator(self._sensor_sample, host="127.0.0.1", port=0, http_port=0,
                                counts_per_force=cpf, counts_per_torque=cpt, rate_hz=1.0 / period_s)
        hb = device_config.estop.heartbeat_hz if device_config.estop is not None else 100.0
        self.estop = EStopEmulator(heartbeat_hz=hb)
        self.haptic = HapticEmulator()
        if stylus is not None:
            self.haptic.play_waypoints(parse_stylus(Section({"haptic": stylus}, environment_file, "environment"),
                                                    "haptic"))
        # Streaming into a pty nobody reads costs ms per write once its buffer is full: only when used.
        self.haptic_active = haptic
        self._power = None
        self.ft_sent = False  # whether the last after_sync() put an F/T record on the wire
        self._can_log: Any = None
        self._log_buses: list[Any] = []
        self._recorder: FrameRecorder | None = None  # raw_frames: the CAN log's frames, written at its end
        self.steps = 0
        self.events: list[tuple[float, Callable[[], None], str]] = []
        self._boards_threaded = False
        self._prepared_wrench: list[float] | None = None  # serve_wall_clock: the next SYNC's sensor sample

    def warm_up(self) -> None:
        """Load the compiled plant (numba's cache) now, on a copy: in wall clock the first cycles must not wait
        for it (~0.3-3 s measured, one long overrun at cycle 2 of every wall-clock drill)."""
        if getattr(self.plant, "compiled", False):
            copy.deepcopy(self.plant).advance(self.period_s)

    # --- the addresses the controller's drivers must use ---------------------------------------
    def device_config(self, base: Any) -> Any:
        """`base` (a DeviceConfig) with every address pointed at this simulator."""
        host, port = self.ft.address
        http = self.ft.http_address
        ft = dataclasses.replace(base.ft, host=host, port=port,
                                 url=f"http://{http[0]}:{http[1]}/netftapi2.xml" if http else base.ft.url)
        estop = dataclasses.replace(base.estop, port=self.estop.path) if base.estop is not None else None
        haptic = dataclasses.replace(base.haptic, port=self.haptic.path) if base.haptic is not None else None
        return dataclasses.replace(base, can=self.can_config, ft=ft, estop=estop, haptic=haptic)

    def addresses(self) -> dict:
        """Where the controller's drivers find this simulator (JSON-able; see drivers.wiring)."""
        host, port = self.ft.address
        http = self.ft.http_address
        return {
            "can": [{"name": b.name, "interface": b.interface, "channel": b.channel, "options": dict(b.options)}
                    for b in self.can_config.buses],
            "ft_sensor": {"host": host, "port": port,
                          "url": f"http://{http[0]}:{http[1]}/netftapi2.xml" if http else None},
            "estop": self.estop.path,
            "haptic": self.haptic.path,
        }

    # --- as a separate process (hil_sim.serve) -------------------------------------------------
    def service(self) -> None:
        """Handle whatever arrived; a SYNC steps the plant, publishes its F/T sample, then the drives answer.

        Wall clock (drives.answer_first): the drives answer a SYNC first (F/T sample and TPDOs of
        the state at the SYNC), then the boards run and the plant steps on to the next SYNC.
        """
        before = self.drives.steps
        if self.drives.answer_first:
            self.drives.poll()
            if self._boards_threaded:  # the boards step on their own threads: the relay and scripted events
                if self._run_events():
                    self._prepared_wrench = None  # an event may change what the sensor sees: sample at the SYNC
                self._sync_power()
            else:
                self._step_boards()
        else:
            self._step_boards()
            self._settle_boards()
            self.drives.poll()
        if self.drives.steps != before:
            self.steps += 1

    def publish_step(self) -> None:
        """Called by the drive emulator's SYNC hook between the plant step and the TPDOs."""
        wrench, self._prepared_wrench = self._prepared_wrench, None
        self.ft.publish(wrench)  # None: sampled now

    def serve_wall_clock(self) -> None:
        """Set up for `hil-sim serve` in wall clock: what stands between a SYNC and its TPDOs is the wire.

        The drives answer a SYNC first and the plant then runs on to the next one (answer_first);
        the sensor's sample of that state is computed right after the plant step, so at the SYNC
        the F/T record only has to be sent (the sensor model costs ~100 us, which every TPDO waited
        for); the boards run on threads of their own (start_board_threads).
        """
        self.drives.answer_first = True
        self.drives.on_step = self.publish_step  # the SYNC's F/T record, before the TPDOs
        self.drives.on_advanced = self._prepare_sample
        self.start_board_threads()

    def _prepare_sample(self) -> None:
        self._prepared_wrench = list(self._sensor_sample())  # the sampler reuses its list

    def _step_boards(self) -> None:
        """Scripted events, the e-stop board (and its relay on the amplifiers), the haptic bridge."""
        now = self.clock.ns()
        self._run_events()
        self.estop.step(now)
        self._sync_power()
        if self.haptic_active:
            self.haptic.step(now)

    def _settle_boards(self) -> None:
        """The boards' frames of this step readable when the controller reads (PtyPort.settle).

        On the raw frame path (wall clock) the e-stop board's only when its flags changed (settle_news).
        """
        if self.raw_frames:
            self.estop.settle_news()
        else:
            self.estop.port.settle()
        if self.haptic_active:
            self.haptic.port.settle()

    # --- lockstep -------------------------------------------------------------------------------
    def after_sync(self) -> None:
        """The controller has sent SYNC: boards step, drives advance the plant and answer, F/T publishes."""
        self._step_boards()
        self.drives.poll()
        self.ft_sent = self.ft.publish()
        self._settle_boards()
        self.steps += 1

    def after_write(self) -> None:
        """The controller's RPDOs are on the bus: the drives latch them for the next SYNC.

        On the raw frame path (wall clock) the e-stop board steps once a cycle, in after_sync: a CONTROL frame
        the controller wrote this cycle is read there, and answered before the controller's next poll, as
        when read here (its pty read costs the cycle ~10 us; lockstep keeps both steps, deterministic as before).
        """
        self.drives.poll()
        if not self.raw_frames:
            self.estop.step(self.clock.ns())
        if self._log_buses:
            self._drain_can_log()

    # --- CAN traffic record (the simulator side sees every frame; nothing in the controller's cycle) --
    def start_can_log(self, path: str | Path) -> None:
        """Record every frame on the simulator's buses to `path` (python-can Logger: .log = candump -L).

        In-process, the drive emulator's own buses echo its frames back (receive_own_messages) and
        its tap logs everything it reads: the controller's sends then feed one receiver, not two.
        Other interfaces get a listening bus per channel. The raw frame path (RecordingFrameBus) records
        packed frames in the step and writes them at stop_can_log (hil_sim.frame_log).
        """
        self._can_log = can.Logger(str(path))
        buses = self.drives.buses
        if buses and all(isinstance(b, RecordingFrameBus) for b in buses):
            self._recorder = FrameRecorder(self.clock.seconds)
            for b in buses:
                b.recorder = self._recorder
        elif all(isinstance(b, InprocBus) for b in buses):
            for b in buses:
                b.receive_own_messages = True
            self.drives.tap = self._log_frame
        else:
            self._log_buses = [open_bus(b) for b in self.can_config.buses]

    def watch_frames(self, watch: Callable[[int, bytearray], None] | None) -> bool:
        """On the raw frame path: `watch(bus index, frame)` sees every frame from the controller as the drives
        read it (None: no more). False (nothing set) on the Message path."""
        buses = self.drives.buses
        if not buses or not all(isinstance(b, RecordingFrameBus) for b in buses):
            return False
        for b in buses:
            b.watch = watch
        return True

    def _log_frame(self, b: int, msg: Any) -> None:  # noqa: ANN401 - can.Message
        # the frame is this receiver's own copy (inproc): stamp it with simulated time, as the drain does
        msg.timestamp = self.clock.seconds()
        msg.channel = self.can_config.buses[b].name
        self._can_log.on_message_received(msg)

    def _drain_can_log(self) -> None:
        t = self.clock.seconds()
        for bus, cfg in zip(self._log_buses, self.can_config.buses, strict=True):
            while (msg := bus.recv(0.0)) is not None:
                msg.timestamp = t  # lockstep: frames carry simulated time
                msg.channel = cfg.name
                self._can_log.on_message_received(msg)

    def stop_can_log(self) -> None:
        if self._can_log is not None:
            if self._recorder is not None:
                self.drives.poll()  # what the controller sent since the last step
                for b in self.drives.buses:
                    b.recorder = None
                self._recorder.write(self._can_log, [b.name for b in self.can_config.buses])
                self._recorder = None
            if self.drives.tap is not None:
                self.drives.poll()  # what the controller sent since the last step
                self.drives.tap = None
            if self._log_buses:
                self._drain_can_log()
            self._can_log.stop()
            self._can_log = None
        for bus in self._log_buses:
            bus.shutdown()
        self._log_buses = []

    def _sync_power(self) -> None:
        power = self.estop.amplifier_power
        if power != self._power:
            self._power = power
            self.drives.set_amplifier_power(power)

    def _sensor_sample(self) -> list[float]:
        return self.sampler.update(self.plant.time, self.plant.sensor_wrench)

    # --- scripted plant/device events (fault injection) ------------------------------------------
    def at(self, t_s: float, action: Callable[[], None], name: str) -> None:
        """Run `action` once simulated plant time reaches t_s."""
        self.events.append((t_s, action, name))
        self.events.sort(key=lambda e: e[0])

    def _run_events(self) -> bool:
        """Run the scripted events that are due; True if any ran."""
        ran = False
        while self.events and self.events[0][0] <= self.plant.time:
            _, action, _ = self.events.pop(0)
            action()
            ran = True
        return ran

    # --- free-running (wall clock) ---------------------------------------------------------------
    def start_service_threads(self) -> None:
        """Serve SDO/NMT while the controller's blocking start-up runs (lockstep or not)."""
        self.drives.start_thread()

    def stop_service_threads(self) -> None:
        self.drives.stop_thread()

    def start_board_threads(self) -> None:
        """Wall clock: the e-stop board and the haptic bridge on threads of their own, off the SYNC path.

        On some kernels a pty read or write stalls for milliseconds (measured in this project's
        Firecracker VMs: p99 ~11-14 ms, max 105 ms, against ~10 us typical): on the thread that
        answers SYNCs that delays every drive's TPDO. The pty syscalls release the GIL, so the
        drives go on answering while a board waits. Lockstep keeps them in the step (deterministic).
        """
        self._boards_threaded = True
        self.estop.power_hold_ns = ESTOP_POWER_HOLD_NS
        self.estop.start()
        if self.haptic_active:
            self.haptic.start()

    def close(self) -> None:
        self.stop_can_log()
        for part in (self.drives, self.ft, self.estop, self.haptic):
            with contextlib.suppress(Exception):  # closing everything regardless
                part.close()

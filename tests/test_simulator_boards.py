"""The simulator process in wall clock (Simulator.serve_wall_clock): the boards (e-stop, haptic) run on
their own threads, so a pty write that stalls (they do, for milliseconds, on some kernels) never
delays the drives' answer to a SYNC; and the F/T sample is computed after the plant step, not
between a SYNC and its TPDOs. Deterministic: the stall is a write blocked on an event, not a timing."""

from __future__ import annotations

import threading

from drivers.canopen402.driver import LegDrives
from hil_sim.simulator import Simulator
from rtcontrol.core.clock import MonotonicClock
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.runs.setup import Setup

FREE = CONFIG_DIR / "experiments" / "free-space-precision.yaml"


def _simulator() -> tuple[Simulator, LegDrives]:
    """The simulator in wall clock and the controller's real drive driver, started (SDO set-up, NMT)."""
    s = Setup.load(FREE, CONFIG_DIR)
    clock = MonotonicClock()
    sim = Simulator(s.platform_file, s.devices, s.experiment.environment, s.law.dt, clock=clock)
    drives = LegDrives.from_config(sim.can_config, s.platform, s.law.dt, clock_ns=clock.ns)
    sim.start_service_threads()
    try:
        drives.start(enable=False)
    finally:
        sim.stop_service_threads()
    return sim, drives


def _syncs_answered_while_the_board_is_stuck(sim: Simulator, drives: LegDrives, syncs: int = 3) -> int:
    """How many of `syncs` SYNCs every drive answered while the e-stop board's pty write was blocked.

    A thread runs hil-sim serve's loop (service() over and over) as in the simulator process.
    """
    entered, release, stop = threading.Event(), threading.Event(), threading.Event()

    def stuck_write(data: bytes | bytearray) -> int:
        entered.set()
        release.wait(60.0)
        return len(data)

    sim.estop.port.write = stuck_write  # type: ignore[method-assign]
    sim.estop._next_hb_ns = None  # its STATUS is due at once

    def serve() -> None:
        while not stop.is_set():
            sim.service()

    worker = threading.Thread(target=serve, daemon=True)
    worker.start()
    answered = 0
    try:
        assert entered.wait(10.0), "the e-stop board never wrote its STATUS"
        for _ in range(syncs):
            drives.send_sync()
            answered += drives.collect(drives.clock_ns() + 2_000_000_000).all_fresh  # a hang's bound, not a speed
    finally:
        stop.set()
        release.set()
        worker.join(10.0)
    return answered


def test_wall_clock_drives_answer_a_sync_while_a_board_write_is_stuck() -> None:
    sim, drives = _simulator()
    try:
        sim.serve_wall_clock()
        assert _syncs_answered_while_the_board_is_stuck(sim, drives) == 3
    finally:
        drives.close()
        sim.close()


def test_without_board_threads_the_stuck_write_holds_the_answer_back() -> None:
    # the control experiment: the same stall on the SYNC thread keeps service() from returning
    sim, drives = _simulator()
    try:
        sim.drives.answer_first = True  # serve_wall_clock without its board threads
        # service() steps the board inline after answering: at most the SYNC before the stall is answered
        assert _syncs_answered_while_the_board_is_stuck(sim, drives) <= 1
    finally:
        drives.close()
        sim.close()


def test_wall_clock_the_sensor_sample_is_taken_after_the_plant_step_not_at_the_sync() -> None:
    sim, drives = _simulator()
    calls: list[str] = []
    real = sim._sensor_sample

    def sample() -> list[float]:
        calls.append("sample")
        return real()

    sim._sensor_sample = sample  # type: ignore[method-assign]
    sent: list[object] = []
    publish = sim.ft.publish
    sim.ft.publish = lambda wrench=None: sent.append(wrench) or publish(wrench)  # type: ignore[method-assign]
    try:
        sim.serve_wall_clock()
        for _ in range(4):
            drives.send_sync()
            sim.service()
            assert drives.collect(None).all_fresh
        # the first SYNC samples at once; after that each SYNC sends the sample its plant step prepared
        assert sent[0] is None and all(isinstance(w, list) and len(w) == 6 for w in sent[1:])
        # one sample per plant step, taken in the step (the first SYNC's by the emulator's own source)
        assert len(sent) == 4 and len(calls) == sim.drives.steps == 4
    finally:
        drives.close()
        sim.close()

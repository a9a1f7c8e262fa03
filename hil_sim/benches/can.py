"""`can_cycle_us`: the controller side of one CAN cycle (drivers.canopen402), on the in-process `inproc` bus.

Timed per cycle: send_sync (drain + SYNC on 3 buses, heartbeat when due) + collect (6 TPDO decodes)
+ write (6 RPDO encodes and sends). The emulated drives answer between the timed parts, untimed.
The same cycle on python-can `virtual` is `can_cycle_virtual_us` (its send deep-copies every frame
and goes through queue.Queue); `can_cycle_driver_only_us` is the cycle on a no-op bus (our code).
`python -m hil_sim.benches.can --profile` splits the inproc cycle into its three calls.
"""

from __future__ import annotations

import statistics
import sys
import time

import can

from drivers.canbus_inproc import InprocBus
from hil_sim.rigs import LockstepRig, rig_on


def _cycle_samples(interface: str, cycles: int) -> tuple[list[int], list[int], list[int], LockstepRig]:
    """Per-cycle ns of send_sync, collect and write on a brought-up rig; returns the rig, still open."""
    rig = rig_on(interface)
    try:
        rig.bring_up()
        d, emu, clock = rig.drives, rig.emulator, rig.clock
        volts = [0.1] * 6
        ns = time.perf_counter_ns
        t_sync, t_collect, t_write = [], [], []
        for _ in range(cycles):
            clock.advance(rig.period_ns)
            t0 = ns()
            d.send_sync()
            t1 = ns()
            emu.poll()
            t2 = ns()
            d.collect(None)
            t3 = ns()
            d.write(volts)
            t4 = ns()
            emu.poll()
            t_sync.append(t1 - t0)
            t_collect.append(t3 - t2)
            t_write.append(t4 - t3)
        if d.health().tpdo_missing != (0,) * 6:
            raise RuntimeError(f"CAN bench on {interface} lost TPDOs; figures would be meaningless")
    except BaseException:
        rig.close()
        raise
    return t_sync, t_collect, t_write, rig


def _cycle(interface: str, cycles: int) -> tuple[float, LockstepRig]:
    t_sync, t_collect, t_write, rig = _cycle_samples(interface, cycles)
    return statistics.median(a + b + c for a, b, c in zip(t_sync, t_collect, t_write, strict=True)) / 1000.0, rig


def bench(cycles: int = 3000) -> dict[str, float]:
    inproc, rig = _cycle("inproc", cycles)
    try:
        own = _driver_only(rig.drives, cycles)
    finally:
        rig.close()
    virtual, rig = _cycle("virtual", cycles)
    rig.close()
    return {
        "can_cycle_us": inproc,  # on drivers.canbus_inproc (the in-process bus the HIL runs use)
        "can_cycle_virtual_us": virtual,  # the same on python-can `virtual`
        "can_cycle_driver_only_us": own,  # same cycle on a no-op bus: our codecs and bookkeeping
        "can_inproc_send_us": _send("inproc", cycles),  # one inproc send (one light copy): the floor
        "can_virtual_send_us": _send("virtual", cycles),  # one python-can virtual send (deep-copies the frame)
    }


def profile(cycles: int = 3000) -> dict[str, float]:
    """Medians (us) of the inproc cycle's parts, and of the driver-only cycle's parts on a no-op bus."""
    t_sync, t_collect, t_write, rig = _cycle_samples("inproc", cycles)
    try:
        out = {
            "send_sync_us": statistics.median(t_sync) / 1000.0,
            "collect_us": statistics.median(t_collect) / 1000.0,
            "write_us": statistics.median(t_write) / 1000.0,
        }
        for k, v in _driver_only_parts(rig.drives, cycles).items():
            out[f"driver_only_{k}"] = v
    finally:
        rig.close()
    return out


class _ReplayBus:
    """A bus stub: send is a no-op, recv replays one cycle's TPDOs. Isolates the driver's own cost."""

    def __init__(self, frames: list) -> None:  # noqa: ANN001
        self.frames = frames
        self.queue: list = []

    def send(self, msg, timeout=None) -> None:  # noqa: ANN001
        if msg.arbitration_id == 0x80:
            self.queue = list(self.frames)

    def recv(self, timeout=None):  # noqa: ANN001, ANN201
        return self.queue.pop() if self.queue else None

    def shutdown(self) -> None:
        pass


def _replay_buses(d) -> list:  # noqa: ANN001
    return [
        _ReplayBus([
            can.Message(arbitration_id=0x180 + d.node_ids[leg], data=bytes([0x37, 2, 0, 0, 0, 0, 0, 0]))
            for leg in range(d.n) if d._bus_of[leg] == b
        ])
        for b in range(len(d.buses))
    ]  # fmt: skip


def _driver_only(d, cycles: int) -> float:  # noqa: ANN001
    real = d.buses
    d.buses = _replay_buses(d)
    ns = time.perf_counter_ns
    volts = [0.1] * d.n
    samples = []
    try:
        for _ in range(cycles):
            t0 = ns()
            d.send_sync()
            d.collect(None)
            d.write(volts)
            samples.append(ns() - t0)
    finally:
        d.buses = real
    return statistics.median(samples) / 1000.0


def _driver_only_parts(d, cycles: int) -> dict[str, float]:  # noqa: ANN001
    real = d.buses
    d.buses = _replay_buses(d)
    ns = time.perf_counter_ns
    volts = [0.1] * d.n
    parts: dict[str, list[int]] = {"send_sync_us": [], "collect_us": [], "write_us": []}
    try:
        for _ in range(cycles):
            t0 = ns()
            d.send_sync()
            t1 = ns()
            d.collect(None)
            t2 = ns()
            d.write(volts)
            t3 = ns()
            parts["send_sync_us"].append(t1 - t0)
            parts["collect_us"].append(t2 - t1)
            parts["write_us"].append(t3 - t2)
    finally:
        d.buses = real
    return {k: statistics.median(v) / 1000.0 for k, v in parts.items()}


def _send(interface: str, cycles: int) -> float:
    def bus() -> can.BusABC:
        if interface == "inproc":
            return InprocBus("bench-send")
        return can.Bus(interface=interface, channel="bench-send")

    with bus() as tx, bus() as rx:
        msg = can.Message(arbitration_id=0x201, data=bytearray(4), is_extended_id=False)
        ns = time.perf_counter_ns
        samples = []
        for _ in range(cycles):
            t0 = ns()
            tx.send(msg, 0.0)
            samples.append(ns() - t0)
            rx.recv(0.0)
    return statistics.median(samples) / 1000.0


if __name__ == "__main__":
    print(profile() if "--profile" in sys.argv[1:] else bench())

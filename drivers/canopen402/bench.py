"""`can_cycle_us`: the controller side of one CAN cycle on python-can `virtual`.

Timed per cycle: send_sync (drain + SYNC on 3 buses, heartbeat when due) + collect (6 TPDO decodes)
+ write (6 RPDO encodes and sends). The emulated drives answer between the timed parts, untimed.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

CONFIG = Path(__file__).resolve().parents[2] / "config"


def bench(cycles: int = 3000) -> dict[str, float]:
    from drivers.canopen402.config import load_can_config
    from hil_sim.drive_emulator import LockstepRig
    from rtcontrol.platform import Platform

    rig = LockstepRig(load_can_config(CONFIG / "devices.yaml"), Platform.from_yaml(CONFIG / "platform.yaml"))
    try:
        rig.bring_up()
        d, emu, clock = rig.drives, rig.emulator, rig.clock
        volts = [0.1] * 6
        ns = time.perf_counter_ns
        samples = []
        for _ in range(cycles):
            clock.advance(rig.period_s)
            t0 = ns()
            d.send_sync()
            t1 = ns()
            emu.poll()
            t2 = ns()
            d.collect(None)
            d.write(volts)
            t3 = ns()
            emu.poll()
            samples.append((t1 - t0) + (t3 - t2))
        if d.health().tpdo_missing != (0,) * 6:
            raise RuntimeError("CAN bench lost TPDOs; figures would be meaningless")
        own = _driver_only(d, cycles)
        send = _virtual_send(cycles)
        return {
            "can_cycle_us": statistics.median(samples) / 1000.0,
            "can_cycle_driver_only_us": own,  # same cycle on a no-op bus: our codecs and bookkeeping
            "can_virtual_send_us": send,  # one python-can virtual send (deep-copies the frame): the floor
        }
    finally:
        rig.close()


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


def _driver_only(d, cycles: int) -> float:  # noqa: ANN001
    import can

    real = d.buses
    d.buses = [
        _ReplayBus([
            can.Message(arbitration_id=0x180 + d.node_ids[leg], data=bytes([0x37, 2, 0, 0, 0, 0, 0, 0]))
            for leg in range(d.n) if d._bus_of[leg] == b
        ])
        for b in range(len(real))
    ]  # fmt: skip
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


def _virtual_send(cycles: int) -> float:
    import can

    with (
        can.Bus(interface="virtual", channel="bench-send") as tx,
        can.Bus(interface="virtual", channel="bench-send") as rx,
    ):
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
    print(bench())

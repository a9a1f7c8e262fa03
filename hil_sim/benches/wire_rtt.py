"""SYNC -> last TPDO against `hil-sim serve` in wall clock, from a bare CAN client: the bus model checked.

    python -m hil_sim.benches.wire_rtt [--seconds 10] [--no-wire-time] [--exact-stuffing] [--json]

Starts the simulator process (SocketCAN vcan when the kernel has it, else localcan), starts the
drives (NMT), then at 1 kHz sends SYNC on every bus, waits for each drive's TPDO and answers with
its RPDO, as the controller's cycle does, with nothing else in the cycle. Prints the measured SYNC
-> last TPDO distribution beside the wire time the bus model predicts (the figure check-config
prints: SYNC + the bus's TPDOs at its bitrate, worst-case stuffing) and the simulator's own split
of the round trip (`hil-sim serve --stats`).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import can
import numpy as np

from drivers.canopen402 import codecs as cc
from drivers.canopen402.bus import open_bus
from drivers.canopen402.config import load_can_config
from drivers.canopen402.driver import LegDrives
from hil_sim.frame_time import frame_bits
from hil_sim.spawn import SimulatorChild, local_config, vcan_missing
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.model.platform import Platform


def _config(work: Path) -> tuple[Path, str]:
    cfg = load_can_config(CONFIG_DIR / "devices.yaml")
    if all(b.interface == "socketcan" for b in cfg.buses) and vcan_missing([b.channel for b in cfg.buses]):
        return local_config(CONFIG_DIR, work / "config"), "localcan"
    return CONFIG_DIR, cfg.buses[0].interface


def measure(seconds: float, wire_time: bool = True, exact: bool = False, period_s: float = 0.001) -> dict:
    with tempfile.TemporaryDirectory(prefix="wire-rtt-") as tmp:
        cfg_dir, transport = _config(Path(tmp))
        cfg = load_can_config(cfg_dir / "devices.yaml")
        stats_file = Path(tmp) / "stats.json"
        extra = ("--stats", str(stats_file)) + (() if wire_time else ("--no-wire-time",)) + (
            ("--exact-stuffing",) if exact else ())
        exp = cfg_dir / "experiments" / "fig9-sponge-5N.yaml"
        with SimulatorChild(cfg_dir, exp, lockstep=False, extra_args=extra):
            buses = [open_bus(b) for b in cfg.buses]
            nodes = [[d.node_id for d in cfg.drives if d.bus == b.name] for b in cfg.buses]
            # the controller's driver configures the drives' PDOs over SDO and starts them; the cycle is ours
            driver = LegDrives.from_config(cfg, Platform.from_yaml(cfg_dir / "platform.yaml"), period_s,
                                           clock_ns=time.monotonic_ns)
            try:
                driver.start(enable=False)
                rtt, missing = _cycles(buses, nodes, seconds, period_s)
            finally:
                driver.close()
                for bus in buses:
                    bus.shutdown()
        sim = json.loads(stats_file.read_text()) if stats_file.exists() else {}
    model = {b.name: round((frame_bits(0) + len(n) * frame_bits(cc.TPDO1_DLC)) / b.bitrate * 1e6, 1)
             for b, n in zip(cfg.buses, nodes, strict=True)}
    a = np.asarray(rtt) if rtt else np.zeros(1)
    return {
        "transport": transport,
        "wire_time": wire_time,
        "cycles": len(rtt) + missing,
        "cycles_missing_a_tpdo": missing,
        "sync_to_last_tpdo_us": {"p50": round(float(np.percentile(a, 50)), 1),
                                 "p99": round(float(np.percentile(a, 99)), 1), "max": round(float(a.max()), 1)},
        "modelled_us": model,
        "simulator": sim,
    }


def _cycles(buses: list[can.BusABC], nodes: list[list[int]], seconds: float, period_s: float) -> tuple[list, int]:
    for bus in buses:
        while bus.recv(0.0) is not None:
            pass
    sync = can.Message(arbitration_id=cc.COB_SYNC, data=b"", is_extended_id=False)
    rpdos = [[can.Message(arbitration_id=cc.COB_RPDO1 + n, data=bytes(cc.RPDO1_DLC), is_extended_id=False)
              for n in ns] for ns in nodes]
    want = [{cc.COB_TPDO1 + n for n in ns} for ns in nodes]
    rtt: list[float] = []
    missing = 0
    cycles = int(seconds / period_s)
    t_next = time.monotonic() + period_s
    for _ in range(cycles):
        while (left := t_next - time.monotonic()) > 0:
            if left > 0.0003:
                time.sleep(left - 0.0002)
        t_next += period_s
        for bus in buses:  # what came after the last cycle's deadline is not this cycle's (the driver drains too)
            while bus.recv(0.0) is not None:
                pass
        t0 = time.monotonic()
        for bus in buses:
            bus.send(sync)
        seen = [set() for _ in buses]
        last = 0.0
        deadline = t0 + 0.9 * period_s
        while any(s != w for s, w in zip(seen, want, strict=True)) and time.monotonic() < deadline:
            for k, bus in enumerate(buses):
                msg = bus.recv(0.0)
                if msg is not None and msg.arbitration_id in want[k]:
                    seen[k].add(msg.arbitration_id)
                    last = time.monotonic()
        if all(s == w for s, w in zip(seen, want, strict=True)):
            rtt.append((last - t0) * 1e6)
        else:
            missing += 1
        for bus, out in zip(buses, rpdos, strict=True):
            for m in out:
                bus.send(m)
    return rtt, missing


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m hil_sim.benches.wire_rtt", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--no-wire-time", action="store_true")
    p.add_argument("--exact-stuffing", action="store_true")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    r = measure(a.seconds, not a.no_wire_time, a.exact_stuffing)
    if a.json:
        print(json.dumps(r, sort_keys=True))
        return
    m = r["sync_to_last_tpdo_us"]
    model = max(r["modelled_us"].values())
    print(f"SYNC -> last TPDO over {r['transport']} ({'wire time modelled' if r['wire_time'] else 'no wire model'}): "
          f"p50 {m['p50']} p99 {m['p99']} max {m['max']} us; model {model} us (p50 {m['p50'] / model - 1:+.1%}); "
          f"{r['cycles_missing_a_tpdo']} of {r['cycles']} cycles missed a TPDO within 0.9 periods")
    print("simulator:", json.dumps(r["simulator"], sort_keys=True))


if __name__ == "__main__":
    main()

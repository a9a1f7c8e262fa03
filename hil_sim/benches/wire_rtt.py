"""SYNC -> last TPDO against `hil-sim serve` in wall clock, from a bare CAN client: the bus model checked.

    python -m hil_sim.benches.wire_rtt [--seconds 10] [--no-wire-time] [--exact-stuffing] [--json] [--no-realtime]

Starts the simulator process (SocketCAN vcan when the kernel has it, else localcan), starts the
drives (NMT) with the controller's driver, then at 1 kHz sends SYNC on every bus, waits for each
drive's TPDO and answers with its RPDO on the driver's raw frame path, as the controller's cycle
does, with nothing else in the cycle. The two processes are placed as `rtcontrol qualify` places
them (this client SCHED_FIFO 80 on the last CPU, the simulator SCHED_FIFO 79 on the others) unless
`--no-realtime`. Prints the measured SYNC -> last TPDO distribution (from the first bus's SYNC, as
the controller measures it, and each bus from its own SYNC's send) beside the wire time the bus
model predicts (the figure check-config prints: SYNC + the bus's TPDOs at its bitrate, worst-case
stuffing) and the simulator's own split of the round trip (`hil-sim serve --stats`).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import select
import tempfile
import time
from pathlib import Path

import can
import numpy as np

from drivers.canopen402 import codecs as cc
from drivers.canopen402 import rawframes as rf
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


def measure(seconds: float, wire_time: bool = True, exact: bool = False, period_s: float = 0.001,
            realtime: bool = True) -> dict:
    """`realtime`: as qualify places the two processes (when permitted): this client SCHED_FIFO 80 on the last
    CPU, the simulator SCHED_FIFO 79 on the others."""
    with tempfile.TemporaryDirectory(prefix="wire-rtt-") as tmp:
        cfg_dir, transport = _config(Path(tmp))
        cfg = load_can_config(cfg_dir / "devices.yaml")
        stats_file = Path(tmp) / "stats.json"
        extra = ("--stats", str(stats_file)) + (() if wire_time else ("--no-wire-time",)) + (
            ("--exact-stuffing",) if exact else ())
        exp = cfg_dir / "experiments" / "fig9-sponge-5N.yaml"
        placed: list[str] = []
        with SimulatorChild(cfg_dir, exp, lockstep=False, extra_args=extra,
                            fifo_priority=SIM_PRIORITY if realtime else 0) as sim:
            if realtime:
                placed = _place(sim)
            nodes = [[d.node_id for d in cfg.drives if d.bus == b.name] for b in cfg.buses]
            # the controller's driver configures the drives' PDOs over SDO and starts them; the cycle is ours
            driver = LegDrives.from_config(cfg, Platform.from_yaml(cfg_dir / "platform.yaml"), period_s,
                                           clock_ns=time.monotonic_ns)
            try:
                driver.start(enable=False)
                gc.collect()
                gc.freeze()
                gc.disable()
                try:
                    # the driver's own buses (no second receiver on the simulator's frames), its notifier stopped
                    rtt, per_bus, sends, missing = _cycles(driver.buses, nodes, seconds, period_s)
                finally:
                    gc.enable()
                    gc.unfreeze()
            finally:
                driver.close()
        sim_stats = json.loads(stats_file.read_text()) if stats_file.exists() else {}
    model = {b.name: round((frame_bits(0) + len(n) * frame_bits(cc.TPDO1_DLC)) / b.bitrate * 1e6, 1)
             for b, n in zip(cfg.buses, nodes, strict=True)}
    return {
        "transport": transport,
        "wire_time": wire_time,
        "placement": placed,
        "cycles": len(rtt) + missing,
        "cycles_missing_a_tpdo": missing,
        "sync_to_last_tpdo_us": _pct(rtt),
        "per_bus_sync_to_last_tpdo_us": _pct(per_bus),
        "sync_sends_us": _pct(sends),
        "modelled_us": model,
        "simulator": sim_stats,
    }


SIM_PRIORITY, CLIENT_PRIORITY = 79, 80  # as qualify: the simulator one below the loop


def _place(sim: SimulatorChild) -> list[str]:
    """This client SCHED_FIFO on the last CPU, every thread of the simulator on the others (best effort)."""
    done = []
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) > 1 and sim.proc is not None:
        mine, others = {cpus[-1]}, set(cpus[:-1])
        try:
            for tid in os.listdir(f"/proc/{sim.proc.pid}/task"):
                os.sched_setaffinity(int(tid), others)
            os.sched_setaffinity(0, mine)
            done.append(f"client on CPU {cpus[-1]}, simulator on {','.join(map(str, sorted(others)))}")
        except OSError as exc:
            done.append(f"affinity not set: {exc}")
    if sim.fifo:
        done.append(f"simulator SCHED_FIFO {SIM_PRIORITY}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(CLIENT_PRIORITY))
        done.append(f"client SCHED_FIFO {CLIENT_PRIORITY}")
    except (OSError, AttributeError) as exc:
        done.append(f"client SCHED_FIFO not set: {exc}")
    return done


def _pct(values: list[float]) -> dict:
    a = np.asarray(values) if values else np.zeros(1)
    return {"p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1),
            "max": round(float(a.max()), 1)}


def _cycles(buses: list[can.BusABC], nodes: list[list[int]], seconds: float,
            period_s: float) -> tuple[list[float], list[float], list[float], int]:
    """The controller's cycle on raw frames (drivers.canopen402.rawframes), nothing else in it.

    Returns per cycle SYNC (first bus's send) -> last TPDO of all buses, and the largest over the buses
    of each bus's own SYNC send -> its last TPDO (what the per-bus wire model predicts), and how many
    cycles missed a TPDO within 0.9 periods, and per cycle the time the SYNC sends took."""
    eps = [rf.raw_endpoint(bus) for bus in buses]
    fds = [bus.fileno() for bus in buses]
    buf = bytearray(rf.FRAME_SIZE)
    sync = rf.frame(cc.COB_SYNC)
    rpdos = [[rf.frame(cc.COB_RPDO1 + n, bytes(cc.RPDO1_DLC)) for n in ns] for ns in nodes]
    want = [{cc.COB_TPDO1 + n for n in ns} for ns in nodes]
    nb = len(buses)

    def drain(k: int) -> int:
        """Read bus k's waiting frames; returns how many of its TPDOs came."""
        got = 0
        rx = eps[k].rx.recv_into
        while True:
            try:
                n = rx(buf, rf.FRAME_SIZE, rf.MSG_DONTWAIT)
            except BlockingIOError:
                return got
            if n == rf.FRAME_SIZE and rf.HEAD.unpack_from(buf, 0)[0] in want[k]:
                got += 1
            elif n != rf.FRAME_SIZE:
                eps[k].datagram(buf, n)

    rtt: list[float] = []
    per_bus: list[float] = []
    sends: list[float] = []
    missing = 0
    cycles = int(seconds / period_s)
    clock = time.monotonic_ns
    period_ns = round(period_s * 1e9)
    t_next = clock() + period_ns
    sent = [0] * nb
    last = [0] * nb
    for _ in range(cycles):
        left = t_next - clock()
        if left > 0:
            time.sleep(left * 1e-9)
        t_next += period_ns
        for k in range(nb):  # what came after the last cycle's deadline is not this cycle's (the driver drains too)
            drain(k)
        for k in range(nb):
            sent[k] = clock()
            eps[k].send(sync)
        sends.append((clock() - sent[0]) / 1000)
        todo = [len(w) for w in want]
        deadline = sent[0] + int(0.9 * period_ns)
        first = True
        while any(todo) and clock() < deadline:
            if first:  # sleep for the first TPDO, then poll for the rest, as the driver's tpdo_wait: block
                select.select(fds, (), (), max(0, deadline - clock()) * 1e-9)
                first = False
            for k in range(nb):
                if todo[k] and (got := drain(k)):
                    todo[k] = max(0, todo[k] - got)
                    if not todo[k]:
                        last[k] = clock()
        if not any(todo):
            rtt.append((max(last) - sent[0]) / 1000)
            per_bus.append(max(last[k] - sent[k] for k in range(nb)) / 1000)
        else:
            missing += 1
        for k in range(nb):
            for f in rpdos[k]:
                eps[k].send(f)
    return rtt, per_bus, sends, missing


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m hil_sim.benches.wire_rtt", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--no-wire-time", action="store_true")
    p.add_argument("--exact-stuffing", action="store_true")
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-realtime", action="store_true", help="leave both processes SCHED_OTHER and unpinned")
    a = p.parse_args()
    r = measure(a.seconds, not a.no_wire_time, a.exact_stuffing, realtime=not a.no_realtime)
    if a.json:
        print(json.dumps(r, sort_keys=True))
        return
    m, pb = r["sync_to_last_tpdo_us"], r["per_bus_sync_to_last_tpdo_us"]
    model = max(r["modelled_us"].values())
    print(f"SYNC -> last TPDO over {r['transport']} ({'wire time modelled' if r['wire_time'] else 'no wire model'}): "
          f"p50 {m['p50']} p99 {m['p99']} max {m['max']} us; model {model} us (p50 {m['p50'] / model - 1:+.1%}); "
          f"{r['cycles_missing_a_tpdo']} of {r['cycles']} cycles missed a TPDO within 0.9 periods")
    print(f"each bus's SYNC -> its last TPDO (worst bus): p50 {pb['p50']} p99 {pb['p99']} max {pb['max']} us "
          f"(p50 {pb['p50'] / model - 1:+.1%} on the model)")
    print(f"the SYNC sends on every bus took p50 {r['sync_sends_us']['p50']} p99 {r['sync_sends_us']['p99']} us")
    print("placement:", "; ".join(r["placement"]) or "none (SCHED_OTHER, unpinned)")
    print("simulator:", json.dumps(r["simulator"], sort_keys=True))


if __name__ == "__main__":
    main()

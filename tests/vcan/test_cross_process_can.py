"""The leg-drive driver against the emulated drives in ANOTHER PROCESS, over real SocketCAN vcan0..2.

Runs where SocketCAN vcan exists (a lab PC, or the VM of tests/vcan/vm.py); skipped elsewhere with
the reason, unless RTCONTROL_VCAN=1 (set by the launcher), which turns a missing vcan into a failure
(tests/vcan/vcan_presence.py, through conftest.py).

Lockstep across processes: the child (`python -m hil_sim.can_sim_main --lockstep`) keeps its drives'
time as SYNC count x period; this process keeps the driver's time with a manual clock advanced one
period per cycle, so heartbeats and timeouts are the same on both sides however slowly the VM runs.
Each cycle waits as the loop's lockstep against a simulator process does (`wait_for_feedback`:
blocking in select() until the six TPDOs of this SYNC are in or a generous wall-clock time has
passed), then collects without a deadline.
"""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from drivers.canopen402 import codecs as cc
from drivers.canopen402.config import load_can_config
from drivers.canopen402.driver import DriveEventKind as FaultKind
from drivers.canopen402.driver import LegDrives
from drivers.canopen402.rawframes import SocketcanEndpoint
from drivers.canopen402.statemachine import State402
from hil_sim.drive_emulator import FirstOrderLegs
from rtcontrol.core.clock import SteppedClock
from rtcontrol.model.platform import Platform

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "config"
CHANNELS = ("vcan0", "vcan1", "vcan2")
PERIOD = 0.001
OE = State402.OPERATION_ENABLED
STARTUP_S = 300.0  # a child Python importing numpy + canopen takes ~25 s in the emulated VM
CYCLE_WAIT_S = 5.0  # real-clock deadline per cycle when every drive should answer (VM hiccups)


@pytest.fixture(scope="module")
def platform():
    return Platform.from_yaml(CONFIG / "platform.yaml")


@pytest.fixture(scope="module")
def cfg():
    c = load_can_config(CONFIG / "devices.yaml")
    assert [(b.interface, b.channel) for b in c.buses] == [("socketcan", ch) for ch in CHANNELS]
    return c


class Candump:
    """`candump -L vcan0` into a file, line-buffered; started (and confirmed listening) before the exchange."""

    PROBE = 0x7FF  # no node owns it

    def __init__(self, path: Path) -> None:
        self.path = path
        self._f = path.open("wb")
        self.proc = subprocess.Popen(["stdbuf", "-oL", "candump", "-L", "vcan0"], stdout=self._f)
        deadline = time.monotonic() + STARTUP_S
        with can.Bus(interface="socketcan", channel="vcan0") as bus:
            while f"{self.PROBE:03X}#" not in path.read_text():
                assert self.proc.poll() is None, "candump exited"
                assert time.monotonic() < deadline, "candump never showed the probe frame"
                bus.send(can.Message(arbitration_id=self.PROBE, data=b"\x01", is_extended_id=False))
                time.sleep(0.5)

    def stop(self) -> list[can.Message]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(timeout=60)
            self._f.close()
        return list(can.LogReader(str(self.path)))


class Sim:
    """The emulated drives in a child process; `stats()` stops it and returns its counters."""

    def __init__(self) -> None:
        cmd = [sys.executable, "-m", "hil_sim.can_sim_main", "--lockstep", "--max-seconds", "900"]
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True)
        line = self._line_starting("ready ")
        self.ready = json.loads(line.removeprefix("ready "))

    def _line_starting(self, prefix: str) -> str:
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.proc.stdout], [], [], 1.0)
            if r:
                line = self.proc.stdout.readline()
                if not line:
                    break
                if line.startswith(prefix):
                    return line.strip()
        raise AssertionError(f"emulator process: no {prefix!r} line (exit status {self.proc.poll()})")

    def stats(self) -> dict:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=120)
        line = next(x for x in out.splitlines() if x.startswith("stats "))
        return json.loads(line.removeprefix("stats "))


class Controller:
    """LegDrives on socketcan with a manual clock; `step` is one lockstep control cycle."""

    def __init__(self, cfg, platform) -> None:  # noqa: ANN001
        from drivers.canopen402.bus import open_buses

        buses = open_buses(cfg)
        self.clock = SteppedClock()  # one period per cycle, however long the VM takes to answer
        self.period_ns = round(PERIOD * 1e9)
        self.drives = LegDrives.from_config(cfg, platform, PERIOD, buses=buses, clock_ns=self.clock.ns)

    def step(self, volts=None, wait_s: float = CYCLE_WAIT_S):  # noqa: ANN001, ANN201 - LegFeedback
        """As the loop's lockstep against a simulator process: wait (real time) for this SYNC's TPDOs, collect."""
        d = self.drives
        self.clock.advance(self.period_ns)
        d.send_sync()
        d.wait_for_feedback(wait_s)  # blocks in select() on the bus sockets; False (then collect reports it) if late
        fb = d.collect(None)
        d.write(volts if volts is not None else d._zeros)
        return fb


@pytest.fixture(scope="module")
def candump(tmp_path_factory):
    dump = Candump(tmp_path_factory.mktemp("candump") / "vcan0.log")
    yield dump
    dump.stop()


@pytest.fixture(scope="module")
def sim(candump):  # candump first: it records the start-up too
    s = Sim()
    yield s
    s.stats()


@pytest.fixture(scope="module")
def ctl(sim, cfg, platform):
    import canopen.sdo.client

    # SDO answers come from another process in a slow VM: canopen's 0.3 s default is too short there.
    old = canopen.sdo.client.SdoClient.RESPONSE_TIMEOUT
    canopen.sdo.client.SdoClient.RESPONSE_TIMEOUT = 10.0
    c = Controller(cfg, platform)
    try:
        c.drives.start(timeout_s=120.0)
    finally:
        canopen.sdo.client.SdoClient.RESPONSE_TIMEOUT = old
    yield c
    c.drives.close()


def test_500_lockstep_cycles_across_processes_without_a_missing_frame(ctl, platform):
    # the cycle's frames go over each python-can bus's own CAN_RAW socket, not as Messages
    for ep, bus in zip(ctl.drives.endpoints, ctl.drives.buses, strict=True):
        assert isinstance(ep, SocketcanEndpoint) and ep.rx is bus.socket
    mpc = platform.actuator.metres_per_count
    for k in range(300):  # at rest (after whatever ran before), with zeros written the last 2 cycles
        fb = ctl.step()
        if k >= 2 and fb.all_fresh and not any(fb.velocity_m_per_s):
            break
    assert fb.all_fresh and fb.all_enabled
    assert max(abs(v) for v in fb.velocity_m_per_s) == 0.0
    ctl.drives.drain_events()
    before = ctl.drives.health()
    rest = list(fb.length_m)
    # the same plant in this process, fed the same voltages through the drives' two-cycle pipeline:
    # the RPDO of cycle k is latched at SYNC k+1 and drives the period the plant advances at SYNC k+2
    model = FirstOrderLegs.from_platform(platform, lengths=rest)
    for i in range(6):
        model.set_amplifier_enabled(i, True)
    volts = [0.5, -0.5, 0.2, -0.2, 0.1, 0.0]
    sent = [[0.0] * 6, [0.0] * 6]
    worst = 0.0
    n = 500
    for k in range(n):
        model.set_voltages(sent[-2])
        model.advance(PERIOD)
        u = volts if k < n // 2 else [-v for v in volts]
        fb = ctl.step(u)
        sent.append(u)
        assert fb.all_fresh, f"cycle {k}: TPDOs missing from legs {[i + 1 for i in range(6) if not fb.fresh[i]]}"
        assert fb.sync_to_last_tpdo_ns > 0
        expected = model.leg_lengths()
        worst = max(worst, *(abs(fb.length_m[i] - expected[i]) for i in range(6)))
        if k == n // 2 - 1:
            moved = [fb.length_m[i] - rest[i] for i in range(6)]
    h = ctl.drives.health()
    assert [h.tpdo_received[i] - before.tpdo_received[i] for i in range(6)] == [n] * 6
    assert h.tpdo_missing == before.tpdo_missing and h.tpdo_late == before.tpdo_late
    assert h.tpdo_duplicate == (0,) * 6 and h.malformed == (0,) * 6 and h.tx_errors == (0,) * 3
    assert h.state == (OE,) * 6 and h.nmt_state == (cc.NMT_STATE_OPERATIONAL,) * 6
    assert ctl.drives.drain_events() == []
    assert worst <= 2 * mpc, f"feedback off the in-process model by {worst / mpc:.1f} counts"
    assert moved[0] > 1e-3 and moved[1] < -1e-3 and moved[0] > moved[2] > moved[4] > 0  # the commands moved them
    assert moved[5] == pytest.approx(0.0, abs=mpc)  # the 0 V leg stayed
    assert fb.length_m[0] < rest[0] + moved[0] - 1e-3  # and the reversed commands brought leg 1 back


def test_candump_records_the_exchange_at_the_expected_ids_and_python_can_reads_it(candump, ctl, tmp_path):
    for _ in range(40):  # > 2 controller heartbeat periods, > 3 drive heartbeat periods
        assert ctl.step([0.3] * 6).all_fresh
    frames = candump.stop()
    assert frames, "candump recorded nothing"
    assert {m.channel for m in frames} == {"vcan0"}
    by_id: dict[int, list[can.Message]] = {}
    for m in frames:
        by_id.setdefault(m.arbitration_id, []).append(m)
    assert len(by_id.get(cc.COB_SYNC, [])) >= 40 and all(m.dlc == 0 for m in by_id[cc.COB_SYNC])
    for node in (1, 2):
        tpdo, rpdo = by_id.get(cc.COB_TPDO1 + node, []), by_id.get(cc.COB_RPDO1 + node, [])
        assert len(tpdo) >= 40 and {m.dlc for m in tpdo} == {8}
        assert len(rpdo) >= 40 and {m.dlc for m in rpdo} == {4}
        assert cc.RPDO1.unpack(bytes(rpdo[-1].data)) == (0x0F, 300)  # enable operation, 0.3 V in mV
        hb = by_id.get(cc.COB_HEARTBEAT + node, [])
        assert hb and hb[-1].data == bytes([cc.NMT_STATE_OPERATIONAL])
        assert by_id.get(cc.COB_SDO_RX + node) and by_id.get(cc.COB_SDO_TX + node)  # the start-up
    ctrl_hb = by_id.get(cc.COB_HEARTBEAT + 127, [])
    assert len(ctrl_hb) >= 2 and {bytes(m.data) for m in ctrl_hb} == {bytes([cc.NMT_STATE_OPERATIONAL])}
    assert not {cc.COB_TPDO1 + n for n in (3, 4, 5, 6)} & by_id.keys()  # legs 3-6 live on vcan1/vcan2
    # python-can's canutils log format round-trips what candump wrote
    copy = tmp_path / "copy.log"
    with can.Logger(str(copy)) as writer:
        for m in frames:
            writer.on_message_received(m)
    again = list(can.LogReader(str(copy)))
    assert [(m.arbitration_id, bytes(m.data), m.channel) for m in again] == [
        (m.arbitration_id, bytes(m.data), m.channel) for m in frames
    ]
    assert [m.timestamp for m in again] == pytest.approx([m.timestamp for m in frames], abs=1e-6)


def test_nmt_stop_and_start_sent_by_cansend_are_honoured(ctl):
    assert ctl.step().all_fresh
    ctl.drives.drain_events()
    # NMT command 0x02 = stop (0x80 would be enter pre-operational), node 1
    subprocess.run(["cansend", "vcan0", "000#0201"], check=True, timeout=STARTUP_S)
    for _ in range(40):  # its heartbeat (every 10 cycles) reports Stopped
        fb = ctl.step(wait_s=0.3)
        if ctl.drives.health().nmt_state[0] == cc.NMT_STATE_STOPPED:
            break
    assert ctl.drives.health().nmt_state[0] == cc.NMT_STATE_STOPPED
    assert not fb.fresh[0] and fb.consecutive_missing[0] >= 1  # a stopped node sends no PDOs
    ev = [(e.leg, e.kind, e.code) for e in ctl.drives.drain_events()]
    assert (0, FaultKind.NMT_NOT_OPERATIONAL, cc.NMT_STATE_STOPPED) in ev
    assert all(leg == 0 for leg, _, _ in ev)
    subprocess.run(["cansend", "vcan0", "000#0101"], check=True, timeout=STARTUP_S)  # NMT start node 1
    for _ in range(40):
        fb = ctl.step()
        if fb.all_fresh and ctl.drives.health().nmt_state[0] == cc.NMT_STATE_OPERATIONAL:
            break
    assert fb.all_fresh and fb.all_enabled  # the CiA 402 state survived the NMT stop
    assert ctl.drives.health().nmt_state == (cc.NMT_STATE_OPERATIONAL,) * 6

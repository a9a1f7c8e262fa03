"""The real CAN leg-drive driver against the emulated drives on python-can `virtual`, in one process.

Lockstep (hil_sim.rigs.LockstepRig): every step is send_sync -> emulator.poll -> collect ->
write -> emulator.poll with a manual clock, so heartbeat timeouts and counts are deterministic.
"""

from __future__ import annotations

import errno
import time
from pathlib import Path

import can
import pytest

from drivers.canopen402 import codecs as cc
from drivers.canopen402.driver import DriveEventKind as FaultKind
from drivers.canopen402.driver import DriveStartError, LegDrives
from drivers.canopen402.statemachine import State402, Target
from hil_sim.drive_emulator import DriveEmulator, FirstOrderLegs
from hil_sim.rigs import LockstepRig

CONFIG = Path(__file__).resolve().parents[1] / "config"
OE = State402.OPERATION_ENABLED


@pytest.fixture
def rig(cfg, platform):
    r = LockstepRig(cfg, platform)
    r.bring_up()
    yield r
    r.close()


def kinds(events):
    return [(e.leg, e.kind) for e in events]


def run(rig, n, volts=None):
    fb = None
    for _ in range(n):
        fb = rig.step(volts)
    return fb


def test_bring_up_configures_every_drive_over_sdo(rig):
    for d in rig.emulator.drives:
        assert d.nmt_state == cc.NMT_STATE_OPERATIONAL
        assert d.state is OE and d.mode == cc.MODE_VOLTAGE
        assert d._value(0x1A00, 0) == 3 and d._value(0x1800, 2) == 1
        assert d._value(0x1600, 2) == (cc.OBJ_TARGET_VOLTAGE << 16) | 16
        assert d._value(0x1017) == 10
        assert d._value(0x1016, 1) == (127 << 16) | round(rig.cfg.drive_consumer_timeout_s * 1000)
        assert d._value(0x1006) == 1000
    fb = rig.step()
    assert fb.all_fresh and fb.all_enabled and fb.statusword[0] & 0x6F == 0x27
    assert rig.drives.drain_events() == []


def test_bring_up_without_enable_then_enable_walks_over_rpdos(cfg, platform):
    rig = LockstepRig(cfg, platform)
    try:
        rig.bring_up(enable=False)
        fb = rig.step()
        assert all(s is State402.SWITCH_ON_DISABLED for s in fb.state)
        rig.drives.enable()
        seen = set()
        for _ in range(10):
            fb = rig.step()
            seen.update(fb.state)
        assert fb.all_enabled
        assert {State402.READY_TO_SWITCH_ON, State402.SWITCHED_ON} <= seen
    finally:
        rig.close()


def test_ten_thousand_cycles_without_a_missing_frame_and_feedback_tracks_the_plant(rig, platform):
    mpc = platform.actuator.metres_per_count
    volts = [0.5, -0.5, 0.2, -0.2, 0.1, 0.0]
    start = list(rig.plant.leg_lengths())
    for k in range(10_000):
        u = volts if (k // 500) % 2 == 0 else [-v for v in volts]
        fb = rig.step(u)
        assert fb.all_fresh
        if k == 499:
            moved = [fb.length_m[i] - start[i] for i in range(6)]
    h = rig.drives.health()
    assert h.tpdo_received == (10_000,) * 6
    assert h.tpdo_missing == (0,) * 6 and h.tpdo_late == (0,) * 6 and h.tpdo_duplicate == (0,) * 6
    assert h.malformed == (0,) * 6 and h.unknown_frames == (0,) * 3 and h.tx_errors == (0,) * 3
    assert rig.drives.drain_events() == []
    # the TPDO of SYNC k reports the plant after k periods: it lags the plant by nothing once stepped
    for i in range(6):
        assert fb.length_m[i] == pytest.approx(rig.plant.leg_lengths()[i], abs=mpc)
        assert fb.velocity_m_per_s[i] == pytest.approx(rig.plant.leg_velocities()[i], abs=16 * mpc)
    assert moved[0] > 1e-3 and moved[1] < -1e-3 and moved[0] > moved[2] > moved[4] > 0  # the commands moved them
    assert moved[5] == pytest.approx(0.0, abs=mpc)  # the 0 V leg stayed


def test_voltage_reaches_the_amplifier_in_millivolts(rig):
    rig.step([1.2345, -30.0, 40.0, float("nan"), 0.0, -0.0004])  # latched at the next SYNC
    rig.step([1.2345, -30.0, 40.0, float("nan"), 0.0, -0.0004])
    got = [d.command_mV for d in rig.emulator.drives]
    assert got == [1234, -30000, 32767, 0, 0, 0]  # clamped to INT16, NaN -> 0 V
    assert rig.drives.health().nan_commands == 2


def test_an_infinite_command_goes_out_as_0_v_and_is_counted(rig):
    """+-inf from upstream made round() raise OverflowError inside write(): the cycle crashed."""
    for _ in range(2):
        rig.step([float("inf"), float("-inf"), 1.0, 0.0, 0.0, 0.0])
    assert [d.command_mV for d in rig.emulator.drives][:3] == [0, 0, 1000]
    assert rig.drives.health().nan_commands == 4


def test_quick_stop_goes_out_in_the_same_cycle(rig):
    run(rig, 200, [6.0] * 6)
    assert max(rig.plant.leg_velocities()) > 0.03
    d = rig.drives
    # e-stop seen mid-cycle after write(): quick_stop re-sends the RPDO at once
    d.send_sync()
    rig.emulator.poll()
    d.collect(None)
    d.write([6.0] * 6)
    d.quick_stop()
    rig.emulator.poll()
    assert [e._pending[0] for e in rig.emulator.drives] == [cc.RPDO1.unpack(b"\x02\0\0\0")[0]] * 6
    fb = rig.step()  # SYNC latches the quick stop after answering
    assert all(s is OE for s in fb.state)
    fb = rig.step()
    assert all(s is State402.QUICK_STOP_ACTIVE for s in fb.state)
    fb = run(rig, 200)
    assert max(abs(v) for v in rig.plant.leg_velocities()) < 1e-3
    assert all(s is State402.SWITCH_ON_DISABLED for s in fb.state)  # option code 2
    assert kinds(d.drain_events()) == []  # commanded, not a fault


def test_quick_stop_before_write_is_in_that_cycles_rpdo(rig):
    run(rig, 5, [3.0] * 6)
    d = rig.drives
    d.send_sync()
    rig.emulator.poll()
    d.collect(None)
    d.quick_stop(legs=[2])
    d.write([3.0] * 6)
    rig.emulator.poll()
    pending = [e._pending for e in rig.emulator.drives]
    assert pending[2] == (0x02, 0) and pending[0] == (0x0F, 3000)


def test_fault_emcy_and_reset(rig):
    run(rig, 3)
    rig.emulator.inject_fault(3, cc.EMCY_OVERCURRENT)
    fb = run(rig, 2)
    assert fb.state[3] is State402.FAULT and fb.any_fault and not fb.all_enabled
    assert not rig.emulator.by_leg[3].amplifier_enabled
    ev = rig.drives.drain_events()
    assert (3, FaultKind.EMCY) in kinds(ev) and (3, FaultKind.DRIVE_FAULT) in kinds(ev)
    assert next(e.code for e in ev if e.kind is FaultKind.EMCY) == 0x2310
    rec = rig.drives.health().emcy_log[-1]
    assert (rec.leg, rec.code, rec.register, rec.description) == (3, 0x2310, 0x03, "continuous over-current")
    assert rig.drives.health().target[3] is Target.DISABLED  # stays off after the reset
    rig.drives.fault_reset(legs=[3])
    fb = run(rig, 4)
    assert fb.state[3] is State402.SWITCH_ON_DISABLED
    assert rig.drives.health().emcy_log[-1].code == 0x0000  # the drive's "error reset" EMCY
    rig.drives.enable(legs=[3])
    fb = run(rig, 10)  # 3 transitions, each written in one cycle, latched at the next SYNC
    assert fb.all_enabled
    assert rig.drives.drain_events() == []


def test_controller_heartbeat_loss_faults_the_drives(rig):
    run(rig, 30)
    # the controller process stalls: no SYNC, no heartbeat for 150 ms, the drives keep their clock
    for _ in range(150):
        rig.clock.advance(1_000_000)
        rig.emulator.poll()
    assert all(d.state is State402.FAULT for d in rig.emulator.drives)
    assert all(d.error_code == cc.EMCY_HEARTBEAT for d in rig.emulator.drives)
    assert not any(d.amplifier_enabled for d in rig.emulator.drives)
    fb = run(rig, 2)
    assert all(s is State402.FAULT for s in fb.state)
    ev = rig.drives.drain_events()
    assert sum(1 for e in ev if e.kind is FaultKind.EMCY and e.code == 0x8130) == 6
    assert sum(1 for e in ev if e.kind is FaultKind.DRIVE_FAULT) == 6
    rig.drives.fault_reset()  # the controller heartbeat is back, so the cause has cleared
    run(rig, 3)
    rig.drives.enable()
    assert run(rig, 10).all_enabled


def test_drive_heartbeat_loss_is_reported_and_recovers(rig):
    run(rig, 30)
    assert rig.drives.health().nmt_state == (cc.NMT_STATE_OPERATIONAL,) * 6
    rig.emulator.by_leg[4].heartbeat_silenced = True
    fb = run(rig, 45)
    assert not fb.heartbeat_lost[4]
    fb = run(rig, 20)
    assert fb.heartbeat_lost[4] and not any(fb.heartbeat_lost[:4])
    assert kinds(rig.drives.drain_events()) == [(4, FaultKind.HEARTBEAT_LOST)]
    rig.emulator.by_leg[4].heartbeat_silenced = False
    fb = run(rig, 15)
    assert not fb.heartbeat_lost[4]


def test_missing_and_late_tpdos_are_counted_and_reported(rig):
    run(rig, 3)
    d = rig.drives
    # the emulator answers after the controller gave up on this cycle: late, not fresh
    rig.clock.advance(1_000_000)
    d.send_sync()
    fb = d.collect(None)
    assert not any(fb.fresh) and fb.consecutive_missing == [1] * 6
    d.write(d._zeros)
    rig.emulator.poll()
    fb = rig.step()
    assert fb.all_fresh
    h = d.health()
    assert h.tpdo_late == (1,) * 6 and h.tpdo_missing == (1,) * 6
    # a drive that stops answering (NMT stopped): TPDO_MISSING once, after tpdo_missing_limit cycles
    rig.emulator.by_leg[1].on_nmt(cc.NMT_STOP)
    fb = run(rig, 10)
    assert fb.consecutive_missing[1] == 10 and not fb.fresh[1] and fb.fresh[0]
    ev = kinds(d.drain_events())
    assert ev.count((1, FaultKind.TPDO_MISSING)) == 1


def test_stopped_drive_heartbeat_reports_nmt_state(rig):
    run(rig, 12)
    rig.emulator.by_leg[0].on_nmt(cc.NMT_STOP)
    run(rig, 12)
    ev = rig.drives.drain_events()
    assert any(e.leg == 0 and e.kind is FaultKind.NMT_NOT_OPERATIONAL and e.code == cc.NMT_STATE_STOPPED for e in ev)


def test_malformed_frames_are_counted_and_ignored(rig):
    run(rig, 2)
    ch = rig.cfg.buses[0].channel
    with can.Bus(interface=rig.cfg.buses[0].interface, channel=ch) as rogue:
        frames = [
            can.Message(arbitration_id=0x181, data=b"\x37\x02\0\0", is_extended_id=False),  # TPDO, wrong DLC
            can.Message(arbitration_id=0x081, data=b"\x10", is_extended_id=False),  # EMCY too short
            can.Message(arbitration_id=0x702, data=b"\x05\x00", is_extended_id=False),  # heartbeat DLC 2
            can.Message(arbitration_id=0x3FF, data=b"garbage!", is_extended_id=False),  # unknown COB-ID
            can.Message(arbitration_id=0x181, is_extended_id=True, data=bytes(8)),  # extended ID
            can.Message(arbitration_id=0x182, is_remote_frame=True, is_extended_id=False),  # RTR
            can.Message(arbitration_id=0x201, data=b"\x0f", is_extended_id=False),  # RPDO wrong DLC (to drive)
        ]
        for _ in range(3):
            for m in frames:
                rogue.send(m)
            fb = rig.step([0.1] * 6)
            assert fb.all_fresh and fb.all_enabled
    h = rig.drives.health()
    assert h.malformed[:2] == (6, 3)  # leg 1: TPDO + EMCY per round; leg 2: heartbeat
    assert h.unknown_frames[0] >= 9  # 0x3FF, extended, RTR (+ the rogue RPDO nobody here owns)
    assert h.tpdo_missing == (0,) * 6
    assert rig.emulator.by_leg[0].counters.rpdo_malformed == 3
    ev = rig.drives.drain_events()
    # the drive reports each streak of bad RPDOs once (the driver's good RPDO ends a streak)
    assert kinds(ev) == [(0, FaultKind.EMCY)] * 3 and {e.code for e in ev} == {cc.EMCY_PDO_LENGTH}


class FlakyEndpoint:
    """Wraps a bus's raw frame endpoint; sends fail like a full socketcan transmit queue while `failing`."""

    def __init__(self, ep) -> None:  # noqa: ANN001
        self.ep = ep
        self.rx = ep.rx
        self.failing = False
        self.errors = 0

    def send(self, frame) -> None:  # noqa: ANN001
        if self.failing:
            self.errors += 1
            if self.errors % 2:
                raise can.CanOperationError("Transmit buffer full")
            raise OSError(errno.ENOBUFS, "No buffer space available")
        self.ep.send(frame)

    def datagram(self, buf, n) -> bool:  # noqa: ANN001
        return self.ep.datagram(buf, n)


def test_transmit_buffer_full_is_a_counted_fault_not_a_crash(rig):
    run(rig, 2)
    flaky = FlakyEndpoint(rig.drives.endpoints[1])
    rig.drives.endpoints[1] = flaky
    flaky.failing = True
    fb = run(rig, 5)
    assert fb.tx_errors == flaky.errors > 0
    assert not fb.fresh[2] and fb.fresh[0]  # no SYNC went out on can1
    ev = rig.drives.drain_events()
    assert kinds(ev).count((-1, FaultKind.TX_ERROR)) == 1 and ev[0].code == 1
    flaky.failing = False
    fb = run(rig, 3)
    assert fb.all_fresh and rig.drives.health().tx_errors == (0, flaky.errors, 0)


def test_real_virtual_queue_full_is_handled(cfg, platform):
    """A bounded receiver queue on `virtual` that nobody reads makes bus.send raise CanOperationError."""
    rig = LockstepRig(cfg, platform)
    try:
        rig.bring_up()
        with can.Bus(interface=rig.cfg.buses[2].interface, channel=rig.cfg.buses[2].channel, rx_queue_size=2):
            fb = run(rig, 4)
        assert fb.tx_errors > 0 and fb.all_fresh  # SYNC still reached the drives
        assert rig.drives.drain_events()[0].kind is FaultKind.TX_ERROR
    finally:
        rig.close()


def test_amplifier_power_cut_faults_and_blocks_reset_until_restored(rig):
    run(rig, 3, [2.0] * 6)
    rig.emulator.set_amplifier_power(False)
    fb = run(rig, 2)
    assert all(s is State402.FAULT for s in fb.state)
    assert not fb.statusword[0] & 0x10  # voltage enabled bit gone
    assert {e.code for e in rig.drives.drain_events() if e.kind is FaultKind.EMCY} == {cc.EMCY_UNDERVOLTAGE}
    rig.drives.fault_reset()
    fb = run(rig, 3)
    assert all(s is State402.FAULT for s in fb.state)  # cause still present
    rig.emulator.set_amplifier_power(True)
    rig.drives.fault_reset()
    run(rig, 3)
    rig.drives.enable()
    assert run(rig, 10).all_enabled


def test_disable_turns_amplifiers_off(rig):
    run(rig, 3, [1.0] * 6)
    rig.drives.disable()
    fb = run(rig, 3, [1.0] * 6)
    assert all(s is State402.SWITCH_ON_DISABLED for s in fb.state)
    assert not any(d.amplifier_enabled for d in rig.emulator.drives)
    assert rig.drives.drain_events() == []


def _stall_tolerant(cfg):  # noqa: ANN001, ANN202
    """The drives' heartbeat consumer (80 ms) outlasts a loaded test machine's stalls: these tests are about
    collecting in wall clock, not about the consumer (the drills and test_drill_sigkill test that)."""
    import dataclasses

    return dataclasses.replace(cfg, drive_consumer_timeout_s=5.0)


def _collect_free_running(emu, drives, cycles: int = 50) -> None:  # noqa: ANN001
    """Start the drives against an emulator serving from its own thread; every cycle's TPDOs arrive."""
    emu.start_thread()
    drives.start()
    fresh = 0
    for _ in range(cycles):
        drives.send_sync()
        fb = drives.collect(time.perf_counter_ns() + 500_000_000)  # generous: loaded CI machine
        fresh += fb.all_fresh
        drives.write([0.5] * 6)
    assert fresh == cycles and fb.all_enabled


def test_free_running_emulator_with_a_collect_deadline(cfg, platform):
    """Wall-clock collect: the emulator answers from its own thread; nothing here is lockstep."""
    vcfg = _stall_tolerant(cfg.with_interface("virtual", "free-"))
    plant = FirstOrderLegs.from_platform(platform)
    emu = DriveEmulator.from_config(vcfg, plant, platform, 0.001)
    drives = LegDrives.from_config(vcfg, platform, 0.001)
    try:
        _collect_free_running(emu, drives)
    finally:
        emu.close()
        drives.close()


def test_start_up_names_a_drive_that_does_not_answer(cfg, platform):
    vcfg = cfg.with_interface("virtual", "absent-")
    plant = FirstOrderLegs.from_platform(platform)
    emu = DriveEmulator.from_config(vcfg, plant, platform, 0.001)
    # leg 6's drive is not on the bus
    del emu._sdo[2][cc.COB_SDO_RX + 6]
    drives = LegDrives.from_config(vcfg, platform, 0.001)
    try:
        emu.start_thread()
        with pytest.raises(DriveStartError, match=r"leg 6 \(node 6 on can2\): SDO controlword"):
            drives.start()
    finally:
        emu.close()
        drives.close()


@pytest.mark.parametrize("wait", ["block", "spin"])
def test_wall_clock_collect_over_sockets_blocks_or_spins_as_configured(cfg, platform, wait):
    """localcan has sockets: "block" sleeps in select() until the first TPDO, "spin" polls; both collect all."""
    import dataclasses

    lcfg = dataclasses.replace(_stall_tolerant(cfg.with_interface("localcan", f"wait-{wait}-{time.monotonic_ns()}-")),
                               tpdo_wait=wait)
    plant = FirstOrderLegs.from_platform(platform)
    emu = DriveEmulator.from_config(lcfg, plant, platform, 0.001)
    drives = LegDrives.from_config(lcfg, platform, 0.001)
    assert (drives._wait_fds is not None) is (wait == "block")
    try:
        _collect_free_running(emu, drives)
        # Nobody answers (emulator stopped): collect returns at its deadline; blocking costs no CPU.
        emu.stop_thread()
        drives.send_sync()
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        fb = drives.collect(time.perf_counter_ns() + 200_000_000)
        wall, cpu = time.perf_counter() - wall0, time.thread_time() - cpu0
        assert not fb.all_fresh and wall >= 0.2
        if wait == "block":
            assert cpu < 0.5 * wall, (cpu, wall)
    finally:
        emu.close()
        drives.close()


def test_collect_spins_on_a_bus_without_a_socket(cfg, platform):
    """inproc has no file descriptor to wait on: "block" falls back to polling, and still collects."""
    vcfg = cfg.with_interface("inproc", f"nofd-{time.monotonic_ns()}-")
    drives = LegDrives.from_config(vcfg, platform, 0.001)
    try:
        assert vcfg.tpdo_wait == "block" and drives._wait_fds is None
        drives.send_sync()
        fb = drives.collect(time.perf_counter_ns() + 20_000_000)
        assert not fb.all_fresh
    finally:
        drives.close()


def test_blocking_collect_sleeps_again_after_a_frame_that_is_not_a_tpdo(cfg, platform):
    """A drive heartbeat wakes the wait first; the TPDOs come 100 ms later: still collected, no spinning."""
    import threading

    lcfg = cfg.with_interface("localcan", f"hbwake-{time.monotonic_ns()}-")
    drives = LegDrives.from_config(lcfg, platform, 0.001)
    peers = [can.Bus(interface="localcan", channel=b.channel) for b in lcfg.buses]
    try:
        for p in peers:
            p.recv(0.0)  # take in the driver's HELLO: the peer now sends to it

        def answer() -> None:
            for d in lcfg.drives:
                peer = peers[lcfg.bus_index(d.bus)]
                peer.send(can.Message(arbitration_id=cc.COB_HEARTBEAT + d.node_id, data=[0x05], is_extended_id=False))
            time.sleep(0.1)
            for d in lcfg.drives:
                data = cc.TPDO1.pack(0x0237, 1000, 0)  # Operation enabled
                peer = peers[lcfg.bus_index(d.bus)]
                peer.send(can.Message(arbitration_id=cc.COB_TPDO1 + d.node_id, data=data, is_extended_id=False))

        drives.send_sync()
        t = threading.Thread(target=answer)
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        t.start()
        fb = drives.collect(time.perf_counter_ns() + 2_000_000_000)
        wall, cpu = time.perf_counter() - wall0, time.thread_time() - cpu0
        t.join()
        assert fb.all_fresh and fb.all_enabled and wall >= 0.1
        assert cpu < 0.5 * wall, (cpu, wall)
    finally:
        for p in peers:
            p.shutdown()
        drives.close()


# --- quick stop option codes (0x605A, CiA 402) ----------------------------------------------------


def _rig_with_option(cfg, platform, option):  # noqa: ANN001, ANN202
    import dataclasses

    rig = LockstepRig(dataclasses.replace(cfg, quick_stop_option=option), platform)
    rig.bring_up()
    return rig


def test_quick_stop_at_standstill_is_reported_for_one_sync_then_switch_on_disabled(rig):
    run(rig, 3)
    assert max(abs(v) for v in rig.plant.leg_velocities()) < 1e-3  # standstill
    rig.drives.quick_stop()
    states = [list(run(rig, 1).state) for _ in range(4)]
    QS, SOD = State402.QUICK_STOP_ACTIVE, State402.SWITCH_ON_DISABLED
    # written at k, latched at SYNC k+1 after its TPDO, shown by TPDO k+2, left after it (option 2)
    assert states == [[OE] * 6, [QS] * 6, [SOD] * 6, [SOD] * 6]
    assert rig.drives.drain_events() == []


def test_option_6_stays_in_quick_stop_active_and_transition_16_re_enables(cfg, platform):
    rig = _rig_with_option(cfg, platform, 6)
    try:
        run(rig, 3)
        rig.drives.quick_stop()
        fb = run(rig, 50)
        assert all(s is State402.QUICK_STOP_ACTIVE for s in fb.state)
        rig.drives.enable()
        assert run(rig, 3).all_enabled  # transition 16 (option codes 5-8)
    finally:
        rig.close()


def test_option_2_has_no_transition_16(rig):
    run(rig, 200, [6.0] * 6)
    rig.drives.quick_stop()
    run(rig, 2)
    rig.drives.enable()  # Enable operation while the legs still brake: no transition 16 for codes 1-4
    fb = rig.step()
    assert all(s is State402.QUICK_STOP_ACTIVE for s in fb.state)
    seen = set()
    for _ in range(300):
        seen.update(rig.step().state)
    assert State402.SWITCH_ON_DISABLED in seen and rig.step().all_enabled  # stopped, then walked back up


def test_quick_stop_option_outside_cia_402_codes_is_refused_over_sdo(cfg, platform):
    import dataclasses

    rig = LockstepRig(dataclasses.replace(cfg, quick_stop_option=99), platform)
    try:
        with pytest.raises(DriveStartError, match="quick stop option"):
            rig.bring_up()
    finally:
        rig.close()


def test_rpdo_length_error_emcy_carries_the_register_and_is_reset_by_a_good_rpdo(rig):
    run(rig, 2)
    ch = rig.cfg.buses[0].channel
    with can.Bus(interface=rig.cfg.buses[0].interface, channel=ch) as rogue:
        rogue.send(can.Message(arbitration_id=0x201, data=b"\x0f", is_extended_id=False))
        rig.emulator.poll()
    drive = rig.emulator.by_leg[0]
    assert drive.error_code == cc.EMCY_PDO_LENGTH and drive.error_register == 0x11  # generic + communication
    run(rig, 2)  # the driver's next RPDO has the right length
    assert drive.error_code == 0 and drive.error_register == 0
    log = [(r.code, r.register) for r in rig.drives.health().emcy_log if r.leg == 0]
    assert log == [(cc.EMCY_PDO_LENGTH, 0x11), (0x0000, 0x00)]

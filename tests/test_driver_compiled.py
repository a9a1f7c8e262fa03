"""The compiled cyclic CAN path (drivers/canopen402/_cyclic.c) against the pure-Python one, and the fallback.

Two lockstep rigs on inproc (socket mode: every frame a datagram, as on SocketCAN), one per path, driven
with the same volts and the same disturbances (a silent drive, a rogue heartbeat, an EMCY, junk, a late
TPDO, a drive fault): every cycle's feedback, events and health must be equal. The compiled rig is skipped
(with its reason) where the extension is not built; the fallback is tested everywhere.
"""

from __future__ import annotations

import can
import pytest

from drivers.canbus_inproc import InprocBus
from drivers.canopen402 import codecs as cc
from drivers.canopen402 import driver as drv
from hil_sim.rigs import LockstepRig

needs_c = pytest.mark.skipif(drv._compiled is None, reason="drivers/canopen402/_cyclic not built (no compiler?)")


def make_rig(cfg, platform, monkeypatch, compiled: bool) -> LockstepRig:  # noqa: ANN001
    if compiled:
        monkeypatch.delenv("RTCONTROL_CAN_PURE_PYTHON", raising=False)
    else:
        monkeypatch.setenv("RTCONTROL_CAN_PURE_PYTHON", "1")
    r = LockstepRig(cfg, platform)
    r.bring_up()
    assert (r.drives._c_ctx is not None) is compiled  # noqa: SLF001
    return r


def snapshot(rig: LockstepRig) -> tuple:
    fb = rig.drives.fb
    h = rig.drives.health()
    ev = [(e.cycle, e.leg, e.kind, e.code) for e in rig.drives.drain_events()]
    return (fb.cycle, list(fb.statusword), list(fb.counts), list(fb.length_m), list(fb.velocity_m_per_s),
            list(fb.state), list(fb.fresh), list(fb.consecutive_missing), list(fb.heartbeat_lost), fb.all_fresh,
            fb.all_enabled, fb.any_fault, fb.tx_errors, fb.sync_to_last_tpdo_ns >= 0, ev, h,
            [bytes(f) for f in rig.drives._rpdo_frames], list(rig.drives._last_cw))  # noqa: SLF001  # what went out


def rogue_frames(rig: LockstepRig, *messages: can.Message) -> None:
    with InprocBus(rig.cfg.buses[0].channel) as rogue:
        for m in messages:
            rogue.send(m)


def step(rig: LockstepRig, k: int, volts: list[float]) -> None:
    """LockstepRig.step, with a duplicate TPDO and a late one between the drives' answer and collect."""
    rig.clock.advance(rig.period_ns)
    d = rig.drives
    d.send_sync()
    rig.emulator.poll()
    if k in (17, 18):
        node0 = rig.cfg.drives[0].node_id
        rogue_frames(rig, can.Message(arbitration_id=cc.COB_TPDO1 + node0, data=cc.TPDO1.pack(0x0237, 55, -4),
                                      is_extended_id=False))
    d.collect(None)
    d.write(volts)
    rig.emulator.poll()


def disturb(rig: LockstepRig, k: int) -> None:
    """The same extra traffic on both rigs at cycle k (before its SYNC)."""
    node0 = rig.cfg.drives[0].node_id
    chan = rig.cfg.buses[0].channel
    if k == 5:
        rig.emulator.by_leg[1].on_nmt(cc.NMT_STOP)  # silent drive: TPDO missing, its bus's turn ends early
    if k == 9:
        rig.emulator.by_leg[1].on_nmt(cc.NMT_START)
    if k in (12, 13):
        with InprocBus(chan) as rogue:
            rogue.send(can.Message(arbitration_id=cc.COB_HEARTBEAT + node0, data=bytes([cc.NMT_STATE_OPERATIONAL]),
                                   is_extended_id=False))
            rogue.send(can.Message(arbitration_id=cc.COB_EMCY + node0, data=bytes(8), is_extended_id=False))
            rogue.send(can.Message(arbitration_id=0x7F0, data=b"\x01", is_extended_id=False))  # nobody's
            rogue.send(can.Message(arbitration_id=cc.COB_TPDO1 + node0, data=b"\x00\x00", is_extended_id=False))
            rogue.send(can.Message(arbitration_id=cc.COB_TPDO1 + node0, data=cc.TPDO1.pack(0x0237, 77, 3),
                                   is_extended_id=False))  # late (queued before the SYNC) or a duplicate
    if k == 20:
        rig.emulator.inject_fault(4)  # DRIVE_FAULT from the statusword, its EMCY, the state change callback


def run_both(cfg, platform, monkeypatch, cycles: int = 36) -> tuple[list[tuple], list[tuple]]:  # noqa: ANN001
    out = []
    for compiled in (False, True):
        rig = make_rig(cfg, platform, monkeypatch, compiled)
        try:
            snaps = []
            for k in range(cycles):
                disturb(rig, k)
                volts = [0.5 * ((k + i) % 5 - 2) for i in range(6)]
                if k == 15:
                    volts[3] = float("nan")  # counted, never on the wire
                    volts[5] = float("-inf")
                if k in (16, 19):
                    volts[0], volts[2] = (1e6, -1e6) if k == 16 else (-40.0, 40.0)  # clamped to int16 mV
                if k in (21, 22, 23):
                    volts[1] = (0.0005, 0.0015, -0.0025)[k - 21]  # half-way mV: round() is half-even
                if k == 10:
                    rig.drives.quick_stop([2])
                if k in (12, 28):
                    rig.drives.enable([2, 4])
                if k == 24:
                    rig.drives.fault_reset([4])  # the reset edge, then disable, then enable again
                step(rig, k, volts)
                snaps.append(snapshot(rig))
            out.append(snaps)
        finally:
            rig.close()
    return out[0], out[1]


@needs_c
def test_compiled_and_python_paths_give_the_same_feedback_events_and_health(cfg, platform, monkeypatch):
    py, c = run_both(cfg, platform, monkeypatch)
    for k, (a, b) in enumerate(zip(py, c, strict=True)):
        assert a == b, f"cycle {k}: the compiled path differs from the Python one"
    assert any(s[14] for s in py), "the disturbances raised no event: the test would not see a difference"
    assert not py[6][9] and py[-1][9]  # a cycle with a TPDO missing, and the usual cycle again
    h = py[-1][15]
    assert h.tpdo_duplicate[0] and h.tpdo_late[0] and h.malformed[0] and h.unknown_frames[0]  # every branch seen
    assert h.nan_commands == 2 and all(s[12] == 0 for s in py)  # NaN and -inf counted; no send failed
    assert len({s[16][2] for s in py}) > 3  # the RPDOs carried changing controlwords and voltages


@needs_c
def test_compiled_sends_follow_a_swapped_endpoint_back_to_python(cfg, platform, monkeypatch):
    """An endpoint that is not a plain socket (a test double, a drill's wrapper) takes the Python sends."""
    rig = make_rig(cfg, platform, monkeypatch, True)
    try:
        rig.step()
        d = rig.drives

        class Counting:
            def __init__(self, ep) -> None:  # noqa: ANN001
                self.ep, self.rx, self.sent = ep, ep.rx, 0

            def send(self, frame) -> None:  # noqa: ANN001
                self.sent += 1
                self.ep.send(frame)

            def datagram(self, buf, n) -> bool:  # noqa: ANN001
                return False

        wrapped = Counting(d.endpoints[2])
        d.endpoints[2] = wrapped
        fb = rig.step()
        assert wrapped.sent >= 3 and fb.all_fresh  # SYNC + its two RPDOs went through the wrapper
        d.endpoints[2] = wrapped.ep
        assert rig.step().all_fresh and d._c_sends() is not None  # noqa: SLF001
    finally:
        rig.close()


def test_without_the_extension_the_python_path_runs(cfg, platform, monkeypatch):
    monkeypatch.delenv("RTCONTROL_CAN_PURE_PYTHON", raising=False)
    monkeypatch.setattr(drv, "_compiled", None)
    rig = LockstepRig(cfg, platform)
    try:
        rig.bring_up()
        assert rig.drives._c_ctx is None  # noqa: SLF001
        for _ in range(5):
            fb = rig.step([1.0] * 6)
        assert fb.all_fresh and fb.all_enabled and rig.drives.health().tpdo_missing == (0,) * 6
    finally:
        rig.close()


def test_pure_python_asked_for_by_the_environment(cfg, platform, monkeypatch):
    rig = make_rig(cfg, platform, monkeypatch, False)
    try:
        assert rig.step().all_fresh
    finally:
        rig.close()

"""The real daemon-SIGKILL drill: `hil-sim serve` + `rtcontrol daemon` as two processes, the daemon killed.

On this host (no AF_CAN) the cross-process CAN is python-can's udp_multicast; tests/vcan_extra/test_sigkill.py
runs the same drill over SocketCAN vcan in the VM. The drill itself is wall clock (real processes,
real time); its measurement logic is tested on synthetic frames, deterministically.
"""

from __future__ import annotations

import math
import random
import struct
from pathlib import Path

import pytest
import yaml

from drivers.canopen402 import codecs as cc
from drivers.canopen402.config import load_can_config
from drivers.canopen402.statemachine import State402
from drivers.wiring import DeviceConfig
from hil_sim.drive_emulator import TIMER_MARGIN_S
from hil_sim.rigs import LockstepRig
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.lab.drills import channel, configs, kill_judge, process, report, wire
from rtcontrol.lab.drills.configs import DAEMON_FIFO_PRIORITY, SIM_FIFO_PRIORITY
from rtcontrol.lab.drills.definitions import FREE, TARGET_MS, drills_for
from rtcontrol.lab.drills.report import DrillReport, format_table
from rtcontrol.lab.drills.suite import run_drill
from rtcontrol.runs.setup import Setup
from rtcontrol.runs.sim.process import VCAN_CHANNELS

EXPERIMENTS = CONFIG_DIR / "experiments"
SETUP = Setup.load(EXPERIMENTS / FREE, CONFIG_DIR)
DRILLS = {d.name: d for d in drills_for(SETUP)}
CONSUMER_MS = SETUP.devices.can.drive_consumer_timeout_s * 1000.0


def test_the_real_drill_and_the_model_are_named_apart() -> None:
    real, model = DRILLS["daemon_sigkill"], DRILLS["daemon_sigkill_model"]
    assert real.special == "sigkill_process" and model.special == "sigkill"
    assert real.expected_text == model.expected_text == "DRIVES_FAULT/EMCY_8130"
    assert real.bounds.off_after_kill_ms == TARGET_MS == 100.0  # issue 9
    # by design: a death right after a heartbeat still leaves the drive its reaction time within the target
    assert CONSUMER_MS + kill_judge.REACTION_SLACK_MS <= TARGET_MS
    assert CAN.drive_consumer_timeout_s >= 3 * CAN.controller_heartbeat_s  # a late heartbeat faults nothing


@pytest.mark.timeout(600)
def test_daemon_sigkill_across_processes_over_udp_multicast(tmp_path: Path) -> None:
    kw = {"can_interface": "udp_multicast"}
    row = run_drill(DRILLS["daemon_sigkill"], SETUP, tmp_path / "a", **kw)
    if row["setup_failed"]:  # the loaded host stalled the daemon before the kill (run_drills retries too)
        row = run_drill(DRILLS["daemon_sigkill"], SETUP, tmp_path / "b", **kw)
    assert row["passed"], row["failures"]
    assert row["mode"] == "wallclock, two processes over udp_multicast" and row["rate_hz"] == process.PROCESS_RATE_HZ
    # before the kill: the daemon RUNNING the move, the drives enabled, the legs moving
    assert row["state_at_kill"] == "RUNNING" and row["run_time_at_kill_s"] >= process.KILL_AT_RUN_S
    assert row["drive_states_at_kill"] == ["OPERATION_ENABLED"] * 6
    assert row["leg_speed_at_kill_mm_per_s"] > kill_judge.MOVING_MM_PER_S
    # the kill: the process is gone, nothing from the controller on the wire after it
    assert row["daemon_exit"] == "SIGKILL" and row["controller_frames_after_kill"] == 0
    assert row["kill_to_last_controller_frame_ms"] <= row["kill_call_ms"] + process.STAMP_SLACK_MS
    # every drive disabled by its own consumer: EMCY 0x8130, Fault, consumer timeout after the last heartbeat
    assert row["final_state"] == "DRIVES_FAULT" and row["fault_kind"] == "EMCY_8130"
    assert row["drive_states_after"] == ["FAULT"] * 6
    # wall-clock bounds: a loaded host delays the simulator process (measured on the wire, sim_late_ms)
    late = row["sim_late_ms"]
    assert all(0.0 < t <= TARGET_MS + late for t in row["kill_to_emcy_ms"])
    assert row["kill_to_off_ms"] == max(row["kill_to_emcy_ms"])
    assert CONSUMER_MS - 1.0 <= row["last_heartbeat_to_off_ms"] <= CONSUMER_MS + kill_judge.REACTION_SLACK_MS + late
    assert all(n > 0 for n in row["drive_heartbeats_after_kill"])  # the drives live on, faulted
    # the service process noticed and finished the run folder from what the daemon left
    assert row["service_exited"] and row["run_summary"]["daemon_died"] is True
    assert row["telemetry"] == "ok"
    assert "daemon_sigkill" in format_table(DrillReport("lockstep", 1000.0, [row]))


def test_no_cross_process_channel_fails_loudly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(channel, "vcan_available", lambda: False)
    monkeypatch.setattr(channel, "udp_multicast_available", lambda: False)
    monkeypatch.setattr(channel, "localcan_available", lambda: False)
    row = run_drill(DRILLS["daemon_sigkill"], SETUP, tmp_path)
    assert not row["passed"] and row["setup_failed"]
    assert "no cross-process CAN channel" in row["failures"][0]
    with pytest.raises(ValueError, match="unknown CAN interface"):
        channel.cross_process_interface("virtual")


def test_without_vcan_auto_is_localcan_on_channels_of_its_own(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(channel, "vcan_available", lambda: False)
    assert channel.cross_process_interface() == "localcan" == channel.cross_process_interface("localcan")
    a = load_can_config(configs.make_configs(CONFIG_DIR, tmp_path / "a", 200.0, "localcan", seed=1) / "devices.yaml")
    b = load_can_config(configs.make_configs(CONFIG_DIR, tmp_path / "b", 200.0, "localcan", seed=2) / "devices.yaml")
    assert {x.interface for x in a.buses} == {"localcan"}
    assert len({x.channel for x in a.buses}) == 3 and not {x.channel for x in a.buses} & {x.channel for x in b.buses}


def test_config_copies(tmp_path: Path) -> None:
    cfg = configs.make_configs(CONFIG_DIR, tmp_path, 200.0, "udp_multicast", seed=7)
    ctl = (cfg / "controller.yaml").read_text()
    assert "rate_hz: 200" in ctl and f"sched_fifo_priority: {DAEMON_FIFO_PRIORITY}" in ctl and "cpu: null" in ctl
    assert 0 < DAEMON_FIFO_PRIORITY < SIM_FIFO_PRIORITY  # the daemon's loop real time, below the drives
    dev = yaml.safe_load((cfg / "devices.yaml").read_text())
    assert dev["ft_sensor"]["filter"]["cutoff_hz"] == 80.0  # below Nyquist at 200 Hz
    can = load_can_config(cfg / "devices.yaml")
    assert {b.interface for b in can.buses} == {"udp_multicast"}
    ports = [b.options["port"] for b in can.buses]
    assert len(set(ports)) == 3 and len({b.channel for b in can.buses}) == 3  # one port per bus: no cross-talk
    assert can.drive_consumer_timeout_s == SETUP.devices.can.drive_consumer_timeout_s  # timeouts unchanged
    info = {"can": [{"name": b.name, "interface": b.interface, "channel": b.channel} for b in can.buses],
            "ft_sensor": {"host": "127.0.0.1", "port": 40001, "url": "http://127.0.0.1:40002/netftapi2.xml"},
            "estop": "/dev/pts/97", "haptic": "/dev/pts/98"}
    # the drill's daemon runs `--sim-info`: the copy re-addressed by DeviceConfig.with_addresses
    d = DeviceConfig.from_yaml(cfg / "devices.yaml").with_addresses(info)
    assert d.ft.port == 40001 and d.estop.port == "/dev/pts/97"
    assert d.can.buses == can.buses  # the options (ports) survive
    vcan = load_can_config(configs.make_configs(CONFIG_DIR, tmp_path / "v", 250.0, "socketcan") / "devices.yaml")
    assert [(b.interface, b.channel) for b in vcan.buses] == [("socketcan", c) for c in VCAN_CHANNELS]


# --- the measurement, on synthetic frames ----------------------------------------------------------
CAN = SETUP.devices.can
MPC = SETUP.platform.actuator.metres_per_count
KILL = 10_000_000_000
MS = 1_000_000


def _frames(emcy_after_ms: list[float | None], hb_before_ms: float = 7.0,
            drive_hb_ms: tuple[float, ...] = (5.0,), earlier_hb_ms: tuple[float, ...] = ()) -> list[wire.Frame]:
    """A cycle every 4 ms up to the kill (SYNC, RPDOs, TPDOs: Operation enabled, moving), then EMCYs."""
    out: list[wire.Frame] = []
    for k in range(20):
        t = KILL - (20 - k) * 4 * MS + MS // 2
        out.append(wire.Frame(t, 0, cc.COB_SYNC, b""))
        for d in CAN.drives:
            b = CAN.bus_index(d.bus)
            tpdo = cc.TPDO1.pack(0x1237, 1000, 80 * (d.leg + 1))  # Operation enabled, moving
            out.append(wire.Frame(t + 100_000, b, cc.COB_TPDO1 + d.node_id, tpdo))
            out.append(wire.Frame(t + 200_000 + d.leg * 1000, b, cc.COB_RPDO1 + d.node_id, cc.RPDO1.pack(0x0F, 500)))
    for before in (*earlier_hb_ms, hb_before_ms):
        out.append(wire.Frame(KILL - round(before * MS), 0, cc.COB_HEARTBEAT + CAN.controller_node_id, b"\x05"))
    for d, after in zip(CAN.drives, emcy_after_ms, strict=True):
        b = CAN.bus_index(d.bus)
        for t in drive_hb_ms:
            out.append(wire.Frame(KILL + round(t * MS), b, cc.COB_HEARTBEAT + d.node_id, b"\x05"))
        if after is not None:
            out.append(wire.Frame(KILL + round(after * MS), b, cc.COB_EMCY + d.node_id,
                                cc.encode_emcy(cc.EMCY_HEARTBEAT, cc.error_register_for(cc.EMCY_HEARTBEAT))))
    random.Random(1).shuffle(out)  # the listener's order across buses is not the wire's
    return out


# the judge's logic on synthetic frames, for a consumer timeout of its own (not the shipped one)
C = 80.0


def test_analyse_times_the_reaction_from_the_kill() -> None:
    emcy = [73.0, 73.1, 73.2, 73.3, 73.4, 75.0]  # the last heartbeat 7 ms before the kill: its consumer at 73
    w = wire.analyse(_frames(emcy, earlier_hb_ms=(47.0, 27.0)), CAN, KILL, MPC)
    assert w.kill_to_last_controller_frame_ms == pytest.approx(-3.295)  # the last cycle's last RPDO
    assert w.last_controller_frame == f"0x{cc.COB_RPDO1 + CAN.drives[-1].node_id:03X}"
    assert w.kill_to_last_heartbeat_ms == pytest.approx(-7.0)
    assert w.controller_heartbeat_max_gap_ms == pytest.approx(20.0)
    assert w.kill_to_emcy_ms == pytest.approx(emcy)
    assert w.state_at_kill == ["OPERATION_ENABLED"] * 6
    assert w.leg_speed_at_kill_mm_per_s == pytest.approx(480 * cc.VELOCITY_UNIT_COUNTS_PER_S * MPC * 1000.0)
    assert w.drive_heartbeats_after == [1] * 6 and w.frames_after_kill_from_controller == 0
    row: dict = {}
    failures: list[str] = []
    fault_sw = 0x0218
    kill_judge.judge(row, w, [fault_sw] * 6, failures, C, TARGET_MS)
    assert failures == []
    assert row["kill_to_off_ms"] == pytest.approx(75.0) and row["last_heartbeat_to_off_ms"] == pytest.approx(82.0)
    assert row["final_state"] == "DRIVES_FAULT" and row["fault_kind"] == "EMCY_8130" and row["meets_target_100ms"]
    assert row["sim_stall_ms"] == 0.0 and row["controller_heartbeat_max_gap_ms"] == pytest.approx(20.0)


def test_a_stalled_simulator_process_is_measured_and_allowed_for() -> None:
    """The drives' heartbeats after the kill show how late the simulator process ran (10 ms producer)."""
    hb = (5.0, 15.0, 25.0, 65.0, 75.0, 85.0, 95.0, 105.0, 115.0, 125.0)  # a 40 ms gap: stalled ~25 ms
    w = wire.analyse(_frames([75.0] * 5 + [105.0], drive_hb_ms=hb), CAN, KILL, MPC)
    assert w.drive_heartbeat_max_gap_ms == pytest.approx(40.0)
    row: dict = {}
    failures: list[str] = []
    kill_judge.judge(row, w, [0x0218] * 6, failures, C, TARGET_MS)
    assert failures == [] and row["sim_stall_ms"] == pytest.approx(40.0 - 10.0 - kill_judge.SIM_POLL_MS)
    assert not row["meets_target_100ms"]  # reported as it was
    # a simulator 85 ms behind (100 ms gap) measures its own lag: a failure, unless the caller allows it (VM)
    hb = (5.0, 105.0, 115.0, 125.0, 135.0, 145.0, 155.0, 165.0, 175.0, 185.0)
    w = wire.analyse(_frames([150.0] * 6, drive_hb_ms=hb), CAN, KILL, MPC)
    failures = []
    kill_judge.judge({}, w, [0x0218] * 6, failures, C, TARGET_MS)
    assert any("behind the wire" in f for f in failures)
    failures = []
    kill_judge.judge(row, w, [0x0218] * 6, failures, C, TARGET_MS, late_limit_ms=math.inf)
    assert failures == [] and row["sim_late_ms"] == pytest.approx(85.0)


def test_judge_fails_what_the_consumer_did_not_do() -> None:
    def judge(emcy: list[float | None], sw: int = 0x0218, hb_before_ms: float = 7.0, consumer_ms: float = C,
              frames: list[wire.Frame] | None = None) -> list[str]:
        failures: list[str] = []
        frames = _frames(emcy, hb_before_ms) if frames is None else frames
        kill_judge.judge({}, wire.analyse(frames, CAN, KILL, MPC), [sw] * 6, failures, consumer_ms, TARGET_MS)
        return failures

    assert judge([75.0] * 6) == []
    assert any("no EMCY 0x8130 from legs [4]" in f for f in judge([75.0, 75.0, 75.0, None, 75.0, 75.0]))
    assert any("> 100.0 ms" in f for f in judge([75.0] * 5 + [101.0]))  # issue 9's target
    # within the target but 26 ms after the consumer timeout: not the prompt reaction the design counts on
    late = judge([91.0] * 6, hb_before_ms=15.0)
    assert not any("> 100.0 ms" in f for f in late) and any("the consumer reacted late" in f for f in late)
    assert any("not the consumer" in f for f in judge([50.0] * 6))  # 57 ms after the last heartbeat
    assert any("not all in Fault" in f for f in judge([75.0] * 6, sw=0x0237))  # still Operation enabled
    frames = _frames([75.0] * 6) + [wire.Frame(KILL + 2 * MS, 0, cc.COB_SYNC, b"")]  # the controller lives on
    assert any("controller frames after the kill" in f for f in judge([], frames=frames))
    # a frame while os.kill was still being called (the runner preempted, the daemon running on), or stamped
    # late by a loaded host: not after the kill
    assert wire.analyse(frames, CAN, KILL, MPC, alive_after_ns=KILL + 3 * MS).frames_after_kill_from_controller == 0
    # a consumer timeout that leaves the drive no reaction time within the target fails, however the run went
    assert any("misses the bound by design" in f for f in judge([95.0] * 6, consumer_ms=95.0))
    assert struct.calcsize("<Hih") == cc.TPDO1.size


def test_the_emulated_drives_wake_for_their_consumer_timeout_not_a_coarse_tick() -> None:
    """Wall-clock `hil-sim serve` waits for frames at most until the drives' next timer (DriveEmulator.idle_s),
    so a dead controller's drives fault on time, not at the serve loop's next 5 ms select() timeout."""
    rig = LockstepRig(CAN, SETUP.platform)
    try:
        rig.bring_up()
        for _ in range(30):
            rig.step()
        em = rig.emulator
        last_hb = max(d._last_ctrl_hb for d in em.drives)  # noqa: SLF001 - the controller dies after this cycle
        waits = []
        while not all(d.state is State402.FAULT for d in em.drives):
            waits.append(em.idle_s(0.005))
            rig.clock.advance(round(waits[-1] * 1e9))
            em.poll()
            assert len(waits) < 100
        off = rig.clock.seconds() - last_hb
        assert CONSUMER_MS / 1000 < off <= CONSUMER_MS / 1000 + TIMER_MARGIN_S + 1e-6
        assert all(d.error_code == cc.EMCY_HEARTBEAT for d in em.drives)
        assert max(waits) <= 0.005 and min(waits) < 0.005  # never longer than the loop's own timeout
    finally:
        rig.close()


def test_telemetry_gaps(tmp_path: Path) -> None:
    from rtcontrol.runtime.telemetry import FIELDS

    path = tmp_path / "telemetry.csv"
    ci = FIELDS.index("cycle")

    def write(cycles: list[int]) -> None:
        rows = []
        for c in cycles:
            r = ["0"] * len(FIELDS)
            r[ci] = str(c)
            rows.append(",".join(r))
        path.write_text(",".join(FIELDS) + "\n" + "\n".join(rows) + "\n")

    write([40, 41, 42])
    assert report.telemetry_gaps(path) == ("ok", 40, 42)
    write([40, 42])
    assert report.telemetry_gaps(path) == ("gap: cycle 42 after 40", 40, 42)


def test_the_bare_controller_is_killed_only_once_the_wire_shows_every_drive_settled_enabled() -> None:
    frames = _frames([None] * 6)  # TPDOs in Operation enabled every 4 ms up to the kill
    assert wire.settled_enabled(frames, CAN, KILL, settled_s=0.05)
    fault = cc.TPDO1.pack(0x0218, 1000, 0)
    assert not wire.settled_enabled(frames + [wire.Frame(KILL - MS, 2, cc.COB_TPDO1 + 5, fault)], CAN, KILL, 0.05)
    assert not wire.settled_enabled(frames, CAN, KILL + 200 * MS, settled_s=0.05)  # nothing fresh: not settled

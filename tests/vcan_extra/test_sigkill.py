"""The SIGKILL drill over real SocketCAN vcan0..2: `hil-sim serve` and the controller as two processes.

Runs where SocketCAN vcan exists (a lab PC, or the VM of tests/vcan/vm.py); skipped elsewhere with
the reason, unless RTCONTROL_VCAN=1 (set by the launcher), which turns a missing vcan into a failure
(tests/vcan/vcan_presence.py, through conftest.py).

The emulated VM runs Python ~15x slower: `rtcontrol daemon`'s loop cannot hold the >= 200 Hz the
shipped gains need there (its wall-clock cycles, TPDO deadline and overrun policy are the host's),
so the controller killed here is the drill's bare controller (`python -m rtcontrol.lab.drills.hold
hold`: the ordinary loop and drivers with a constant-volts law, e-stop chain reset, drives enabled,
SYNC + RPDO + heartbeat at a low rate). What is measured is on the drives' side and the same either
way: the consumer timeout (0x1016) as configured, in the simulator's wall clock. On the host,
tests/test_drill_sigkill.py kills the daemon itself over udp_multicast.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest

from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.lab.drills import definitions, process
from rtcontrol.lab.drills.definitions import FREE, drills_for
from rtcontrol.runs.setup import Setup
from rtcontrol.runs.sim.process import VCAN_CHANNELS

RATE_HZ = 50.0  # the bare controller's rate in the VM (heartbeat every cycle: 20 ms; configured 10, consumer 80)
# The plant sub-steps at platform.yaml's 5 kHz: ~0.6x real time in the VM, so a wall-clock simulator falls
# behind the bus and its drives see the controller's last heartbeat late. At 1 kHz (250 Hz mass-matrix
# refresh) it mostly keeps up; what lateness remains (the loaded host preempts the VM's vCPUs for 100+
# ms) the drill measures on the wire and adds to the bound, instead of failing at LATE_LIMIT_MS.
PHYSICS_HZ = 1000.0
STARTUP_S = 120.0  # a child Python importing numpy + canopen takes ~25 s in the emulated VM, more under load
BUDGET_S = 150.0  # no further attempt after this: the harness runs every tests/vcan test within 840 s


@pytest.mark.timeout(600)
def test_sigkilled_controller_process_drives_disable_through_their_consumer_over_vcan(tmp_path: Path) -> None:
    setup = Setup.load(CONFIG_DIR / "experiments" / FREE, CONFIG_DIR)
    drill = {d.name: d for d in drills_for(setup)}["daemon_sigkill"]
    consumer_ms = setup.devices.can.drive_consumer_timeout_s * 1000.0
    row = None
    t0 = time.monotonic()
    for attempt in range(3):  # a VM stall before the kill (longer than the consumer) faults the drives early
        row = process.run_process_drill(drill, CONFIG_DIR, tmp_path / f"try{attempt}", rate_hz=RATE_HZ,
                                   interface="socketcan", controller="hold", startup_s=STARTUP_S,
                                   listen_after_s=3.0, sdo_timeout_s=10.0, physics_rate_hz=PHYSICS_HZ,
                                   late_limit_ms=math.inf)
        print({k: row.get(k) for k in ("kill_to_off_ms", "last_heartbeat_to_off_ms", "kill_to_emcy_ms",
                                       "kill_to_last_controller_frame_ms", "sim_lag_ms", "sim_stall_ms",
                                       "drive_heartbeat_max_gap_ms", "leg_speed_at_kill_mm_per_s", "wall_s",
                                       "failures")}, flush=True)
        if not row["setup_failed"] or time.monotonic() - t0 > BUDGET_S:
            break
    assert row["passed"], row["failures"]
    assert row["mode"] == "wallclock, two processes over socketcan" and row["channels"] == list(VCAN_CHANNELS)
    assert row["drive_states_at_kill"] == ["OPERATION_ENABLED"] * 6
    assert row["daemon_exit"] == "SIGKILL" and row["controller_frames_after_kill"] == 0
    assert row["final_state"] == "DRIVES_FAULT" and row["fault_kind"] == "EMCY_8130"
    assert row["drive_states_after"] == ["FAULT"] * 6  # read back by SDO from the listener
    # the consumer, not luck: no drive faulted before its timeout after the controller's last heartbeat
    assert row["last_heartbeat_to_off_ms"] >= consumer_ms - 1.0
    assert row["kill_to_off_ms"] <= definitions.TARGET_MS + row["sim_late_ms"]  # issue 9's target (+ the VM's lateness)

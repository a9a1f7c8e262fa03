"""The verdict of the two-process SIGKILL drill: the wire around the kill against the bound.

The bound: every drive disabled <= TARGET_MS (issue 9: 100 ms) after the kill. The last controller
heartbeat precedes the kill by 0..controller_heartbeat_ms, so kill -> disabled is the consumer timeout
minus that, plus the drive's reaction; a death right after a heartbeat is the worst case, so the
configuration meets the target by design only if drive_consumer_timeout_ms + REACTION_SLACK_MS <=
TARGET_MS (checked: a failure otherwise), and each drive must fault between its consumer timeout
and that plus REACTION_SLACK_MS after the last heartbeat on the wire (the consumer, promptly).
How late the simulator process ran is measured on the wire (gaps in the drives' heartbeats, its
answer to the controller's last SYNC) and added to both; beyond LATE_LIMIT_MS the drill fails
(it would measure the simulator, not the drives) unless the caller allows it (the emulated VM).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

from drivers.canopen402 import codecs as cc
from drivers.canopen402.statemachine import State402, decode_state
from rtcontrol.lab.drills.definitions import TARGET_MS
from rtcontrol.lab.drills.report import telemetry_gaps
from rtcontrol.lab.drills.wire import Wire

SIM_POLL_MS = 5.0  # hil-sim serve's longest select() timeout (wall clock: shorter, to the drives' next timer)
LATE_LIMIT_MS = 50.0  # a simulator process further behind the wire than this makes the drill meaningless: fail
REACTION_SLACK_MS = 10.0  # the drive's reaction beyond its consumer timeout (the emulated one: wake-up + scheduling;
# a longer stall of the simulator process is measured, added)
MOVING_MM_PER_S = 0.5  # "the legs were moving": some leg faster than this in the last TPDOs before the kill


def judge(row: dict[str, Any], w: Wire, statuswords: list[int | None], failures: list[str], consumer_ms: float,
          bound_ms: float, heartbeat_ms: float = 10.0, late_limit_ms: float = LATE_LIMIT_MS) -> None:
    """Fill `row` with the wire's figures and append to `failures` what misses the bound or the design."""
    offs = w.kill_to_emcy_ms
    if consumer_ms + REACTION_SLACK_MS > bound_ms:  # a death right after a heartbeat would miss the bound
        failures.append(f"the configuration misses the bound by design: drive_consumer_timeout_ms {consumer_ms:g} + "
                        f"{REACTION_SLACK_MS:g} ms reaction > {bound_ms:g} ms after the kill")
    # how late the simulator process ran its ticks (a loaded host stalls it; the emulated drives cannot
    # react before they run): added to the bound, as the in-process model does with its late ticks
    gap = w.drive_heartbeat_max_gap_ms
    stall = 0.0 if gap is None else max(0.0, gap - heartbeat_ms - SIM_POLL_MS)
    lag = w.sim_lag_ms
    row["sim_stall_ms"] = stall
    row["sim_lag_ms"] = lag
    row["drive_heartbeat_max_gap_ms"] = gap
    late = max(stall, 0.0 if lag is None else max(0.0, lag - SIM_POLL_MS))
    row["sim_late_ms"] = late
    bound_ms += late
    row.update(
        kill_to_last_controller_frame_ms=w.kill_to_last_controller_frame_ms,
        last_controller_frame=w.last_controller_frame,
        controller_frames_after_kill=w.frames_after_kill_from_controller,
        kill_to_emcy_ms=offs,
        drive_states_at_kill=w.state_at_kill,
        emcy_before_kill=w.emcy_before_kill,
        leg_speed_at_kill_mm_per_s=w.leg_speed_at_kill_mm_per_s,
        drive_heartbeats_after_kill=w.drive_heartbeats_after,
        drive_nmt_after_kill=[None if s is None else f"0x{s:02X}" for s in w.drive_nmt_after],
        statusword_after=[None if s is None else f"0x{s:04X}" for s in statuswords],
        drive_states_after=[None if s is None else decode_state(s).name for s in statuswords],
    )
    hb = w.kill_to_last_heartbeat_ms
    row["last_heartbeat_to_kill_ms"] = None if hb is None else -hb
    row["controller_heartbeat_max_gap_ms"] = w.controller_heartbeat_max_gap_ms
    row["consumer_timeout_ms"] = consumer_ms
    seen = [t for t in offs if t is not None]
    row["kill_to_off_ms"] = max(seen) if len(seen) == 6 else None
    row["last_heartbeat_to_off_ms"] = (row["kill_to_off_ms"] - hb) if hb is not None and len(seen) == 6 else None
    row["meets_target_100ms"] = row["kill_to_off_ms"] is not None and row["kill_to_off_ms"] <= TARGET_MS
    faulted = all(s is not None and decode_state(s) is State402.FAULT for s in statuswords)
    codes = sorted({c for c in w.emcy_codes if c is not None})
    row["final_state"] = "DRIVES_FAULT" if faulted else "DRIVES_" + "/".join(
        sorted({"?" if s is None else decode_state(s).name for s in statuswords}))
    row["fault_kind"] = "/".join(f"EMCY_{c:04X}" for c in codes) or "NONE"
    if any(s != State402.OPERATION_ENABLED.name for s in w.state_at_kill):
        failures.append(f"drives not all in Operation enabled before the kill (last TPDOs: {w.state_at_kill})")
    if w.leg_speed_at_kill_mm_per_s is None or w.leg_speed_at_kill_mm_per_s < MOVING_MM_PER_S:
        failures.append(f"the legs were not moving at the kill ({w.leg_speed_at_kill_mm_per_s} mm/s)")
    if w.kill_to_last_controller_frame_ms is None:
        failures.append("the listener saw no controller frame before the kill")
    elif w.frames_after_kill_from_controller:
        failures.append(f"{w.frames_after_kill_from_controller} controller frames after the kill (the daemon lives?)")
    missing = [i + 1 for i, t in enumerate(offs) if t is None]
    if missing:
        failures.append(f"no EMCY 0x{cc.EMCY_HEARTBEAT:04X} from legs {missing} after the kill")
    elif row["kill_to_off_ms"] > bound_ms:
        failures.append(f"kill -> all drives disabled {row['kill_to_off_ms']:.1f} ms > {bound_ms:.1f} ms "
                        f"(target {bound_ms - late:g} + the simulator late {late:.1f})")
    if late > late_limit_ms:
        failures.append(f"the simulator process ran {late:.0f} ms behind the wire (> {late_limit_ms:g} ms): "
                        "the drill measured its lag, not the drives' reaction")
    if row["last_heartbeat_to_off_ms"] is not None and min(seen) - hb < consumer_ms - 1.0:
        failures.append(f"a drive faulted {min(seen) - hb:.1f} ms after the last controller heartbeat, "
                        f"before its {consumer_ms:g} ms consumer timeout: not the consumer")
    reaction_ms = consumer_ms + REACTION_SLACK_MS + late
    # (not where any simulator lateness is allowed, the emulated VM: its measured lateness falls short there)
    hb_to_off = row["last_heartbeat_to_off_ms"]
    if math.isfinite(late_limit_ms) and hb_to_off is not None and hb_to_off > reaction_ms:
        failures.append(f"the last drive faulted {hb_to_off:.1f} ms after the last controller "
                        f"heartbeat > {reaction_ms:.1f} ms (consumer {consumer_ms:g} + {REACTION_SLACK_MS:g} + "
                        f"the simulator late {late:.1f}): the consumer reacted late")
    if not faulted:
        failures.append(f"drives not all in Fault after the kill (statusword by SDO: {row['statusword_after']})")
    if codes and codes != [cc.EMCY_HEARTBEAT]:
        failures.append(f"EMCY codes {[f'0x{c:04X}' for c in codes]}, expected only 0x{cc.EMCY_HEARTBEAT:04X}")


def check_run_folder(row: dict[str, Any], runs: Path, failures: list[str]) -> None:
    """The run folder the service finished after the daemon died: summary.json, telemetry without a gap."""
    folders = sorted(p for p in runs.glob("*") if p.is_dir()) if runs.exists() else []
    if not folders:
        failures.append("the service left no run folder")
        row["telemetry"] = "no run folder"
        return
    run = folders[-1]
    row["run_folder"] = str(run)
    summary_file = run / "summary.json"
    deadline = time.monotonic() + 30.0
    while not summary_file.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    if summary_file.exists():
        s = json.loads(summary_file.read_text())
        row["run_summary"] = {"daemon_died": s.get("safety", {}).get("daemon_died"),
                              "final_state": s.get("safety", {}).get("final_state"), "rows": s.get("rows")}
        if s.get("safety", {}).get("daemon_died") is not True:
            failures.append("summary.json does not record daemon_died")
    else:
        failures.append("the service wrote no summary.json after the daemon died")
    verdict, first, last = telemetry_gaps(run / "telemetry.csv")
    row["cycles"] = [first, last]
    if verdict == "ok" and row.get("cycle_at_kill") is not None and last < row["cycle_at_kill"]:
        verdict = f"telemetry ends at cycle {last}, the daemon reported cycle {row['cycle_at_kill']} before the kill"
    row["telemetry"] = verdict
    if verdict != "ok":
        failures.append("telemetry: " + verdict)

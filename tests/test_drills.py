"""The safety drills: every drill in lockstep, two in wall clock at 250 Hz, the checker, the CLI."""

import dataclasses
import json
import math
import os
import re
from pathlib import Path

import pytest

from rtcontrol.cli import main as cli
from rtcontrol.core.config import load_yaml
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.lab.drills import definitions, suite
from rtcontrol.lab.drills import runner as drill_runner
from rtcontrol.lab.drills.configs import config_for_rate
from rtcontrol.lab.drills.definitions import FREE, drills_for
from rtcontrol.lab.drills.report import DrillReport, check_telemetry
from rtcontrol.lab.drills.suite import run_drill
from rtcontrol.runs.setup import Setup
from rtcontrol.runtime.telemetry import FIELDS

EXPERIMENTS = CONFIG_DIR / "experiments"
DRILLS = {d.name: d for d in drills_for(Setup.load(EXPERIMENTS / FREE, CONFIG_DIR))}
BUTTON = ("estop_free_motion", "estop_in_contact", "estop_force_hold")
ISSUE_17 = ("ft_nan_sample", "ft_lateral_over_range", "ft_pull", "encoder_jump")


WALLCLOCK_ATTEMPTS = 5  # a loaded 2-core CI host can stall a wall-clock session before its drill starts
# The wall-clock drills here check the e-stop paths (same-cycle detection, quick stop, off in 2 cycles,
# the drives' consumer after a kill), not the controller's own stall detections, which the lockstep
# drills above check at their stock limits. Their config copies ride out what a loaded host does to
# a Python loop (measured at load ~11: gaps up to ~100 ms between cycles, runs of 20+ late cycles), so
# that arming and the phase before the fault do not trip on it: feedback/TPDO/F/T timeouts 200 ms,
# 1 s of consecutive overruns.
LOADED_HOST_STALL_MS = 200.0
LOADED_HOST_OVERRUNS_S = 1.0


def loaded_host_config(rate_hz: float) -> Path:
    """config_for_rate's copy with the stall detections widened as above (the caller removes cfg.parent)."""
    cfg = config_for_rate(rate_hz, host_stall_ms=LOADED_HOST_STALL_MS)
    periods = math.ceil(LOADED_HOST_STALL_MS * rate_hz / 1000.0)
    for name, key, value in (("controller.yaml", "overruns_in_a_row", round(LOADED_HOST_OVERRUNS_S * rate_hz)),
                             ("devices.yaml", "tpdo_missing_limit", periods),
                             ("devices.yaml", "timeout_periods", periods)):  # fmt: skip
        text, n = re.subn(rf"(?m)^(\s+){key}: \d+", rf"\g<1>{key}: {value}", (cfg / name).read_text())
        assert n == 1, key
        (cfg / name).write_text(text)
    return cfg


def run(name: str, tmp_path: Path, config_dir: Path = CONFIG_DIR, lockstep: bool = True, **bounds: float) -> dict:
    d = DRILLS[name]
    if bounds:
        d = dataclasses.replace(d, bounds=dataclasses.replace(d.bounds, **bounds))
    setup = Setup.load(config_dir / "experiments" / d.experiment, config_dir)
    row = run_drill(d, setup, tmp_path / name, lockstep=lockstep)
    for attempt in range(2, WALLCLOCK_ATTEMPTS + 1):
        if not (row["setup_failed"] and not lockstep):
            break
        # the host stalled before the fault was injected (run_drills retries too): what the drill checks
        # (detection, reaction, final state) never ran, so that is no verdict on it
        row = run_drill(d, setup, tmp_path / f"{name}-{attempt}", lockstep=lockstep)
    # a failure, not a skip: a busy CI host must not hide a drill that can no longer arm
    assert not (row["setup_failed"] and not lockstep), (
        f"no wall-clock arm in {WALLCLOCK_ATTEMPTS} tries (load average {os.getloadavg()[0]:.1f}): {row['failures']}")
    return row


@pytest.mark.parametrize("name", [n for n, d in DRILLS.items() if d.special != "sigkill_process"])  # two processes:
def test_drill_passes_in_lockstep(name: str, tmp_path: Path) -> None:  # tests/test_drill_sigkill.py
    row = run(name, tmp_path)
    assert row["passed"], row["failures"]
    assert row["telemetry"] == "ok"
    if name == "daemon_sigkill_model":
        consumer_ms = Setup.load(EXPERIMENTS / FREE).devices.can.drive_consumer_timeout_s * 1000
        assert row["final_state"] == "DRIVES_FAULT" and row["fault_kind"] == "EMCY_8130"
        assert consumer_ms - 20 <= row["last_heartbeat_to_off_ms"] <= consumer_ms + 1  # the consumer, not luck
        assert row["kill_to_off_ms"] <= consumer_ms + 1
        return
    assert row["reset"] == "ok"
    assert f"{row['final_state']}/{row['fault_kind']}" == DRILLS[name].expected_text
    if name in BUTTON:
        # the cycle that reads the press puts the quick stop on the bus; the relay has cut power already
        assert row["detect_cycles"] == 0 and row["qs_cycle_offset"] == 0 and row["input_to_qs_ms"] == 0.0
        assert row["input_to_off_ms"] == 0.0
    elif name == "overrun_burst":
        assert row["detect_cycles"] == 19 and row["qs_cycle_offset"] == 1
    elif name == "realtime_stall":  # issue 17 item 6: the stalled cycle itself trips, quick stop in the next
        assert row["detect_cycles"] == 0 and row["qs_cycle_offset"] == 1
    elif name in ISSUE_17:  # NaN sample, lateral over-range, encoder jump: the cycle that reads it; the pull filtered
        bound = definitions.PULL_DETECT_CYCLES if name == "ft_pull" else 0
        assert row["detect_cycles"] <= bound and row["qs_cycle_offset"] == 0
        assert row["qs_to_off_ms"] <= definitions.PROTECTIVE_OFF_MS
    else:
        assert row["qs_cycle_offset"] == 0 and row["qs_to_off_ms"] <= 20.0
    if name in ("estop_software", "estop_heartbeat_lost"):
        # e-stop: disabled at the second SYNC after the quick stop (latched at the first), 2 periods at 1 kHz
        assert row["qs_to_off_cycles"] == definitions.ESTOP_OFF_CYCLES and row["qs_to_off_ms"] == 2.0


def test_a_wrong_expectation_fails_the_drill(tmp_path: Path) -> None:
    """The checker can fail: the button drill judged against a fault it does not cause."""
    d = dataclasses.replace(DRILLS["estop_force_hold"], expect_state="FAULT", expect_kind="FT_TIMEOUT",
                            experiment=FREE, phase="hold")
    row = run_drill(d, Setup.load(EXPERIMENTS / FREE), tmp_path / "wrong")
    assert not row["passed"]
    assert any("ended ESTOP/ESTOP_BUTTON, expected FAULT/FT_TIMEOUT" in f for f in row["failures"])


@pytest.fixture(scope="module")
def config_250(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = config_for_rate(250.0)
    yield cfg
    import shutil

    shutil.rmtree(cfg.parent, ignore_errors=True)


def test_config_for_rate_keeps_the_bias_duration(config_250: Path) -> None:
    assert load_yaml(config_250 / "controller.yaml").number("rate_hz") == 250.0
    base = load_yaml(CONFIG_DIR / "devices.yaml").section("ft_sensor").integer("software_bias_samples")
    assert load_yaml(config_250 / "devices.yaml").section("ft_sensor").integer("software_bias_samples") == base // 4
    consumer = load_yaml(CONFIG_DIR / "devices.yaml").section("can").number("drive_consumer_timeout_ms")
    assert load_yaml(config_250 / "devices.yaml").section("can").number("drive_consumer_timeout_ms") == consumer


@pytest.fixture(scope="module")
def loaded_250() -> Path:
    cfg = loaded_host_config(250.0)
    yield cfg
    import shutil

    shutil.rmtree(cfg.parent, ignore_errors=True)


def test_estop_in_free_motion_in_wall_clock_at_250_hz(loaded_250: Path, tmp_path: Path) -> None:
    row = run("estop_free_motion", tmp_path, loaded_250, lockstep=False)
    assert row["passed"], row["failures"]
    assert row["detect_cycles"] == 0 and row["qs_cycle_offset"] == 0  # same cycle, however late the cycle ran


def _verdict(rate_hz: float, lockstep: bool, qs_to_off_ms: float, cycles: int) -> tuple[bool, dict, list[str]]:
    runner = object.__new__(drill_runner.DrillRunner)  # the verdict alone: no session
    runner.lockstep, runner.period_ns, runner.failures = lockstep, round(1e9 / rate_hz), []
    row = {"qs_to_off_ms": qs_to_off_ms, "qs_to_off_cycles": cycles,
           "qs_to_off_host_late_ms": max(0.0, qs_to_off_ms - cycles * 1000.0 / rate_hz)}
    return runner._off_in_cycles(row, DRILLS["estop_software"].bounds), row, runner.failures


def test_wall_clock_estop_over_5_ms_by_the_hosts_lateness_alone_is_the_hosts() -> None:
    ok, row, failures = _verdict(500.0, False, 5.9, 2)  # 2 periods (4 ms) + 1.9 ms of late wake-ups
    assert ok and not failures and "1.9 ms of host lateness" in row["qs_to_off_verdict"]


def test_wall_clock_estop_a_cycle_late_or_too_slow_a_rate_fails() -> None:
    assert _verdict(500.0, False, 6.1, 3)[0] is False  # the software took a third cycle: the ms bound fails it
    ok, _, failures = _verdict(250.0, False, 8.2, 2)  # 2 periods at 250 Hz are 8 ms: cannot meet 5 ms
    assert ok and failures == ["2 periods at 250 Hz exceed the 5 ms bound: run the drill at a higher rate"]
    assert _verdict(1000.0, True, 6.0, 2)[0] is False  # lockstep has no host: the ms bound alone


def test_software_estop_in_wall_clock_at_500_hz(tmp_path: Path) -> None:
    cfg = loaded_host_config(500.0)  # run_drills in wall clock widens the stall limit less (WALLCLOCK_HOST_STALL_MS)
    try:
        row = run("estop_software", tmp_path, cfg, lockstep=False)
    finally:
        import shutil

        shutil.rmtree(cfg.parent, ignore_errors=True)
    assert row["passed"], row["failures"]
    assert row["qs_to_off_cycles"] <= definitions.ESTOP_OFF_CYCLES


def test_daemon_kill_in_wall_clock_at_250_hz(loaded_250: Path, tmp_path: Path) -> None:
    # generous: a loaded host wakes the simulator's ticks late; the drives' consumer itself is as configured
    consumer_ms = Setup.load(EXPERIMENTS / FREE, loaded_250).devices.can.drive_consumer_timeout_s * 1000
    row = run("daemon_sigkill_model", tmp_path, loaded_250, lockstep=False, off_after_kill_ms=250.0)
    assert row["passed"], row["failures"]
    assert consumer_ms - 1.0 <= row["last_heartbeat_to_off_ms"] <= 250.0


def test_telemetry_check_finds_gaps_and_wrong_rows(tmp_path: Path) -> None:
    path = tmp_path / "telemetry.csv"
    ci, si, fi = FIELDS.index("cycle"), FIELDS.index("state"), FIELDS.index("fault")

    def write(cycles: list[int], state: int = 6, fault: int = 1) -> None:
        rows = []
        for c in cycles:
            r = ["0"] * len(FIELDS)
            r[ci], r[si], r[fi] = str(c), str(state), str(fault)
            rows.append(",".join(r))
        path.write_text(",".join(FIELDS) + "\n" + "\n".join(rows) + "\n")

    write([1, 2, 3])
    assert check_telemetry(path, 3, 2, "ESTOP", "ESTOP_BUTTON") == "ok"
    assert check_telemetry(path, 4, 2, "ESTOP", "ESTOP_BUTTON") == "3 rows for 4 cycles"
    assert check_telemetry(path, 3, 2, "FAULT", "ESTOP_BUTTON").startswith("trip cycle records ESTOP")
    write([1, 3])
    assert check_telemetry(path, 2, -1, "", "") == "gap: row for cycle 3, expected 2"


def test_cli_needs_sim_and_known_names(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["drill", "estop"]) == 2
    assert cli.main(["drill", "estop", "--sim", "--only", "no_such_drill"]) == 2
    assert "no_such_drill" in capsys.readouterr().err


def test_cli_json_and_exit_code(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    rows = [{"name": "estop_free_motion", "passed": True, "failures": [], "telemetry": "ok"},
            {"name": "tpdo_lost", "passed": False, "failures": ["no quick stop seen on the bus"], "telemetry": "ok"}]
    seen = {}

    def fake(**kwargs: object) -> DrillReport:
        seen.update(kwargs)
        return DrillReport("wallclock", 250.0, [dict(r) for r in rows])

    monkeypatch.setattr(suite, "run_drills", fake)
    assert cli.main(["drill", "estop", "--sim", "--json", "--wallclock", "--rate-hz", "250"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["passed"] is False and [r["name"] for r in out["drills"]] == ["estop_free_motion", "tpdo_lost"]
    assert seen["lockstep"] is False and seen["rate_hz"] == 250.0
    assert seen["realtime"] is True  # wall clock runs with the service's timing settings unless told not to
    assert cli.main(["drill", "estop", "--sim", "--json", "--wallclock", "--no-realtime"]) == 1
    capsys.readouterr()
    assert seen["realtime"] is False and seen["rate_hz"] == 1000.0
    rows.pop()
    assert cli.main(["drill", "estop", "--sim"]) == 0
    assert "1/1 passed" in capsys.readouterr().out

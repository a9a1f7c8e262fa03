"""`rtcontrol daemon --sim-info FILE`: the daemon against a simulator in another process, on the path it
takes with the real platform (HardwareSession, devices.yaml re-addressed by DeviceConfig.with_addresses).

`hil-sim serve` (wall clock) runs the plant and every emulator; its CAN buses are `localcan` channels
(hil_sim.spawn.local_config: this host has no SocketCAN). The daemon is armed and runs Fig 9 through
its control socket, as an operator would. The config is tests/test_daemon.py's (250 Hz, generous
heartbeat timeouts, a plant that barely sinks when disabled); timeouts are generous, and nothing
asserted depends on the machine's speed.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import test_daemon
from test_daemon import RATE, Daemon, _make_config, read_csv, wait_for

from hil_sim.spawn import SimulatorChild, local_config

ROOT = Path(__file__).resolve().parents[1]
RUNNING, HOLD = 3, 2

base = test_daemon.base  # the fixture: a temporary folder the unprivileged client can reach
pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="the daemon test config names a motion group (as root)")


STALL_PERIODS = 50  # 200 ms at 250 Hz
# The simulator process stands in for the drives' hardware: SCHED_FIFO above the daemon's loop, which polls
# for the TPDOs after the first one and would otherwise starve it on this 2-core host (as in the drills)
SIM_FIFO, DAEMON_FIFO = 20, 10


def _make_two_process_config(base: Path) -> Path:
    """test_daemon's config on localcan, its feedback detections widened to ride out a 200 ms host stall.

    Across processes on wall clock the simulator's TPDOs and F/T records wait for that process to be
    scheduled; on this shared 2-core host it is at times late by more than the stock 3 periods (12 ms),
    which the stock config rightly calls a DRIVE_FEEDBACK_TIMEOUT (the drills test those detections).
    The daemon's SCHED_FIFO priority goes below the simulator's.
    """
    (base / "stock").mkdir()
    cfg = local_config(_make_config(base / "stock"), base / "config", tag=f"siminfo{os.getpid()}")
    for name, key, value in (("controller.yaml", "feedback_timeout_periods", STALL_PERIODS),
                             ("devices.yaml", "tpdo_missing_limit", STALL_PERIODS),
                             ("devices.yaml", "timeout_periods", STALL_PERIODS),
                             ("controller.yaml", "sched_fifo_priority", DAEMON_FIFO)):
        text, n = re.subn(rf"(?m)^(\s+){key}: \d+", rf"\g<1>{key}: {value}", (cfg / name).read_text())
        assert n == 1, key
        (cfg / name).write_text(text)
    # Fig 9's sponge and 5 N, its 11 mm step ramped over 4 s: test_daemon's plant (B raised, so that disabled
    # legs barely sink before the arm) cannot follow the step within the tracking limit
    (cfg / "fig9-ramp.yaml").write_text(
        "name: fig9-ramp\nduration_s: 5.0\nreference:\n  waypoints:\n    - {t_s: 0.0, z_mm: 0.0}\n"
        "    - {t_s: 4.0, z_mm: 11.0}\n  force_N: 5.0\nenvironment:\n  object: {z_mm: 9.0, stiffness_N_per_m: 4700}\n"
        "limits:\n  max_force_N: 30.0\n")
    return cfg


@pytest.mark.timeout(600)
def test_daemon_runs_fig9_against_a_simulator_process(base: Path) -> None:
    cfg = _make_two_process_config(base)
    fig9 = cfg / "fig9-ramp.yaml"
    with SimulatorChild(cfg, fig9, lockstep=False, fifo_priority=SIM_FIFO) as sim:
        info_file = base / "sim.json"
        info_file.write_text(json.dumps(sim.info))
        assert {b["interface"] for b in sim.info["can"]} == {"localcan"}
        d = Daemon(base, cfg=cfg, devices=["--sim-info", str(info_file)], ready_s=120)
        try:
            st = d.req(cmd="status")
            # the hardware path: no embedded simulator; the e-stop board (the simulator's pty) starts latched
            assert st["sim"] is False and st["rate_hz"] == RATE, st
            assert st["state"] == "ESTOP", (st, d.logtext())
            assert sim.proc.poll() is None
            rep = d.req(cmd="reset")
            assert rep["ok"] and rep["state"] == "DISABLED", (rep, d.logtext())
            rep = d.req(cmd="arm")  # HOLD only once every drive of the simulator reports Operation enabled
            assert rep["ok"] and rep["state"] == "HOLD", (rep, d.logtext())

            rep = d.req(cmd="start", experiment=str(fig9))
            assert rep["ok"] and rep["state"] == "RUNNING", (rep, d.logtext())
            run = Path(rep["run"])
            wait_for(lambda: (run / "summary.json").exists(), 120, "the run's summary.json")
            st = d.req(cmd="status")
            assert st["state"] == "HOLD" and st["experiment"]["finished_runs"] == 1, (st["faults"], d.logtext())
            assert st["devices"]["drive_missing"] == 0 and st["fault"] is None, st
        finally:
            d.stop()
        assert d.proc.returncode == 0, d.logtext()
        assert sim.proc.poll() is None  # the simulator outlives the controller, as the platform would

    summary = json.loads((run / "summary.json").read_text())
    assert summary["name"] == "fig9-ramp"
    assert summary["safety"]["completed"] is True and summary["safety"]["final_state"] == "HOLD", summary["safety"]
    assert summary["safety"]["events"] == [] and summary["safety"]["daemon_died"] is False
    assert summary["contact"]["time_s"] is not None  # the sponge of the simulator process was reached
    assert summary["force"]["steady_state_error_N"] is not None
    # localcan buses: no can.log, and the summary and the daemon's log say why
    assert summary["can_log"]["file"] is None and "localcan" in summary["can_log"]["reason"], summary["can_log"]
    assert not (run / "can.log").exists()
    log = (base / "daemon.log").read_text()
    assert "devices at the simulator process's addresses" in log and "can.log: not recorded" in log
    assert (run / "config" / "experiment.yaml").exists()

    rows = read_csv(run / "telemetry.csv")
    running = [r for r in rows if int(r["state"]) == RUNNING]
    assert summary["rows"] == len(rows)
    assert len(running) >= 5.0 * RATE - 2, len(running)  # the whole 5 s ran, one row per cycle
    cycles = [int(r["cycle"]) for r in rows]
    assert cycles == list(range(cycles[0], cycles[0] + len(cycles)))  # no gap
    assert int(rows[-1]["state"]) == HOLD
    assert max(r["force_N"] for r in running) > 1.0  # the simulated sponge pushed back
    # (drive_missing may count a late TPDO now and then on a loaded host: no fault, which is what matters)


def test_sim_and_sim_info_exclude_each_other(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "rtcontrol.cli", "daemon", "--sim", "--sim-info", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "not allowed with argument --sim" in r.stderr, r.stderr


def test_a_bad_sim_info_file_is_a_config_error(tmp_path: Path) -> None:
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "other.json").write_text(json.dumps({"can": [{"name": "nope", "interface": "localcan",
                                                              "channel": "x"}], "ft_sensor": None}))
    for name, expect in (("missing.json", "cannot read it"), ("bad.json", "not JSON"),
                         ("other.json", "serves no bus named")):
        r = subprocess.run([sys.executable, "-m", "rtcontrol.cli", "daemon", "--sim-info", str(tmp_path / name),
                            "--socket", str(tmp_path / "s.sock"), "--runs", str(tmp_path / "runs")],
                           capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert r.returncode == 2 and expect in r.stderr, (name, r.returncode, r.stderr[-2000:])
        assert not (tmp_path / "s.sock").exists()

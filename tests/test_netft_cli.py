"""`hil-sim netft` runs the emulator alone, as its own process, until SIGTERM/SIGINT."""

from __future__ import annotations

import re
import signal
import subprocess
import sys

import pytest

from drivers.netft.config import FilterConfig, NetFTConfig
from drivers.netft.driver import NetFTSensor
from hil_sim import cli


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_standalone_emulator_serves_a_client_and_stops_on_signal(sig):
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil_sim.cli", "netft", "--port", "0", "--http-port", "0",
         "--cpf", "250000", "--cpt", "5000", "--wrench", "0,0,5,0,0.5,0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        m = re.search(r"udp://([\d.]+):(\d+)\s+calibration (http://\S+)", line)
        assert m, line
        cfg = NetFTConfig(
            host=m.group(1), port=int(m.group(2)), url=m.group(3), counts_per_force=None, counts_per_torque=None,
            http_timeout_s=10.0, filter=FilterConfig("none", 100.0), bias_on_start="none", timeout_periods=1000,
        )  # fmt: skip
        with NetFTSensor(cfg) as drv:
            drv.start()
            assert drv.calibration.counts_per_force == 250000 and drv.calibration.counts_per_torque == 5000
            fresh = 0
            for _ in range(1000):
                if drv.wait(10.0) and drv.read().fresh:
                    fresh += 1
                    if fresh >= 20:
                        break
            assert fresh >= 20
            assert drv.sample.wrench[2] == pytest.approx(5.0) and drv.sample.wrench[4] == pytest.approx(0.5)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        assert "stopped after" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_bad_arguments_exit_with_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["netft", "--wrench", "1,2,3"])
    assert exc.value.code == 2
    assert "6 comma-separated numbers" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main([])


def test_port_in_use_is_reported(capsys):
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        assert cli.main(["netft", "--port", str(s.getsockname()[1]), "--http-port", "0"]) == 2
        assert "cannot start" in capsys.readouterr().err
    finally:
        s.close()

"""The unit files: `systemd-analyze verify` passes, and they say what the daemon relies on."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "systemd"
SERVICES = ("rtcontrol.service", "hil-sim.service", "can-bringup.service")


def _analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:  # install it (Debian: the systemd package); never skip silently
        subprocess.run(["apt-get", "install", "-y", "-q", "systemd"], capture_output=True, timeout=600)
        exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.fail("systemd-analyze is not installed and `apt-get install -y systemd` did not provide it")
    return exe


def test_systemd_analyze_verify(tmp_path: Path) -> None:
    exe = _analyze()
    venv_bin = Path(sys.executable).parent
    for name in SERVICES:
        # the units name the install prefix /opt/rtcontrol; verify checks that the binaries exist
        text = (UNITS / name).read_text().replace("/opt/rtcontrol/.venv/bin", str(venv_bin))
        (tmp_path / name).write_text(text)
    env = {"SYSTEMD_LOG_LEVEL": "notice", "PATH": "/usr/sbin:/usr/bin:/sbin:/bin"}
    r = subprocess.run([exe, "verify", "--man=no", *[str(tmp_path / n) for n in SERVICES]],
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stderr.strip() == "", r.stderr


def _unit(name: str) -> dict[str, dict[str, str]]:
    """Sections -> {key: last value} (systemd keys may repeat; the checks here need the last one)."""
    out: dict[str, dict[str, str]] = {}
    section = ""
    for line in (UNITS / name).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            out.setdefault(section, {})
        else:
            key, _, value = line.partition("=")
            out[section][key.strip()] = value.strip()
    return out


def test_rtcontrol_service_settings() -> None:
    s = _unit("rtcontrol.service")["Service"]
    assert s["Type"] == "notify" and s["NotifyAccess"] == "all"  # the pings come from a child of the main PID
    assert s["WatchdogSec"] and s["Restart"] == "on-failure"
    assert s["CPUSchedulingPolicy"] == "fifo" and int(s["CPUSchedulingPriority"]) > 0
    assert s["CPUSchedulingResetOnFork"] == "yes"  # the service process and helpers do not inherit FIFO
    assert s["LimitMEMLOCK"] == "infinity" and int(s["LimitRTPRIO"]) >= int(s["CPUSchedulingPriority"])
    assert s["User"] == "rtcontrol" and s["RuntimeDirectory"] == "rtcontrol"
    assert set(s["CapabilityBoundingSet"].split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    assert s["ProtectSystem"] == "strict" and s["NoNewPrivileges"] == "yes" and s["RestrictRealtime"] == "no"
    assert "rtcontrol daemon" in s["ExecStart"] and "check-config" in s["ExecStartPre"]
    assert s["KillMode"] == "mixed"


def test_can_bringup_sets_bitrate_and_queue() -> None:
    text = (UNITS / "can-bringup.service").read_text()
    for bus in ("can0", "can1"):
        assert f"ip link set dev {bus} type can bitrate 1000000" in text
        assert f"ip link set dev {bus} txqueuelen 1000 up" in text
    assert "type vcan" in text
    assert "TransmitQueueLength=1000" in (UNITS / "80-can.link").read_text()
    assert "Kind=vcan" in (UNITS / "80-vcan0.netdev").read_text()

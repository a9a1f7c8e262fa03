"""The socket clients (status, arm, ..., `run` without --sim) find the socket of the daemon's --config folder.

No daemon: a socket path nobody serves is reported unreachable (exit 3) with that path in the message.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rtcontrol.cli.main import main
from rtcontrol.service.client import EXIT_UNREACHABLE

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.delenv("RTCONTROL_SOCKET", raising=False)
    cfg = tmp_path / "etc-rtcontrol"
    cfg.mkdir()
    (cfg / "service.yaml").write_text(f"socket: {tmp_path / 'from-config.sock'}\n")
    return cfg


@pytest.mark.parametrize("cmd", ["status", "arm", "estop", "disarm"])
def test_the_clients_read_the_config_folders_service_yaml(config: Path, cmd: str,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert main([cmd, "--config", str(config), "--timeout", "2"]) == EXIT_UNREACHABLE
    err = capsys.readouterr().err
    assert "cannot reach the daemon" in err and str(config.parent / "from-config.sock") in err


def test_socket_and_environment_win_over_the_config_folder(config: Path, monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    other = config.parent / "explicit.sock"
    assert main(["status", "--config", str(config), "--socket", str(other)]) == EXIT_UNREACHABLE
    assert str(other) in capsys.readouterr().err
    monkeypatch.setenv("RTCONTROL_SOCKET", str(config.parent / "env.sock"))
    assert main(["status", "--config", str(config)]) == EXIT_UNREACHABLE
    assert str(config.parent / "env.sock") in capsys.readouterr().err
    assert main(["status", "--config", str(config), "--socket", str(other)]) == EXIT_UNREACHABLE
    assert str(other) in capsys.readouterr().err


def test_run_without_sim_reads_the_config_folders_service_yaml(config: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    exp = ROOT / "config" / "experiments" / "fig9-sponge-5N.yaml"
    assert main(["run", str(exp), "--config", str(config)]) == EXIT_UNREACHABLE
    assert str(config.parent / "from-config.sock") in capsys.readouterr().err


def test_the_status_client_loads_no_can_canopen_or_numpy(config: Path) -> None:
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "rtcontrol.cli", "status", "--config", str(config)],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == EXIT_UNREACHABLE, r.stderr[-500:]
    imported = {line.rsplit("|", 1)[1].strip() for line in r.stderr.splitlines() if line.startswith("import time:")}
    heavy = sorted(m for m in imported if m.split(".")[0] in ("can", "canopen", "numpy", "hil_sim", "drivers"))
    assert not heavy


def test_status_watch_loads_no_can_canopen_numpy_or_foxglove(config: Path) -> None:
    # `status --watch` is a socket client like `status`; the Foxglove server is the daemon's (--live) alone
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "rtcontrol.cli", "status", "--watch", "--config",
                        str(config)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == EXIT_UNREACHABLE, r.stderr[-500:]
    imported = {line.rsplit("|", 1)[1].strip() for line in r.stderr.splitlines() if line.startswith("import time:")}
    heavy = sorted(m for m in imported if m.split(".")[0] in ("can", "canopen", "numpy", "hil_sim", "drivers",
                                                              "foxglove", "curses"))
    assert not heavy, heavy

"""The installed package: the wheel carries the default config and py.typed, and runs outside the checkout.

The slow test builds the wheel from a copy of the source tree, installs it into a fresh venv in a
temporary folder (its dependencies from the package index or pip's cache), and runs `rtcontrol
init-config` and `rtcontrol demo` there, with no checkout on sys.path.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from rtcontrol.cli.main import main
from rtcontrol.core import paths
from rtcontrol.core.errors import RtControlError

ROOT = Path(__file__).resolve().parents[1]
CONFIG_FILES = sorted(str(p.relative_to(ROOT / "config")) for p in (ROOT / "config").rglob("*") if p.is_file())


def test_every_package_of_the_tree_is_listed_in_pyproject():
    # the list is explicit (pyproject.toml says why): a new package left out would be missing from the wheel
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    # every folder with an __init__.py under the three top-level packages (setuptools' find, without setuptools)
    found = {".".join(p.parent.relative_to(ROOT).parts) for top in ("rtcontrol", "drivers", "hil_sim")
             for p in (ROOT / top).rglob("__init__.py")}
    assert found - listed == set()
    assert listed - found == {"rtcontrol.defaults", "rtcontrol.defaults.experiments"}


def test_init_config_copies_the_defaults_and_will_not_overwrite(tmp_path, capsys):
    assert paths.CONFIG_DIR == ROOT / "config"  # from a checkout: the checkout's files
    dest = tmp_path / "cfg"
    assert main(["init-config", str(dest)]) == 0
    assert sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file()) == CONFIG_FILES
    assert (dest / "controller.yaml").read_bytes() == (ROOT / "config" / "controller.yaml").read_bytes()
    (dest / "controller.yaml").write_text("# mine\n")
    with pytest.raises(RtControlError, match="--force"):
        paths.init_config(dest)
    assert main(["init-config", str(dest)]) == 2  # a usage error, the user's edit kept
    assert (dest / "controller.yaml").read_text() == "# mine\n"
    assert main(["init-config", "--force", str(dest)]) == 0
    assert (dest / "controller.yaml").read_bytes() == (ROOT / "config" / "controller.yaml").read_bytes()


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out.split()
    assert out[0] == "rtcontrol" and out[1][0].isdigit()


def _run(cmd: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    # a clean environment: no PYTHONPATH or venv of the checkout leaking into the installed one
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{' '.join(cmd)} -> {p.returncode}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_wheel_installs_into_a_fresh_venv_and_runs_the_demo(tmp_path):
    # build from a copy: a stale build/ of the checkout must not leak deleted modules into the wheel
    src = tmp_path / "src"
    anywhere = shutil.ignore_patterns("*.egg-info", "__pycache__", ".*_cache", ".hypothesis")

    def ignore(folder: str, names: list[str]) -> set[str]:
        top = {".venv", "build", ".git", "runs", "sweeps", "demo-output"} if Path(folder) == ROOT else set()
        return set(anywhere(folder, names)) | (top & set(names))

    shutil.copytree(ROOT, src, ignore=ignore)
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(src)], tmp_path)
    (wheel,) = dist.glob("rtcontrol-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {f"rtcontrol/defaults/{f}" for f in CONFIG_FILES} <= names
    assert {"rtcontrol/py.typed", "drivers/py.typed", "hil_sim/py.typed"} <= names
    assert not any(n.startswith(("config/", "tests/")) for n in names)

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], tmp_path)
    bindir = venv / "bin"
    _run([str(bindir / "python"), "-m", "pip", "install", "-q", str(wheel)], tmp_path, timeout=600)
    shutil.rmtree(src)  # nothing of the source tree left to fall back on

    work = tmp_path / "work"  # cwd outside the checkout: the checkout is not importable from here
    work.mkdir()
    rt = str(bindir / "rtcontrol")
    where = _run([str(bindir / "python"), "-c", "import rtcontrol.core.paths as p; print(p.CONFIG_DIR)"], work)
    assert "site-packages" in where.stdout and str(ROOT) not in where.stdout
    _run([str(bindir / "hil-sim"), "serve", "--help"], work)  # the other console script starts
    sim = _run([str(bindir / "python"), "-c", "import hil_sim.rigs as r; print(r.CONFIG)"], work)
    assert sim.stdout == where.stdout  # the simulator reads the same packaged defaults
    version = _run([rt, "--version"], work).stdout.strip()
    assert version.startswith("rtcontrol ") and version.split()[1] == wheel.name.split("-")[1]
    _run([rt, "init-config", "cfg"], work)
    assert sorted(str(p.relative_to(work / "cfg")) for p in (work / "cfg").rglob("*") if p.is_file()) == CONFIG_FILES
    _run([rt, "check-config"], work)  # the packaged defaults themselves, read in site-packages
    _run([rt, "check-config", "--config", "cfg"], work)
    demo = _run([rt, "demo", "--config", "cfg", "--out", "runs"], work)
    (run,) = (work / "runs").iterdir()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["safety"]["completed"] is True
    assert (run / "telemetry.csv").is_file() and (run / "plot.png").is_file()
    assert run.name in demo.stdout + demo.stderr

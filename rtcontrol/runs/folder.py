"""Run folders: a new folder per run, the resolved configuration copied into it, JSON without NaN."""

from __future__ import annotations

import dataclasses
import math
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from drivers.wiring import DeviceConfig

if TYPE_CHECKING:
    from rtcontrol.runs.setup import Setup


def run_folder(out: Path, name: str) -> Path:
    """A new `<name>-<time>[-n]/` folder with its config/ subfolder (never reuses one)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    folder = out / f"{name}-{stamp}"
    n = 1
    while folder.exists():
        n += 1
        folder = out / f"{name}-{stamp}-{n}"
    (folder / "config").mkdir(parents=True)
    return folder


def write_resolved_config(folder: Path, s: Setup, devices: DeviceConfig) -> None:
    cfg = folder / "config"
    shutil.copyfile(s.experiment.file, cfg / "experiment.yaml")
    shutil.copyfile(s.platform_file, cfg / "platform.yaml")
    shutil.copyfile(s.controller_file, cfg / "controller.yaml")
    shutil.copyfile(s.devices_file, cfg / "devices.yaml")
    resolved = {
        "can": [dataclasses.asdict(b) for b in devices.can.buses],
        "ft_sensor": {"host": devices.ft.host, "port": devices.ft.port, "url": devices.ft.url},
        "estop": devices.estop.port if devices.estop else None,
        "haptic": devices.haptic.port if devices.haptic else None,
    }
    (cfg / "addresses.yaml").write_text(yaml.safe_dump(resolved, sort_keys=False))


def clean_json(obj):  # noqa: ANN001, ANN202 - JSON has no NaN
    if isinstance(obj, dict):
        return {k: clean_json(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [clean_json(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj

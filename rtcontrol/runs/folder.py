"""Run folders: a new folder per run, the resolved configuration copied into it, JSON without NaN."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from drivers.wiring import DeviceConfig
from rtcontrol.control.supervisor import State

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


INCOMPLETE = "incomplete"  # in a run folder from its start until its summary.json is written


def mark_incomplete(folder: Path, why: str) -> None:
    """Say in the folder that its run has not finished (yet): removed once summary.json is written, so a
    folder left by a killed recorder (SIGKILL, power loss, a full disk) says so; `rtcontrol summarize`."""
    (folder / INCOMPLETE).write_text(f"{why.rstrip()}\npid: {os.getpid()}\n")


def incomplete_owner(folder: Path) -> int | None:
    """The pid that marked `folder` incomplete (its recorder), or None if unmarked or unknown."""
    try:
        for line in (folder / INCOMPLETE).read_text().splitlines():
            if line.startswith("pid: "):
                return int(line[5:])
    except (OSError, ValueError):
        pass
    return None


def note_time_base(folder: Path, tb: dict) -> None:
    """Keep the run's time base in its `incomplete` marker once it is known: a recorder killed before
    summary.json leaves can.log already on it, and `rtcontrol summarize` must say so (marker_time_base)."""
    with (folder / INCOMPLETE).open("a") as f:
        f.write("time_base: " + json.dumps(clean_json(tb), sort_keys=True) + "\n")


def marker_time_base(folder: Path) -> dict:
    """The time base note_time_base left in the folder's `incomplete` marker ({} if none)."""
    try:
        lines = (folder / INCOMPLETE).read_text().splitlines()
    except OSError:
        return {}
    for line in reversed(lines):
        if line.startswith("time_base: "):
            try:
                tb = json.loads(line[len("time_base: "):])
            except ValueError:
                return {}
            return tb if isinstance(tb, dict) else {}
    return {}


def mark_complete(folder: Path) -> None:
    """summary.json is written: the folder is finished."""
    (folder / INCOMPLETE).unlink(missing_ok=True)


def write_resolved_config(folder: Path, s: Setup, devices: DeviceConfig, experiment_bytes: bytes | None = None) -> None:
    """config/: the four files (the experiment's `experiment_bytes` when given: the bytes that were validated)."""
    cfg = folder / "config"
    if experiment_bytes is None:
        shutil.copyfile(s.experiment.file, cfg / "experiment.yaml")
    else:
        (cfg / "experiment.yaml").write_bytes(experiment_bytes)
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


TIME_BASE = "t = 0 at the experiment's start: the first RUNNING cycle (t_s = (cycle - t0_cycle) * dt_s)"


def start_cycle(path: Path) -> int | None:
    """The cycle of telemetry.csv's first RUNNING row (the experiment's start), or None if it never ran."""
    running = float(int(State.RUNNING))
    with path.open() as f:
        header = f.readline().rstrip("\n").split(",")
        ic, ist = header.index("cycle"), header.index("state")
        for line in f:
            parts = line.split(",")
            try:
                if len(parts) == len(header) and float(parts[ist]) == running:
                    return int(float(parts[ic]))
            except ValueError:
                continue
    return None


def rebase_telemetry(path: Path, dt: float, t0_cycle: int | None = None) -> int | None:
    """Rewrite telemetry.csv's t_s on the folder's time base: (cycle - t0_cycle) * dt, t0_cycle the first
    RUNNING cycle (the rows before it, the bias, reset and arm, get t < 0). Returns t0_cycle; None (file
    untouched) if the experiment never started.

    Done once the drainer has finished (never in the cycle, which writes t_s = cycle * dt: it cannot know
    in advance when the start will come); the file is replaced whole, atomically.
    """
    t0_cycle = start_cycle(path) if t0_cycle is None else t0_cycle
    if t0_cycle is None:
        return None
    tmp = path.with_name(path.name + ".part")
    with path.open() as src, tmp.open("w", buffering=1 << 16) as dst:
        header = src.readline()
        dst.write(header)
        names = header.rstrip("\n").split(",")
        ic, it = names.index("cycle"), names.index("t_s")
        for line in src:
            parts = line.rstrip("\n").split(",")
            if len(parts) != len(names):
                continue  # a half-written last line (a killed drainer)
            try:
                parts[it] = f"{(int(float(parts[ic])) - t0_cycle) * dt:.10g}"
            except ValueError:
                continue
            dst.write(",".join(parts) + "\n")
    tmp.replace(path)
    return t0_cycle


def rebase_can_log(path: Path, clock_at_t0_s: float) -> int:
    """Put can.log on the folder's time base: every frame's timestamp less `clock_at_t0_s` (the recorder's
    clock at t = 0), so the frames of the start-up get t < 0. The rest of each line is kept byte for byte;
    the file is replaced whole, atomically. Returns the frames rewritten.

    The timestamps stay candump -L's `(seconds.microseconds)`; python-can's readers take a negative one
    (can.LogReader, `python -m can.logconvert`), can-utils' parse the seconds as unsigned (docs/run-folder.md).
    """
    tmp = path.with_name(path.name + ".part")
    n = 0
    with path.open() as src, tmp.open("w", buffering=1 << 16) as dst:
        for line in src:
            stamp, sep, rest = line.partition(") ")
            if sep and stamp.startswith("("):
                try:
                    t = float(stamp[1:]) - clock_at_t0_s
                except ValueError:
                    dst.write(line)
                    continue
                dst.write(f"({can_stamp(t)}) {rest}")
                n += 1
            else:
                dst.write(line)
    tmp.replace(path)
    return n


def can_stamp(t_s: float) -> str:
    """A can.log timestamp as candump -L writes it (microseconds), never `-0.000000`."""
    return f"{round(t_s, 6) + 0.0:.6f}"


def write_summary_json(folder: Path, summary: dict) -> None:
    """summary.json, whole or not at all: written beside it and renamed, so that a reader waiting for the
    file (`rtcontrol run` on the daemon, a test) never reads it half-written."""
    tmp = folder / "summary.json.part"
    tmp.write_text(json.dumps(clean_json(summary), indent=2, sort_keys=True))
    tmp.replace(folder / "summary.json")

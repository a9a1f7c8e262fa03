"""Config folder copies for the drills: one at another control rate, one for the two-process drill.

Every change is made on the parsed YAML (rtcontrol.core.overlay), so a moved or renamed key fails
loudly instead of leaving the copy unchanged; the copies lose the originals' comments.
"""

from __future__ import annotations

import math
import random
import shutil
import tempfile
from pathlib import Path
from typing import Any

from rtcontrol.core import overlay
from rtcontrol.core.config import load_yaml
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.lab.drills.channel import free_udp_ports
from rtcontrol.runs.sim.process import VCAN_CHANNELS

# The simulator process stands in for the drives' own hardware, whose timing does not depend on how
# loaded the controller PC is: it runs SCHED_FIFO when permitted (it sleeps in select() between
# frames, never spins). Without it, on a loaded host, the controller's TPDO wait starves it.
SIM_FIFO_PRIORITY = 20
# The daemon's loop (and the bare controller) run SCHED_FIFO too, below the simulator, as on the lab PC
# (there: 80, pinned): on this loaded shared host a SCHED_OTHER daemon stalled 70+ ms at times, past
# the drives' consumer timeout less a heartbeat period, and the drives faulted before the kill.
DAEMON_FIFO_PRIORITY = SIM_FIFO_PRIORITY - 10
# The controller's own detections (feedback/TPDO/F/T timeouts, overruns, drive and e-stop board
# heartbeats) are widened in the drill's copy to ride out a host stall this long: on a loaded shared
# host they otherwise trip before the kill. They are the other drills' subject. (A stall longer than the
# drives' consumer timeout minus the controller heartbeat period faults the drives themselves.)
HOST_STALL_MS = 100
HOST_STALL_S = HOST_STALL_MS / 1000.0
# The in-process wall-clock drills on this shared host: the loop's feedback timeout (the stall limit, the
# F/T age limit) rides out host stalls this long, kept well below the e-stop board's 50 ms heartbeat
# timeout so the stall drill (the timeout + 2 periods) ends as the stall, not as a lost board link.
WALLCLOCK_HOST_STALL_MS = 30
FT_CUTOFF_FRACTION = 0.4  # at low drill rates the F/T low-pass cutoff is capped at this fraction of the rate


def _number(x: float) -> float | int:
    """A whole float as an int, as the YAML text `250` reads (the copies keep the originals' types)."""
    return int(x) if float(x).is_integer() else x


def config_for_rate(rate_hz: float, base: Path = CONFIG_DIR, host_stall_ms: float = 0.0) -> Path:
    """A temporary copy of the config folder with controller.yaml's rate_hz replaced (caller removes it).

    `host_stall_ms`: limits.feedback_timeout_periods raised to cover a host stall this long (wall clock
    on a shared host: a longer gap between cycles is a REALTIME_STALL).
    """
    tmp = Path(tempfile.mkdtemp(prefix=f"rtcontrol-drill-{int(rate_hz)}hz-"))
    dst = tmp / "config"
    shutil.copytree(base, dst)
    ctl: dict[str, Any] = {"rate_hz": _number(rate_hz)}
    if host_stall_ms > 0:
        configured = load_yaml(base / "controller.yaml").section("limits").integer("feedback_timeout_periods", 3)
        ctl["limits.feedback_timeout_periods"] = max(configured, math.ceil(host_stall_ms * rate_hz / 1000.0))
    overlay.overlay_file(dst / "controller.yaml", dst / "controller.yaml", ctl)
    # the F/T software bias averages a number of samples: keep its duration (SimSession.prepare
    # allows 0.5 s for it), not its count
    dev = overlay.load(dst / "devices.yaml")
    samples = dev.get("ft_sensor", {}).get("software_bias_samples")
    if samples is not None:
        base_rate = load_yaml(base / "controller.yaml").number("rate_hz")
        samples = max(10, round(int(samples) * rate_hz / base_rate))
        overlay.dump(overlay.apply(dev, {"ft_sensor.software_bias_samples": samples}), dst / "devices.yaml")
    return dst


def make_configs(base: Path, dst: Path, rate_hz: float, interface: str, realtime: bool = False,
                 seed: int | None = None, physics_rate_hz: float | None = None) -> Path:
    """`dst/config`: the config folder at `rate_hz` on the cross-process `interface`.

    The copy keeps the drives' timing (heartbeats, the 0x1016 consumer timeout); it changes the rate
    (the F/T bias keeps its duration; the F/T low-pass stays below Nyquist), the CAN channels
    (udp_multicast: a random group and port per bus; localcan: channels named for this drill), widens
    the controller's own detections to ride out a HOST_STALL_MS stall and, unless `realtime`, lowers the
    real-time host settings (SCHED_FIFO DAEMON_FIFO_PRIORITY, below the simulator's; no CPU pin or
    cpu_dma_latency: the daemon shares the host with the simulator process).
    `physics_rate_hz`: the plant's sub-step rate (and its mass-matrix refresh at most a quarter of
    it), for a simulator that cannot otherwise keep real time (the emulated VM).
    """
    tmp = config_for_rate(rate_hz, base)
    cfg = dst / "config"
    try:
        if cfg.exists():
            shutil.rmtree(cfg)
        shutil.copytree(tmp, cfg)
    finally:
        shutil.rmtree(tmp.parent, ignore_errors=True)
    stall_periods = max(1, math.ceil(HOST_STALL_S * rate_hz))
    ctl: dict[str, Any] = {"limits.feedback_timeout_periods": stall_periods,
                           "limits.overruns_in_a_row": 10 * stall_periods}
    if not realtime:
        ctl.update({"timing.sched_fifo_priority": DAEMON_FIFO_PRIORITY, "timing.cpu": None,
                    "timing.dma_latency": False})
    overlay.overlay_file(cfg / "controller.yaml", cfg / "controller.yaml", ctl)
    if physics_rate_hz is not None:
        plat = overlay.load(cfg / "platform.yaml")
        refresh = float(plat["simulation"]["mass_matrix_refresh_hz"])
        overlay.dump(overlay.apply(plat, {"simulation.physics_rate_hz": _number(physics_rate_hz),
                                          "simulation.mass_matrix_refresh_hz": _number(min(refresh,
                                                                                           physics_rate_hz / 4))},
                                   where=str(cfg / "platform.yaml")), cfg / "platform.yaml")
    dev_file = cfg / "devices.yaml"
    dev = overlay.load(dev_file)
    # the controller's own detections (tested by the other drills) ride out a host stall; the drives'
    # consumer timeout, the thing measured here, stays as configured
    dev["can"]["tpdo_missing_limit"] = stall_periods
    dev["can"]["drive_heartbeat_timeout_ms"] = max(int(dev["can"]["drive_heartbeat_timeout_ms"]), HOST_STALL_MS)
    if "timeout_periods" in dev.get("ft_sensor", {}):
        dev["ft_sensor"]["timeout_periods"] = max(int(dev["ft_sensor"]["timeout_periods"]), stall_periods)
    if "estop" in dev:
        dev["estop"]["heartbeat_timeout_ms"] = max(int(dev["estop"]["heartbeat_timeout_ms"]), HOST_STALL_MS)
    filt = dev.get("ft_sensor", {}).get("filter", {})
    if filt.get("cutoff_hz") and float(filt["cutoff_hz"]) >= FT_CUTOFF_FRACTION * rate_hz:
        # the F/T low-pass must stay below Nyquist at a low drill rate (the free-space move ignores force)
        filt["cutoff_hz"] = round(FT_CUTOFF_FRACTION * rate_hz, 3)
    buses = dev["can"]["buses"]
    if interface == "udp_multicast":
        rng = random.Random(seed)
        ports = free_udp_ports(len(buses), rng)
        a, b = rng.randrange(1, 255), rng.randrange(1, 255)
        for i, name in enumerate(buses):
            buses[name] = {"interface": "udp_multicast", "channel": f"239.{a}.{b}.{i + 1}",
                           "options": {"port": ports[i]}}
    elif interface == "socketcan":
        for i, name in enumerate(buses):
            buses[name] = {"interface": "socketcan", "channel": VCAN_CHANNELS[i]}
    elif interface == "localcan":
        tag = random.Random(seed).randrange(1 << 32) if seed is not None else random.SystemRandom().randrange(1 << 32)
        for i, name in enumerate(buses):  # channels of this drill only: concurrent drills do not meet
            buses[name] = {"interface": "localcan", "channel": f"drill-{tag:08x}-{i}"}
    else:
        raise ValueError(f"not a cross-process CAN interface: {interface!r}")
    overlay.dump(dev, dev_file, header="drill copy (rtcontrol/lab/drills/configs.py)")
    return cfg


def experiment_copy(src: Path, dst: Path, duration_s: float, slower: float = 1.0) -> Path:
    """`dst`: the experiment file `src` with its duration replaced and its waypoints' times stretched
    `slower` times (a move still running, and not ending its ramp, whenever the kill comes)."""
    data = overlay.apply(overlay.load(src), {"duration_s": duration_s}, where=str(src))
    for w in (data.get("reference") or {}).get("waypoints") or []:
        if isinstance(w, dict) and isinstance(w.get("t_s"), int | float):
            w["t_s"] = float(w["t_s"]) * slower
    return overlay.dump(data, dst)

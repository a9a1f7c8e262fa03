"""The one Setup builder: an experiment with its platform, controller, devices and timing, loaded and validated once."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drivers.wiring import DeviceConfig
from rtcontrol.control.control_law import ControlLaw
from rtcontrol.control.experiment import Experiment
from rtcontrol.control.impedance import stability_margin
from rtcontrol.control.shaping import RateLimiter
from rtcontrol.control.supervisor import Limits
from rtcontrol.core.config import Section, load_yaml
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.model.platform import Platform
from rtcontrol.runs.sim import faults
from rtcontrol.runtime import rt


@dataclass
class Setup:
    """Everything a run needs, loaded and validated once."""

    experiment: Experiment
    platform_file: Path
    controller_file: Path
    devices_file: Path
    platform: Platform
    law: ControlLaw
    limits: Limits
    shaper: RateLimiter
    devices: DeviceConfig
    timing: rt.RtSettings

    @classmethod
    def load(cls, experiment_file: str | Path, config_dir: Path = CONFIG_DIR) -> Setup:
        """The experiment file with its platform and controller (the experiment's own, else the config
        folder's) and the config folder's devices.yaml, parsed and validated (`build`)."""
        exp = Experiment.from_yaml(experiment_file)
        pf = exp.platform_file or config_dir / "platform.yaml"
        cf = exp.controller_file or config_dir / "controller.yaml"
        df = config_dir / "devices.yaml"
        s = cls.build(exp, Platform.from_yaml(pf), load_yaml(cf), DeviceConfig.from_yaml(df),
                      platform_file=pf, controller_file=cf, devices_file=df)
        faults.load_faults(exp.file)  # validated at load like everything else (the simulator's schema)
        return s

    @classmethod
    def build(cls, exp: Experiment, platform: Platform, ctl: Section, devices: DeviceConfig, *,
              platform_file: str | Path, controller_file: str | Path, devices_file: str | Path) -> Setup:
        """A Setup from parsed data: the law, limits, shaping and timing of the controller section `ctl`
        (its errors name `ctl.file`), checked against the experiment's objects (eq 19).

        `load` reads the files; tuning passes an in-memory experiment and a controller with candidate gains.
        """
        law = ControlLaw.from_section(platform, ctl)
        limits = Limits.from_sections(platform.legs, ctl.section("limits"))
        shaper = RateLimiter.from_section(ctl.section("shaping"), law.dt)
        timing = _timing(ctl.section("timing", {}))
        check_environment(exp, law)
        return cls(exp, Path(platform_file), Path(controller_file), Path(devices_file), platform, law, limits,
                   shaper, devices, timing)


def _timing(t: Section) -> rt.RtSettings:
    """controller.yaml `timing`: the real-time settings of the loop's process."""
    t.reject_unknown({"sched_fifo_priority", "cpu", "lock_memory", "freeze_gc", "dma_latency"})
    cpu = t.raw("cpu", None)
    if cpu is not None and (not isinstance(cpu, int) or isinstance(cpu, bool) or cpu < 0):
        raise t.error("cpu", "must be a CPU number or null", cpu)
    return rt.RtSettings(
        priority=t.integer("sched_fifo_priority", 80, ge=0, le=99),
        cpu=cpu,
        lock_memory=t.boolean("lock_memory", True),
        freeze_gc=t.boolean("freeze_gc", True),
        dma_latency=t.boolean("dma_latency", True),
    )

def check_environment(exp: Experiment, law: ControlLaw) -> None:
    """Eq 19 for each declared object: xi >= 0.5 (sqrt(1 + 2 K_e/K) - 1), else a config error.

    The objects' numbers are validated here too (the simulator reads the rest of `environment`).
    """
    env = Section(exp.environment, exp.file, "environment")
    objects = []
    if "object" in env:
        objects.append(env.section("object"))
    if "objects" in env:
        raw = env.raw("objects")
        if not isinstance(raw, list):
            raise env.error("objects", "must be a list of mappings", raw)
        for i, item in enumerate(raw):
            if not isinstance(item, dict):
                raise env.error(f"objects[{i}]", "must be a mapping", item)
            objects.append(Section(item, exp.file, env.key(f"objects[{i}]")))
    xi, k_filter = law.impedance.damping_ratio, law.impedance.stiffness
    for o in objects:
        o.number("z_mm")
        ke = o.number("stiffness_N_per_m", gt=0)
        margin = stability_margin(xi, ke, k_filter)
        if margin < 0:
            raise o.error("stiffness_N_per_m", f"eq 19 stability needs xi >= {xi - margin:.3f} against the "
                          f"filter's K = {k_filter:g} N/m, the controller has xi = {xi:.3f}", ke)

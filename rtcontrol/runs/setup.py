"""The one Setup builder: an experiment with its platform, controller, devices and timing, loaded and validated once."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drivers.wiring import DeviceConfig
from rtcontrol.control.control_law import ControlLaw
from rtcontrol.control.experiment import Experiment
from rtcontrol.control.shaping import RateLimiter
from rtcontrol.control.supervisor import Limits
from rtcontrol.core.config import Section, load_yaml
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.model.platform import Platform
from rtcontrol.runs import validate
from rtcontrol.runs.sim import checks as sim_checks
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
        sim_checks.check_faults(exp.file)  # validated at load like everything else (the simulator's schema)
        return s

    @classmethod
    def build(cls, exp: Experiment, platform: Platform, ctl: Section, devices: DeviceConfig, *,
              platform_file: str | Path, controller_file: str | Path, devices_file: str | Path) -> Setup:
        """A Setup from parsed data, through rtcontrol.runs.validate (the checks check-config runs too):
        the platform (home pose, the simulator's section), the controller section `ctl` (its errors name
        `ctl.file`), the devices against it, the experiment against both (forces, workspace, eq 19).

        `load` reads the files; tuning passes an in-memory experiment and a controller with candidate gains.
        """
        validate.check_platform(platform, platform_file)
        check_simulation(platform_file)
        c = validate.check_controller(platform, ctl)
        validate.check_devices(devices, c)
        validate.check_experiment(exp, platform, c)
        check_environment(exp, c.law)
        return cls(exp, Path(platform_file), Path(controller_file), Path(devices_file), platform, c.law, c.limits,
                   c.shaper, devices, c.timing)

    def check_experiment(self, exp: Experiment) -> None:
        """Another experiment against this Setup's controller and platform (the daemon's `start`): the same
        refusals as `build` (forces, max_force_N, workspace, stroke, environment)."""
        c = validate.Controller(self.law, self.limits, self.shaper, self.timing, str(self.controller_file))
        validate.check_experiment(exp, self.platform, c)
        check_environment(exp, self.law)


def check_simulation(platform_file: str | Path) -> None:
    """platform.yaml `simulation:` (read by the HIL simulator only), parsed as the simulator parses it."""
    sim_checks.check_simulation(platform_file)


def check_environment(exp: Experiment, law: ControlLaw) -> None:
    """`environment:` as the simulator parses it (objects, a scripted stylus), and eq 19 for each object."""
    sim_checks.check_environment(exp.environment, exp.file)
    validate.check_objects(exp, law)

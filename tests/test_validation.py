"""Config and experiment validation (issue 17 item 13): one validation, the same refusals from
`rtcontrol check-config` and from Setup.load (run, daemon); bounds on every number that can switch a
safety function off; each refusal one line naming the file and the key."""

import os
import shutil
from pathlib import Path

import pytest

from rtcontrol.cli.main import main
from rtcontrol.core.errors import ConfigError
from rtcontrol.runs.setup import Setup

CONFIG = Path(__file__).resolve().parents[1] / "config"
FIG9 = "fig9-sponge-5N.yaml"

# (file, text in the shipped file, its replacement, what the message must name)
CONFIG_CASES = {
    "feedback-timeout-1e9": ("controller.yaml", "feedback_timeout_periods: 3", "feedback_timeout_periods: 1000000000",
                             "limits.feedback_timeout_periods"),
    "feedback-timeout-float-text": ("controller.yaml", "feedback_timeout_periods: 3", "feedback_timeout_periods: 1e9",
                                    "limits.feedback_timeout_periods"),
    "feedback-timeout-over-0.25s": ("controller.yaml", "feedback_timeout_periods: 3", "feedback_timeout_periods: 300",
                                    "limits.feedback_timeout_periods"),
    "overruns-huge": ("controller.yaml", "overruns_in_a_row: 20", "overruns_in_a_row: 100000",
                      "limits.overruns_in_a_row"),
    "max-force-over-sensor-range": ("controller.yaml", "max_force_N: 60.0", "max_force_N: 5000.0",
                                    "limits.max_force_N"),
    "tracking-error-huge": ("controller.yaml", "tracking_error_mm: 3.0", "tracking_error_mm: 500",
                            "limits.tracking_error_mm"),
    "enable-timeout-hour": ("controller.yaml", "enable_timeout_s: 2.0", "enable_timeout_s: 3600",
                            "limits.enable_timeout_s"),
    "stop-speed-huge": ("controller.yaml", "stop_speed_mm_per_s: 1.0", "stop_speed_mm_per_s: 1000",
                        "limits.stop_speed_mm_per_s"),
    "workspace-3000mm": ("controller.yaml", "x_mm: [-40.0, 40.0]", "x_mm: [-3000.0, 3000.0]",
                         "limits.workspace.x_mm"),
    "workspace-unreachable": ("controller.yaml", "z_mm: [-30.0, 30.0]", "z_mm: [-30.0, 60.0]",
                              "limits.workspace.z_mm"),
    "workspace-without-home": ("controller.yaml", "x_mm: [-40.0, 40.0]", "x_mm: [5.0, 40.0]",
                               "limits.workspace.x_mm"),
    "workspace-roll-90": ("controller.yaml", "roll_deg: [-10.0, 10.0]", "roll_deg: [-90.0, 90.0]",
                          "limits.workspace.roll_deg"),
    "controller-duplicate-key": ("controller.yaml", "rate_hz: 1000\n", "rate_hz: 1000\nrate_hz: 100\n", "rate_hz"),
    "leg-speed-absurd": ("platform.yaml", "velocity_max_m_per_s: 0.200", "velocity_max_m_per_s: 50",
                         "legs.velocity_max_m_per_s"),
    "leg-speed-over-actuator": ("platform.yaml", "velocity_max_m_per_s: 0.200", "velocity_max_m_per_s: 1.0",
                                "legs.velocity_max_m_per_s"),
    "home-outside-stroke": ("platform.yaml", "home_height_m: 0.310", "home_height_m: 0.250",
                            "geometry.home_height_m"),
    "simulation-physics-rate": ("platform.yaml", "physics_rate_hz: 5000", "physics_rate_hz: 10",
                                "simulation.physics_rate_hz"),
    "simulation-ft-unknown-key": ("platform.yaml", "noise_std_N: 0.02", "noise_std_N: 0.02\n    noise_sdt_Nm: 1",
                                  "simulation.ft_sensor.noise_sdt_Nm"),
    "ft-range-zero": ("platform.yaml", "range_N: [130.0, 130.0, 400.0]", "range_N: [130.0, 130.0, 0.0]",
                      "ft_sensor.range_N[2]"),
    "quick-stop-99": ("devices.yaml", "quick_stop_option: 2", "quick_stop_option: 99", "can.quick_stop_option"),
    "quick-stop-coast": ("devices.yaml", "quick_stop_option: 2", "quick_stop_option: 0", "can.quick_stop_option"),
    "cutoff-1e6": ("devices.yaml", "cutoff_hz: 100.0", "cutoff_hz: 1000000.0", "ft_sensor.filter.cutoff_hz"),
    "cutoff-over-nyquist": ("devices.yaml", "cutoff_hz: 100.0", "cutoff_hz: 600.0", "ft_sensor.filter.cutoff_hz"),
    "ft-timeout-huge": ("devices.yaml", "timeout_periods: 5", "timeout_periods: 1000000",
                        "ft_sensor.timeout_periods"),
    "ft-timeout-over-0.25s": ("devices.yaml", "timeout_periods: 5", "timeout_periods: 900",
                              "ft_sensor.timeout_periods"),
    "tpdo-missing-over-0.25s": ("devices.yaml", "tpdo_missing_limit: 3", "tpdo_missing_limit: 500",
                                "can.tpdo_missing_limit"),
    "consumer-timeout-huge": ("devices.yaml", "drive_consumer_timeout_ms: 80", "drive_consumer_timeout_ms: 100000",
                              "can.drive_consumer_timeout_ms"),
    "drive-heartbeat-timeout-huge": ("devices.yaml", "drive_heartbeat_timeout_ms: 50",
                                     "drive_heartbeat_timeout_ms: 100000", "can.drive_heartbeat_timeout_ms"),
    "controller-heartbeat-slow": ("devices.yaml", "controller_heartbeat_ms: 10", "controller_heartbeat_ms: 1000",
                                  "can.controller_heartbeat_ms"),
    "estop-timeout-huge": ("devices.yaml", "  heartbeat_timeout_ms: 50", "  heartbeat_timeout_ms: 100000",
                           "estop.heartbeat_timeout_ms"),
    "estop-crc-huge": ("devices.yaml", "crc_broken_after: 3", "crc_broken_after: 1000000",
                       "estop.crc_broken_after"),
    "haptic-pose-timeout-huge": ("devices.yaml", "pose_timeout_ms: 50", "pose_timeout_ms: 100000",
                                 "haptic.pose_timeout_ms"),
    "haptic-workspace-over-controller": ("devices.yaml", "x_mm: [-20.0, 20.0]", "x_mm: [-60.0, 60.0]",
                                         "haptic.workspace.x_mm"),
    "eds-not-an-eds": ("devices.yaml", "eds: leg_drive.eds", "eds: platform.yaml", "can.eds"),
    "haptic-rate-over-legs": ("devices.yaml", "rate_limit_mm_per_s: 20.0", "rate_limit_mm_per_s: 5000.0",
                              "haptic.rate_limit_mm_per_s"),
    "devices-duplicate-key": ("devices.yaml", "  port: 49152", "  port: 49152\n  port: 1", "ft_sensor.port"),
}

BASE = "name: e\nduration_s: 1.0\n"
# experiment text -> what the message must name
EXPERIMENT_CASES = {
    "force-over-hard-limit": (BASE + "reference: {pose: {z_mm: 11}, force_N: 70}\nlimits: {max_force_N: 80}\n",
                              "reference.force_N"),
    "max-force-over-controller": (BASE + "reference: {pose: {z_mm: 11}, force_N: 5}\nlimits: {max_force_N: 100}\n",
                                  "limits.max_force_N"),
    "default-max-force-over-controller": (BASE + "reference: {pose: {z_mm: 11}, force_N: 25}\n",
                                          "limits.max_force_N"),
    "waypoint-force-over-experiment-max": (BASE + "reference:\n  force_N: 5\n  waypoints:\n"
                                           "    - {t_s: 0, z_mm: 11}\n    - {t_s: 0.5, z_mm: 11, force_N: 35}\n"
                                           "limits: {max_force_N: 30}\n", "reference.waypoints[1].force_N"),
    "waypoint-force-over-hard-limit": (BASE + "reference:\n  waypoints:\n    - {t_s: 0, z_mm: 11, force_N: 65}\n"
                                       "limits: {max_force_N: 70}\n", "reference.waypoints[0].force_N"),
    "pose-outside-workspace": (BASE + "reference: {pose: {z_mm: 50}}\n", "reference.pose.z_mm"),
    "waypoint-outside-workspace": (BASE + "reference:\n  waypoints:\n    - {t_s: 0, x_mm: 1}\n"
                                   "    - {t_s: 1, x_mm: 100}\n", "reference.waypoints[1].x_mm"),
    "pose-outside-stroke": (BASE + "reference: {pose: {x_mm: 40, y_mm: 40, z_mm: 30}}\n", "reference.pose"),
    "duplicate-duration": ("name: e\nduration_s: 0.3\nreference: {pose: {z_mm: 1}}\nduration_s: 3600\n",
                           "duration_s"),
    "duplicate-pose-key": (BASE + "reference: {pose: {z_mm: 1, z_mm: 30}}\n", "reference.pose.z_mm"),
    "environment-unknown-key": (BASE + "reference: {pose: {z_mm: 1}}\n"
                                "environment: {object: {z_mm: 9, stiffness_N_per_m: 4700, colour: red}}\n",
                                "environment.object.colour"),
    "environment-bad-stylus": (BASE + "reference: {pose: {z_mm: 1}}\n"
                               "environment: {haptic: {waypoints: [{t_s: -1}]}}\n",
                               "environment.haptic.waypoints[0].t_s"),
    # issue 18: a force no law can reach inside the workspace and the legs' stroke (the declared object's
    # surface + f_r / K_e): 25 mm + 40 N / 4700 N/m = 33.5 mm > the workspace's 30 mm
    "force-beyond-workspace": (BASE + "reference: {pose: {z_mm: 26}, force_N: 40}\nlimits: {max_force_N: 60}\n"
                               "environment: {object: {z_mm: 25, stiffness_N_per_m: 4700}}\n", "reference.force_N"),
    # 20 mm + 9 N / 1000 N/m = 29 mm: inside the workspace, but at x = y = 40 mm a leg leaves the stroke
    "force-beyond-stroke": (BASE + "reference: {pose: {x_mm: 40, y_mm: 40, z_mm: 20}, force_N: 9}\n"
                            "environment: {object: {z_mm: 20, stiffness_N_per_m: 1000}}\n", "reference.force_N"),
    "waypoint-force-beyond-workspace": (BASE + "reference:\n  force_N: 5\n  waypoints:\n    - {t_s: 0, z_mm: 11}\n"
                                        "    - {t_s: 0.5, z_mm: 11, force_N: 25}\nlimits: {max_force_N: 30}\n"
                                        "environment: {object: {z_mm: 9, stiffness_N_per_m: 1000}}\n",
                                        "reference.waypoints[1].force_N"),
    # the simulated plant's deviations (environment.plant, simulator-only) are validated at load too
    "plant-unknown-key": (BASE + "reference: {pose: {z_mm: 1}}\nenvironment: {plant: {mass: 2}}\n",
                          "environment.plant.mass"),
    "plant-scale-absurd": (BASE + "reference: {pose: {z_mm: 1}}\nenvironment: {plant: {mass_scale: 100}}\n",
                           "environment.plant.mass_scale"),
    "plant-noise-negative": (BASE + "reference: {pose: {z_mm: 1}}\nenvironment: {plant: {ft_noise_scale: -1}}\n",
                             "environment.plant.ft_noise_scale"),
    "name-with-control-char": ('name: "a\\u0007b"\nduration_s: 1\nreference: {pose: {z_mm: 1}}\n', "name"),
    "name-dots": ('name: ".."\nduration_s: 1\nreference: {pose: {z_mm: 1}}\n', "name"),
    "duration-huge": ("name: e\nduration_s: 100000000\nreference: {pose: {z_mm: 1}}\n", "duration_s"),
    "int-400-digits": ("name: e\nduration_s: " + "9" * 400 + "\nreference: {pose: {z_mm: 1}}\n", "line 2"),
    "deep-nesting": (BASE + "reference: " + "[" * 20_000 + "]" * 20_000 + "\n", "line 3"),
    "nul-in-platform-path": (BASE + 'reference: {pose: {z_mm: 1}}\nplatform: "../platform.yaml\\0"\n', "platform"),
    "platform-is-a-directory": (BASE + "reference: {pose: {z_mm: 1}}\nplatform: ..\n", "not a regular file"),
}


def _config(tmp_path: Path) -> Path:
    cfg = tmp_path / "config"
    shutil.copytree(CONFIG, cfg)
    return cfg


def _one_line(exc: BaseException, *must: str) -> str:
    msg = str(exc)
    assert isinstance(exc, ConfigError), repr(exc)
    assert "\n" not in msg and len(msg) < 400, msg
    for text in must:
        assert text in msg, msg
    return msg


def _check_config(cfg: Path, experiment: Path, capsys: pytest.CaptureFixture) -> tuple[int, list[str]]:
    code = main(["check-config", "--config", str(cfg), str(experiment)])
    fails = [line for line in capsys.readouterr().out.splitlines() if line.startswith("FAIL")]
    return code, fails


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_bad_config_is_refused_by_check_config_and_setup_alike(tmp_path: Path, case: str,
                                                               capsys: pytest.CaptureFixture) -> None:
    name, old, new, key = CONFIG_CASES[case]
    cfg = _config(tmp_path)
    path = cfg / name
    text = path.read_text()
    assert text.count(old) == 1, old
    path.write_text(text.replace(old, new))
    with pytest.raises(ConfigError) as err:
        Setup.load(cfg / "experiments" / FIG9, cfg)
    _one_line(err.value, name, key)
    code, fails = _check_config(cfg, cfg / "experiments" / FIG9, capsys)
    assert code == 1 and fails, case
    assert any(name in line and key in line for line in fails), fails


@pytest.mark.parametrize("case", sorted(EXPERIMENT_CASES))
def test_bad_experiment_is_refused_by_check_config_and_setup_alike(tmp_path: Path, case: str,
                                                                   capsys: pytest.CaptureFixture) -> None:
    text, key = EXPERIMENT_CASES[case]
    cfg = _config(tmp_path)
    exp = cfg / "experiments" / f"{case}.yaml"
    exp.write_text(text)
    with pytest.raises(ConfigError) as err:
        Setup.load(exp, cfg)
    _one_line(err.value, key)
    code, fails = _check_config(cfg, exp, capsys)
    assert code == 1 and len(fails) == 1 and key in fails[0], fails


def test_fifo_huge_and_binary_experiments(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cfg = _config(tmp_path)
    fifo = cfg / "experiments" / "fifo.yaml"
    os.mkfifo(fifo)
    huge = cfg / "experiments" / "huge.yaml"
    huge.write_text(BASE + "description: " + "x" * 2_000_000 + "\n")
    binary = cfg / "experiments" / "binary.yaml"
    binary.write_bytes(b"name: \xff\xfe\x00\n")
    for path, what in ((fifo, "FIFO"), (huge, "larger than"), (binary, "not UTF-8")):
        with pytest.raises(ConfigError) as err:
            Setup.load(path, cfg)
        _one_line(err.value, str(path), what)
        code, fails = _check_config(cfg, path, capsys)
        assert code == 1 and len(fails) == 1 and what in fails[0]


def test_shipped_config_and_experiments_pass(capsys: pytest.CaptureFixture) -> None:
    assert main(["check-config"]) == 0
    assert "FAIL" not in capsys.readouterr().out
    for exp in sorted((CONFIG / "experiments").glob("*.yaml")):
        Setup.load(exp, CONFIG)


def test_daemon_start_check_refuses_what_load_refuses(tmp_path: Path) -> None:
    """Setup.check_experiment: another experiment against a loaded Setup (the daemon's `start`)."""
    from rtcontrol.control.experiment import Experiment

    setup = Setup.load(CONFIG / "experiments" / FIG9, CONFIG)
    for case in ("force-over-hard-limit", "max-force-over-controller", "pose-outside-workspace",
                 "waypoint-force-over-hard-limit", "environment-unknown-key"):
        text, key = EXPERIMENT_CASES[case]
        path = tmp_path / f"{case}.yaml"
        path.write_text(text)
        with pytest.raises(ConfigError) as err:
            setup.check_experiment(Experiment.from_yaml(path))
        _one_line(err.value, key)


@pytest.mark.parametrize("content", [b"name: \xff\n", ("duration_s: " + "7" * 400 + "\n").encode(),
                                     ("a: " + "[" * 20_000 + "]" * 20_000 + "\n").encode()],
                         ids=["non-utf8", "int-400-digits", "nesting-20000"])
def test_item_10_bad_content_is_a_config_error_where_the_daemon_loads_it(tmp_path: Path, content: bytes) -> None:
    """The daemon's `start` reads the experiment with Experiment.from_yaml and answers a ConfigError as a
    `config` error to the client; these used to escape as UnicodeDecodeError, OverflowError, RecursionError."""
    from rtcontrol.control.experiment import Experiment

    path = tmp_path / "e.yaml"
    path.write_bytes(content)
    with pytest.raises(ConfigError) as err:
        Experiment.from_yaml(path)
    _one_line(err.value, str(path))
    with pytest.raises(ConfigError) as err:
        Experiment.from_yaml(str(path) + "\x00")
    _one_line(err.value, "NUL")


@pytest.mark.parametrize("case", ["duplicate-duration", "force-over-hard-limit", "max-force-over-controller",
                                  "pose-outside-workspace", "waypoint-force-over-hard-limit", "pose-outside-stroke",
                                  "int-400-digits", "deep-nesting", "environment-unknown-key"])
def test_the_daemons_start_loader_refuses_what_setup_load_refuses(tmp_path: Path, case: str) -> None:
    """rtcontrol.service.loader (the daemon's `start`, in its thread) answers the same cases as a `config` error."""
    from rtcontrol.service.loader import LoadError, load_experiment

    setup = Setup.load(CONFIG / "experiments" / FIG9, CONFIG)
    text, key = EXPERIMENT_CASES[case]
    path = tmp_path / f"{case}.yaml"
    path.write_text(text)
    with pytest.raises(LoadError) as err:
        load_experiment(path, 1_000_000, setup, sim=False)
    assert err.value.code == "config" and key in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_contact_height_springs_in_parallel() -> None:
    from rtcontrol.runs.validate import contact_height

    assert contact_height(5.0, [(0.009, 5000.0)]) == pytest.approx(0.010)  # 9 mm + 1 mm
    # 2000 N/m at 4 mm alone gives 4 N at 6 mm; beyond, the 3000 N/m object at 6 mm adds its share
    assert contact_height(3.0, [(0.006, 3000.0), (0.004, 2000.0)]) == pytest.approx(0.0055)
    assert contact_height(14.0, [(0.006, 3000.0), (0.004, 2000.0)]) == pytest.approx(0.008)


def test_a_reachable_force_near_the_workspace_edge_passes(tmp_path: Path) -> None:
    """25 mm + 20 N / 4700 N/m = 29.3 mm: inside the 30 mm workspace, so it loads."""
    cfg = _config(tmp_path)
    exp = cfg / "experiments" / "edge.yaml"
    exp.write_text(BASE + "reference: {pose: {z_mm: 26}, force_N: 20}\nlimits: {max_force_N: 60}\n"
                   "environment: {object: {z_mm: 25, stiffness_N_per_m: 4700}}\n")
    Setup.load(exp, cfg)
    exp.write_text(BASE + "reference: {pose: {z_mm: 26}, force_N: 25}\nlimits: {max_force_N: 60}\n"
                   "environment: {object: {z_mm: 25, stiffness_N_per_m: 4700}}\n")
    with pytest.raises(ConfigError) as err:
        Setup.load(exp, cfg)
    _one_line(err.value, "edge.yaml", "reference.force_N", "25", "environment.object", "30 mm")


def test_a_force_beyond_the_paper_laws_8_mm_loads_under_the_scheduled_law(tmp_path: Path) -> None:
    """6 N on 500 N/m: 12 mm into the object, past the 1 mm overreach plus eq 20's 8 mm integral clamp, inside
    the workspace: check_reachable accepts it, and the shipped (scheduled) law's correction reaches that far."""
    exp = _config(tmp_path) / "experiments" / "deep.yaml"
    exp.write_text(BASE + "reference: {pose: {z_mm: 6}, force_N: 6}\nlimits: {max_force_N: 30}\n"
                   "environment: {object: {z_mm: 5, stiffness_N_per_m: 500}}\n")
    setup = Setup.load(exp, exp.parent.parent)
    law = setup.law.scheduled
    assert law is not None and law.offset_limit >= 0.012 - 0.001  # correction needed: 12 mm - 1 mm overreach
    assert setup.law.force_law.integral_limit == pytest.approx(0.008)  # the paper law's clamp, unused here


def test_plant_deviations_reach_the_simulator_only() -> None:
    """environment.plant scales the simulated plant; the controller's Setup keeps platform.yaml's numbers."""
    from hil_sim.plant_overrides import PlantOverrides
    from rtcontrol.core.config import Section
    from rtcontrol.model.platform import Platform

    nominal = Platform.from_yaml(CONFIG / "platform.yaml")
    dev = PlantOverrides.from_section(Section({"mass_scale": 1.3, "motor_constant_scale": 0.7,
                                               "friction_scale": 1.3, "ft_noise_scale": 3.0}, "e.yaml",
                                              "environment.plant"))
    p = dev.platform(nominal)
    assert p.moving_mass.mass == pytest.approx(1.3 * nominal.moving_mass.mass)
    assert p.moving_mass.inertia[2] == pytest.approx(1.3 * nominal.moving_mass.inertia[2])
    assert p.actuator.leg_moving_mass == pytest.approx(1.3 * nominal.actuator.leg_moving_mass)
    assert p.actuator.motor.Kt == pytest.approx(0.7 * nominal.actuator.motor.Kt)
    assert p.actuator.motor.Kb == pytest.approx(0.7 * nominal.actuator.motor.Kb)
    viscous, viscous_nominal = p.actuator.motor.B, nominal.actuator.motor.B
    assert viscous == pytest.approx(1.3 * viscous_nominal)
    assert 1 - p.actuator.screw_efficiency == pytest.approx(1.3 * (1 - nominal.actuator.screw_efficiency))
    assert p.inverse_list(list(p.home)) == nominal.inverse_list(list(nominal.home))  # geometry unchanged

    from rtcontrol.runs.session import SimSession

    setup = Setup.load(CONFIG / "experiments" / FIG9, CONFIG)
    setup.experiment.environment["plant"] = {"mass_scale": 1.3, "ft_noise_scale": 3.0}
    session = SimSession(setup, None, telemetry=False)
    try:
        sim = session.simulator
        assert sim.plant.mass == pytest.approx(1.3 * nominal.moving_mass.mass)
        assert sim.sampler.noise_std[2] == pytest.approx(3 * 0.02)  # platform.yaml simulation noise_std_N
        assert setup.platform.moving_mass.mass == nominal.moving_mass.mass  # the controller's view
    finally:
        session.close()

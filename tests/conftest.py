"""Suite-wide pytest configuration: the markers, and which part of scripts/test.sh runs each test.

scripts/test.sh runs the suite in three parts (`--part`), so that a 2-core CI host is used fully
without letting load decide a test's outcome:
  parallel  pure and lockstep tests (deterministic whatever the load), spread over workers (pytest-xdist)
  vm        tests/test_vcan_harness.py (a VM in software emulation, lockstep inside; load-tolerant by
            design), in the background while the parallel part runs
  wallclock tests that measure or depend on wall-clock timing (daemon, wall-clock runs and drills,
            qualify, simulator and driver threads answering in real time, Ctrl-C): alone, one at a time,
            after the other two, so their timing is not the other parts' load
Without `--part` (plain `pytest`) every selected test runs, as before.
"""

from __future__ import annotations

from pathlib import Path

import pytest

# Modules whose tests run processes or threads against the wall clock (a daemon at its rate, a simulator
# process serving in real time, socket/pty servers with timeouts, signals): every test in them is wallclock.
WALLCLOCK_MODULES = frozenset({
    "test_daemon.py", "test_daemon_clients.py", "test_daemon_hostile.py", "test_daemon_live.py",
    "test_daemon_sim_info.py", "test_run_on_daemon.py", "test_run_wallclock.py", "test_drill_sigkill.py",
    "test_qualify.py", "test_two_processes.py", "test_simulator_boards.py", "test_socket_server.py",
    "test_estop.py", "test_haptic.py", "test_telemetry.py", "test_loop_bench.py", "test_sdnotify.py",
    "test_netft_cli.py", "test_netft_driver.py", "test_interop_canopen.py", "test_interop_netft.py",
    "test_canlog.py", "test_status_block_seqlock.py",
})  # fmt: skip
# Elsewhere, a test whose name says it runs in wall clock (the wall-clock drills, collect deadlines, ...).
WALLCLOCK_NAMES = ("wall_clock", "wallclock")
PARTS = ("parallel", "vm", "wallclock")
VM_MODULE = "test_vcan_harness.py"  # the one module with vcan_vm tests
# Modules holding the parallel part's longest tests or module fixtures (tens of seconds each): scheduled
# first (the workers take whole files, --dist loadfile), so no worker is left with one of them at the end.
LONG_FIRST = ("test_wheel.py", "test_force_envelope.py", "test_free_space_settle.py", "test_plot.py", "test_tune.py",
              "test_experiments.py", "test_drills.py", "test_loop_safety.py", "test_force_limit.py")  # fmt: skip


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--part", choices=PARTS, default=None,
                     help="run one part of the suite (scripts/test.sh): parallel, vm or wallclock")  # fmt: skip


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    # the VM part needs one module: importing the whole suite for it, beside the parallel part, is slow on a busy host
    if config.getoption("--part") == "vm" and collection_path.suffix == ".py" and collection_path.name != VM_MODULE:
        return True
    return None


def pytest_configure(config: pytest.Config) -> None:
    # tests/test_vcan_harness.py: boots a VM (minutes); deselect with -m "not vcan_vm"
    # tests/test_wheel.py: builds and installs the wheel into a fresh venv (a minute or two); -m "not slow"
    config.addinivalue_line("markers", "slow: takes minutes (builds/installs the package); deselect with -m 'not slow'")
    config.addinivalue_line("markers", "vcan_vm: runs the SocketCAN vcan tests inside a VM (tests/vcan/vm.py)")
    config.addinivalue_line("markers", "wallclock: depends on wall-clock timing; scripts/test.sh runs it serially, "
                                       "alone (tests/conftest.py assigns it by module or test name)")


def part_of(item: pytest.Item) -> str:
    if item.get_closest_marker("vcan_vm"):
        return "vm"
    if item.get_closest_marker("wallclock"):
        return "wallclock"
    return "parallel"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.path.name in WALLCLOCK_MODULES or any(n in item.name for n in WALLCLOCK_NAMES):
            item.add_marker(pytest.mark.wallclock)
    part = config.getoption("--part")
    if part is None:
        return
    keep = [i for i in items if part_of(i) == part]
    if part == "parallel":
        rank = {name: k for k, name in enumerate(LONG_FIRST)}
        keep.sort(key=lambda i: rank.get(i.path.name, len(LONG_FIRST)))  # stable: file order kept otherwise
    drop = [i for i in items if part_of(i) != part]
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep


# --- the shipped config's platform and CAN layout, shared by the CAN and driver test modules ------------------------
SHIPPED_CONFIG = Path(__file__).resolve().parents[1] / "config"


@pytest.fixture(scope="module")
def platform():  # noqa: ANN201 - rtcontrol.model.platform.Platform (imported lazily: conftest stays light)
    from rtcontrol.model.platform import Platform

    return Platform.from_yaml(SHIPPED_CONFIG / "platform.yaml")


@pytest.fixture(scope="module")
def cfg():  # noqa: ANN201 - drivers.canopen402.config.CanConfig
    from drivers.canopen402.config import load_can_config

    return load_can_config(SHIPPED_CONFIG / "devices.yaml")

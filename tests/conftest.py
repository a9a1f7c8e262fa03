"""Suite-wide pytest configuration."""


def pytest_configure(config) -> None:  # noqa: ANN001
    # tests/test_vcan_harness.py: boots a VM (minutes); deselect with -m "not vcan_vm"
    # tests/test_wheel.py: builds and installs the wheel into a fresh venv (a minute or two); -m "not slow"
    config.addinivalue_line("markers", "slow: takes minutes (builds/installs the package); deselect with -m 'not slow'")
    config.addinivalue_line("markers", "vcan_vm: runs the SocketCAN vcan tests inside a VM (tests/vcan/vm.py)")

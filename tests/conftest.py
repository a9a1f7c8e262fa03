"""Suite-wide pytest configuration."""


def pytest_configure(config) -> None:  # noqa: ANN001
    # tests/test_vcan_harness.py: boots a VM (minutes); deselect with -m "not vcan_vm"
    config.addinivalue_line("markers", "vcan_vm: runs the SocketCAN vcan tests inside a VM (tests/vcan/vm.py)")

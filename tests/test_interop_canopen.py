"""The emulated CiA 402 drive seen by a third-party CiA 301 master: canopen's BaseNode402 recipe.

canopen (the pip package) is the master here, not the project's driver: it reads the drive's PDO
configuration over SDO as the EDS leaves it, starts the node and walks the CiA 402 state machine
with its own timeouts. Everything runs in one process on python-can `virtual`.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.canopen402 import codecs as cc
from drivers.canopen402.statemachine import State402
from hil_sim.drive_emulator import DriveEmulator, FirstOrderLegs
from rtcontrol.model.platform import Platform

CONFIG = Path(__file__).resolve().parents[1] / "config"
EDS = CONFIG / "leg_drive.eds"
_channels = itertools.count()


class Bench:
    """Two emulated drives (nodes 1, 2) served by a thread, and a canopen master on the same channel."""

    def __init__(self, platform: Platform) -> None:
        channel = f"interop-canopen-{next(_channels)}"
        self.plant = FirstOrderLegs.from_platform(platform)
        self.emulator = DriveEmulator(
            [can.Bus(interface="virtual", channel=channel)],
            [(0, 0, 1), (1, 0, 2)],
            EDS,
            self.plant,
            metres_per_count=platform.actuator.metres_per_count,
            length_min=platform.legs.length_min,
            period_s=0.001,
        )
        self.emulator.start_thread()
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.05  # so disconnect() stops its notifier thread at once
        self.network.connect(interface="virtual", channel=channel)

    def node(self, node_id: int = 1) -> BaseNode402:
        node = BaseNode402(node_id, str(EDS))
        self.network.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = 1.0
        # canopen's own state timeouts (0.4 / 0.8 s) stretched for a busy CI machine; what is tested is
        # whether the state is ever reported, not how fast.
        node.TIMEOUT_SWITCH_STATE_SINGLE = 2.0
        node.TIMEOUT_SWITCH_STATE_FINAL = 4.0
        return node

    def drive(self, node_id: int = 1):  # noqa: ANN201
        return next(d for d in self.emulator.drives if d.node_id == node_id)

    def close(self) -> None:
        self.network.disconnect()
        self.emulator.close()


@pytest.fixture
def bench(platform):
    b = Bench(platform)
    yield b
    b.close()


def reset(node: BaseNode402) -> None:
    """NMT reset communication and its boot-up (asked again if the boot-up came before we listened)."""
    for attempt in range(3):
        node.nmt.state = "RESET COMMUNICATION"
        try:
            node.nmt.wait_for_bootup(2)
            return
        except canopen.nmt.NmtError:
            if attempt == 2:
                raise


def boot(node: BaseNode402) -> None:
    """The CiA 301 start of a node whose configuration we do not touch: reset, boot-up, PDOs over SDO."""
    reset(node)
    node.setup_402_state_machine()  # reads the TPDO/RPDO configuration the drive has (EDS defaults)


def wait_until(cond, timeout_s: float = 3.0) -> bool:  # noqa: ANN001
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def test_base_node_402_recipe_with_the_eds_defaults_reaches_operation_enabled(bench):
    node = bench.node()
    boot(node)
    assert node.tpdo[1].enabled and node.tpdo[1].trans_type == 255  # the EDS's event-driven statusword
    assert [v.index for v in node.tpdo[1]] == [0x6041] and [v.index for v in node.rpdo[1]] == [0x6040]
    node.sdo[0x6060].raw = cc.MODE_VOLTAGE
    node.nmt.state = "OPERATIONAL"
    assert wait_until(lambda: bench.drive().nmt_state == cc.NMT_STATE_OPERATIONAL)
    assert bench.drive().counters.emcy_sent == []  # no parameter error any more
    node.state = "SWITCH ON DISABLED"
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"
    assert bench.drive().state is State402.OPERATION_ENABLED
    assert node.sdo[0x6061].raw == cc.MODE_VOLTAGE
    # 0x605A = 2 at standstill: Quick stop active is reported before the drive goes on to Switch on disabled
    assert node.sdo[0x605A].raw == 2
    node.state = "QUICK STOP ACTIVE"
    assert wait_until(lambda: node.state == "SWITCH ON DISABLED")
    assert bench.drive().state is State402.SWITCH_ON_DISABLED


def test_pdos_disabled_sdo_only_operation(bench):
    node = bench.node()
    reset(node)
    node.tpdo.read()
    node.rpdo.read()
    node.tpdo[1].enabled = False
    node.rpdo[1].enabled = False
    node.tpdo.save()
    node.rpdo.save()
    node.setup_402_state_machine()  # no PDO carries the statusword: canopen falls back to SDO
    node.nmt.state = "OPERATIONAL"
    assert wait_until(lambda: bench.drive().nmt_state == cc.NMT_STATE_OPERATIONAL)
    node.state = "OPERATION ENABLED"
    assert bench.drive().state is State402.OPERATION_ENABLED
    assert bench.drive().counters.tpdos_sent == 0


def test_quick_stop_active_is_seen_in_a_sync_tpdo(bench):
    node = bench.node()
    reset(node)
    node.tpdo.read()
    node.tpdo[1].trans_type = 1  # statusword every SYNC
    node.tpdo.save()
    node.setup_402_state_machine()
    node.sdo[0x605A].raw = 2
    bench.network.sync.start(0.05)  # Quick stop active shows for one period
    try:
        node.nmt.state = "OPERATIONAL"
        node.state = "OPERATION ENABLED"
        node.state = "QUICK STOP ACTIVE"  # timed out when the drive left it within the same SYNC
        assert wait_until(lambda: node.state == "SWITCH ON DISABLED")
    finally:
        bench.network.sync.stop()


def test_emcy_sets_error_register_and_error_code_and_is_reset(bench):
    node = bench.node()
    boot(node)
    node.nmt.state = "OPERATIONAL"
    node.state = "OPERATION ENABLED"
    bench.emulator.inject_fault(0, cc.EMCY_OVERCURRENT)
    assert wait_until(lambda: node.emcy.active)
    e = node.emcy.active[-1]
    assert e.code == cc.EMCY_OVERCURRENT and e.register == 0x03  # generic + current
    assert node.sdo[0x1001].raw == 0x03 and node.sdo[0x603F].raw == cc.EMCY_OVERCURRENT
    node.state = "SWITCH ON DISABLED"  # fault reset (controlword 0x80)
    assert wait_until(lambda: not node.emcy.active)  # the error-reset EMCY 0x0000 cleared it
    assert node.emcy.log[-1].code == 0 and node.emcy.log[-1].register == 0
    assert node.sdo[0x1001].raw == 0 and node.sdo[0x603F].raw == 0


def test_unsupported_pdo_configuration_is_a_parameter_error_until_fixed(bench):
    node = bench.node()
    reset(node)
    node.sdo[0x1800][2].raw = 252  # RTR-only: this drive has no RTR service
    node.nmt.state = "OPERATIONAL"
    assert wait_until(lambda: node.emcy.active)
    e = node.emcy.active[-1]
    assert e.code == 0x6320 and e.register == 0x01
    assert node.sdo[0x1001].raw == 0x01 and node.sdo[0x603F].raw == 0x6320
    assert bench.drive().nmt_state == cc.NMT_STATE_PRE_OPERATIONAL
    node.sdo[0x1800][2].raw = 255
    node.nmt.state = "OPERATIONAL"
    assert wait_until(lambda: not node.emcy.active)
    assert bench.drive().nmt_state == cc.NMT_STATE_OPERATIONAL
    assert node.sdo[0x1001].raw == 0


def test_mapping_is_checked_when_written(bench):
    node = bench.node()
    node.nmt.state = "PRE-OPERATIONAL"
    with pytest.raises(SdoAbortedError) as err:
        node.sdo[0x1A00][2].raw = 0x10000020  # device type: not mappable
    assert err.value.code == 0x06040041
    node.sdo[0x1A00][0].raw = 0
    for k, entry in enumerate((0x60640020, 0x60690020, 0x606C0020), 1):
        node.sdo[0x1A00][k].raw = entry
    with pytest.raises(SdoAbortedError) as err:
        node.sdo[0x1A00][0].raw = 3  # 12 bytes
    assert err.value.code == 0x06040042


def test_sdo_is_not_answered_in_nmt_stopped(bench):
    node = bench.node()
    assert node.sdo[0x1000].raw == 0x00020192
    node.sdo.RESPONSE_TIMEOUT = 0.3
    node.sdo.MAX_RETRIES = 1  # one request, no retry
    node.nmt.state = "STOPPED"
    assert wait_until(lambda: bench.drive().nmt_state == cc.NMT_STATE_STOPPED)
    with pytest.raises(SdoCommunicationError):
        node.sdo[0x1000].raw  # noqa: B018
    node.nmt.state = "PRE-OPERATIONAL"
    assert wait_until(lambda: bench.drive().nmt_state == cc.NMT_STATE_PRE_OPERATIONAL)
    assert node.sdo[0x1000].raw == 0x00020192


def test_amplifier_power_for_fewer_than_six_drives(bench):
    bench.emulator.set_amplifier_power(False)
    assert not any(d.powered for d in bench.emulator.drives)
    bench.emulator.set_amplifier_power(True, [1])
    assert [d.powered for d in bench.emulator.drives] == [False, True]

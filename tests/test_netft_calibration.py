"""netftapi2.xml parsing and the HTTP fetch (against the emulator's HTTP server)."""

from __future__ import annotations

import socket

import pytest

from drivers.netft.calibration import CalibrationError, fetch_calibration, parse_netftapi2
from hil_sim.netft_emulator import NetFTEmulator
from rtcontrol.core.errors import DeviceTimeout, DriverError


def doc(**fields: str) -> str:
    body = "".join(f"<{k}>{v}</{k}>" for k, v in fields.items())
    return f"<netft><prodname>x</prodname>{body}</netft>"


def test_parse_si_units():
    cal = parse_netftapi2(doc(cfgcpf="1000000", cfgcpt="1000", scfgfu="N", scfgtu="N-m", comrdtrate="7000"))
    assert cal.counts_per_force == 1e6 and cal.counts_per_torque == 1e3
    assert cal.force_scale == pytest.approx(1e-6) and cal.torque_scale == pytest.approx(1e-3)
    assert cal.rdt_rate_hz == 7000


def test_parse_converts_non_si_units():
    cal = parse_netftapi2(doc(cfgcpf="500", cfgcpt="2000", scfgfu="lbf", scfgtu="N-mm"))
    assert cal.force_scale == pytest.approx(4.4482216152605 / 500)
    assert cal.torque_scale == pytest.approx(0.001 / 2000)


@pytest.mark.parametrize(
    "text,needle",
    [
        (doc(cfgcpt="1000"), "cfgcpf"),
        (doc(cfgcpf="abc", cfgcpt="1"), "cfgcpf"),
        (doc(cfgcpf="1", cfgcpt="0"), "cfgcpt"),
        (doc(cfgcpf="1", cfgcpt="-5"), "cfgcpt"),
        (doc(cfgcpf="nan", cfgcpt="1"), "cfgcpf"),
        (doc(cfgcpf="1e15", cfgcpt="1"), "cfgcpf"),  # every force scaled to nothing: the limit would never trip
        (doc(cfgcpf="1", cfgcpt="0.001"), "cfgcpt"),
        (doc(cfgcpf="1", cfgcpt="1", scfgfu="furlong"), "furlong"),
        (doc(cfgcpf="1", cfgcpt="1", scfgtu="bogus"), "bogus"),
        ("<netft><cfgcpf>1</cfg", "well-formed"),
    ],
)
def test_parse_errors_name_the_element(text, needle):
    with pytest.raises(CalibrationError, match=needle):
        parse_netftapi2(text, "sensor.xml")


def test_fetch_from_emulator_http():
    with NetFTEmulator(counts_per_force=123456, counts_per_torque=7890, rate_hz=500) as emu:
        cal = fetch_calibration(emu.http_url, 5.0)
        assert (cal.counts_per_force, cal.counts_per_torque) == (123456, 7890)
        assert cal.rdt_rate_hz == 500
        assert fetch_calibration(emu.http_url + "?index=0", 5.0).counts_per_force == 123456
        with pytest.raises(CalibrationError, match="404"):
            fetch_calibration(emu.http_url.replace("netftapi2", "nothing"), 5.0)


def test_fetch_without_server_is_a_driver_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(DriverError):
        fetch_calibration(f"http://127.0.0.1:{port}/netftapi2.xml", 2.0)


def test_fetch_from_a_silent_server_times_out():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)  # the kernel completes the connection; nobody ever answers
    try:
        with pytest.raises(DeviceTimeout):
            fetch_calibration(f"http://127.0.0.1:{srv.getsockname()[1]}/netftapi2.xml", 0.3)
    finally:
        srv.close()

"""The Net F/T emulator read by clients that are not ours.

* ATI's Net F/T demo reads its configuration by splitting the page text on element names:
  netftapi2.xml?index=0 -> <setcfgsel> -> netftapi2.xml?index=N -> <cfgcalsel> -> netftcalapi.xml?index=M
  -> <calsn>; then <cfgnam>, <cfgcpf>, <cfgcpt>, <comrdtrate> (an integer), <scfgfu>, <scfgtu> and
  <cfgmr> (';'-separated ratings). `ati_demo_configuration` below does the same, written from that field
  list and not from the emulator's code.
* Scripts that read the box's page with an HTML/XML parser check `int(runstat, 16)`, `comrdte ==
  "Enabled"` and split `setbias` / `cfgtfx` / `cfgmr` on ';'.
* pynetft (netft-cpp inside) discovers the calibration over HTTP (prodname, cfgcpf, cfgcpt, scfgfu, scfgtu,
  each exactly once) and streams RDT.
"""

from __future__ import annotations

import select
import socket
import time
import urllib.request
import xml.etree.ElementTree as ET

import pytest

from drivers.netft import rdt
from drivers.netft.calibration import fetch_calibration
from hil_sim.netft_emulator import NetFTEmulator

WRENCH = (1.5, -2.0, 12.25, 0.125, -0.25, 0.5)


@pytest.fixture
def emu():
    e = NetFTEmulator(lambda: WRENCH, counts_per_force=1_000_000, counts_per_torque=1_000_000, rate_hz=500)
    yield e
    e.close()


def _base(e: NetFTEmulator) -> str:
    host, port = e.http_address
    return f"http://{host}:{port}/"


def _get(url: str) -> str:
    with urllib.request.urlopen(url, timeout=5) as resp:  # noqa: S310 - loopback test server
        assert resp.status == 200
        return resp.read().decode()


def _between(text: str, tag: str) -> str:
    """What the demo does: text.split("<tag>")[1].split("</tag>")[0] (an IndexError if absent)."""
    return text.split(f"<{tag}>")[1].split(f"</{tag}>")[0]


def ati_demo_configuration(base: str) -> dict[str, object]:
    doc = _get(base + "netftapi2.xml?index=0")
    active = int(_between(doc, "setcfgsel"))
    doc = _get(base + f"netftapi2.xml?index={active}")
    cal_index = int(_between(doc, "cfgcalsel"))
    cal = _get(base + f"netftcalapi.xml?index={cal_index}")
    ratings = [float(v) for v in _between(doc, "cfgmr").split(";")]
    return {
        "calsn": _between(cal, "calsn"),
        "cfgnam": _between(doc, "cfgnam"),
        "cpf": float(_between(doc, "cfgcpf")),
        "cpt": float(_between(doc, "cfgcpt")),
        "rate": int(_between(doc, "comrdtrate")),  # Integer.parseInt: no decimal point, no exponent
        "force_unit": _between(doc, "scfgfu"),
        "torque_unit": _between(doc, "scfgtu"),
        "ratings": [32768.0 if r == 0 else r for r in ratings],
    }


def test_ati_demo_reads_the_configuration_and_the_calibration_serial(emu):
    conf = ati_demo_configuration(_base(emu))
    assert conf == {
        "calsn": emu.calibration_serial,
        "cfgnam": "emulated",
        "cpf": 1e6,
        "cpt": 1e6,
        "rate": 500,
        "force_unit": "N",
        "torque_unit": "Nm",
        "ratings": [130.0, 130.0, 400.0, 10.0, 10.0, 10.0],
    }


def test_pages_are_written_as_a_box_writes_them(emu):
    root = ET.fromstring(_get(_base(emu) + "netftapi2.xml"))
    assert root.tag == "netft"
    names = [el.tag for el in root]
    assert len(names) == len(set(names))  # every element once
    f = {el.tag: el.text for el in root}
    assert f["runstat"] == "0x00000000" and int(f["runstat"], 16) == 0
    assert f["comrdte"] == "Enabled"
    assert f["cfgcpf"] == "1000000" and f["cfgcpt"] == "1000000"  # integers, as the box writes them
    for key in ("setbias", "cfgtfx", "cfgmr"):
        assert len([float(v) for v in f[key].split(";")]) == 6, key
    assert f["setuserfilter"] == "0" and f["cfgcalsn"] == emu.calibration_serial
    assert (f["cfgfu"], f["cfgtu"]) == ("2", "3")  # the manual's unit codes: N, N-m
    cal = ET.fromstring(_get(_base(emu) + "netftcalapi.xml?index=0"))
    assert cal.tag == "netftCalibration"
    c = {el.tag: el.text for el in cal}
    assert c["calsn"] == emu.calibration_serial and float(c["calcpf"]) == 1e6 and float(c["calcpt"]) == 1e6
    assert (c["scalfu"], c["scaltu"]) == ("N", "Nm")


def test_status_and_bias_show_on_the_page(emu):
    emu.set_status(0x80020000)
    emu.publish()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(rdt.pack_request(rdt.CMD_BIAS, 1), emu.address)  # hardware bias, as ATI's demo sends it
    select.select([emu.sock], [], [], 2.0)
    emu.publish()
    f = {el.tag: el.text for el in ET.fromstring(_get(_base(emu) + "netftapi2.xml"))}
    assert f["runstat"] == "0x80020000"
    assert [int(v) for v in f["setbias"].split(";")] == [round(v * 1e6) for v in WRENCH]


def test_our_driver_still_reads_its_calibration(emu):
    cal = fetch_calibration(emu.http_url, 5.0)
    assert (cal.counts_per_force, cal.counts_per_torque, cal.force_unit, cal.torque_unit) == (1e6, 1e6, "N", "Nm")
    assert cal.rdt_rate_hz == 500


def test_pynetft_discovers_the_calibration_and_streams(emu):
    pynetft = pytest.importorskip("pynetft")  # the test extra installs it
    host, port = emu.address
    emu.start()
    client = pynetft.Client(pynetft.Config(sensor_host=host, rdt_port=port, http_port=emu.http_address[1]))
    client.start()
    try:
        assert client.wait_for_first_sample(5.0)
        deadline = time.monotonic() + 5.0
        sample = client.latest_sample()
        while sample is None and time.monotonic() < deadline:
            time.sleep(0.01)
            sample = client.latest_sample()
        health = client.health()
    finally:
        client.stop()
    conf = health.sensor_configuration
    assert conf.product_name == "rtcontrol Net F/T emulator"
    assert conf.calibration.counts_per_force_unit == 1e6 and conf.calibration.counts_per_torque_unit == 1e6
    assert conf.calibration.force_unit.value == "N" and conf.calibration.torque_unit.value == "N-m"
    assert sample is not None and sample.status == 0
    assert sample.wrench == pytest.approx(WRENCH, abs=1e-6)

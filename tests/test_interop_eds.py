"""config/leg_drive.eds as third-party tools read it: canopen's import_od and, when installed, eds-validate."""

from __future__ import annotations

import configparser
from pathlib import Path

import canopen
import pytest

from drivers.canopen402 import codecs as cc

EDS = Path(__file__).resolve().parents[1] / "config" / "leg_drive.eds"


def _sections() -> configparser.ConfigParser:
    p = configparser.ConfigParser(strict=True, interpolation=None)
    p.optionxform = str  # keys as written
    p.read(EDS)
    return p


def test_object_lists_name_each_object_once_and_count_them():
    p = _sections()
    listed: list[int] = []
    for name in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
        sec = p[name]
        entries = [int(v, 16) for k, v in sec.items() if k != "SupportedObjects"]
        assert int(sec["SupportedObjects"]) == len(entries), name
        assert sorted(int(k) for k in sec if k != "SupportedObjects") == list(range(1, len(entries) + 1))
        listed += entries
    assert len(listed) == len(set(listed))  # no object twice
    described = {int(s, 16) for s in p.sections() if len(s) == 4}
    assert set(listed) == described  # every listed object has its section and the other way round


def test_file_info_has_the_modification_fields():
    info = _sections()["FileInfo"]
    for key in ("CreationDate", "CreationTime", "ModificationDate", "ModificationTime", "ModifiedBy"):
        assert info.get(key), key


def test_supported_drive_modes_has_the_manufacturer_bit_of_voltage_mode():
    od = canopen.import_od(str(EDS), 1)
    modes = od[0x6502].default
    assert cc.MODE_VOLTAGE == -1
    assert modes == 1 << 16  # CiA 402: bits 16-31 manufacturer-specific; bit 16 = mode -1, no profile mode
    assert od[0x1000].default == 0x00020192


def test_canopen_imports_the_defaults_a_master_reads():
    od = canopen.import_od(str(EDS), 5)
    assert od[0x1400][1].default == 0x205 and od[0x1800][1].default == 0x185
    assert od[0x1600][0].default == 1 and od[0x1600][1].default == 0x60400010
    assert od[0x1A00][0].default == 1 and od[0x1A00][1].default == 0x60410010


def test_eds_validate_finds_nothing(capsys):
    validate = pytest.importorskip("eds_utils.eds_validate")  # the test extra installs it
    try:
        validate.eds_validate([str(EDS)])  # prints every finding and exits 1; returns when clean
    except SystemExit:
        pytest.fail(f"eds-validate: {capsys.readouterr().err}")

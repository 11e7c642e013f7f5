"""docs/protocol.md says what device/firmware/wire.py defines: version, flags, ERR codes, faults, modes, tags."""

from __future__ import annotations

import re
from pathlib import Path

from device.firmware import nmea, wire
from device.firmware.controller import FIRMWARE_VERSION
from device.protocol import HostParser

DOC = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()


def _table(header: str) -> list[list[str]]:
    """Rows of the markdown table whose header line is `header`."""
    lines = DOC.splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip() == header)
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([c.strip().strip("`") for c in line.strip("|").split("|")])
    return rows


def test_version_in_the_title_and_hello_example():
    assert DOC.splitlines()[0] == f"# Needle-guide serial protocol (version {wire.PROTOCOL_VERSION})"
    assert f"HEL,{FIRMWARE_VERSION},{wire.PROTOCOL_VERSION},{wire.GEAR_EL_CARRIER}*" in DOC


def test_flag_table_is_wire_flags():
    rows = _table("| bit | value | meaning |")
    assert [(int(r[0]), int(r[1], 16)) for r in rows] == [
        (k, bit) for k, (bit, _) in enumerate(wire.FLAG_NAMES)
    ]


def test_err_table_is_wire_codes():
    rows = _table("| code | meaning |")
    assert [int(r[0]) for r in rows] == [code for code, _ in wire.ERR_NAMES]


def test_fault_table_is_wire_faults():
    rows = _table("| fault | tripped when |")
    assert [r[0] for r in rows] == list(wire.FAULTS)


def test_host_sentence_table_has_every_host_tag_and_modes_in_order():
    rows = _table("| sentence | fields | meaning | reply |")
    assert [r[0].split(",")[0] for r in rows] == list(wire.HOST_TAGS)
    assert "(one order everywhere: `idle`, `positioning`, `insertion`)" in DOC
    assert wire.MODES == ("idle", "positioning", "insertion")


def test_sta_fields_as_documented_and_examples_decode():
    row = _table("| sentence | fields |")[0][0]
    assert row == "STA," + ",".join(f"<{f}>" for f in wire.STA_FIELDS)
    examples = re.findall(r"\$STA[^$*\n`]*\*[0-9A-F]{2}", DOC)
    msgs = HostParser().feed(b"".join(e.encode() + b"\r\n" for e in examples), 0.0)
    assert len(msgs) == len(examples) >= 5
    assert all(m.protocol == 2 for m in msgs)
    assert any(m.faulted and m.fault == "encoder-stuck" for m in msgs) and any(m.cone for m in msgs)


def test_longest_err_text_fits_a_sentence():
    text = nmea.safe_text("x" * 200)
    assert len(nmea.encode("ERR", [65535, 6, text])) < nmea.MAX_SENTENCE

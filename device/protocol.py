"""Host side of the needle-guide serial protocol: sentence encoding, byte framing and typed device messages.

Sentences are NMEA-style ASCII: ``$TAG,f1,f2*HH\\r\\n`` with HH the XOR of the bytes between ``$`` and ``*`` in
uppercase hex (docs/protocol.md). Host -> device: SET, DST, HBT, MOD, HLD, CEN, RST. Device -> host: STA, ACK, ERR,
HEL. Protocol version 2; a version-1 device's STA (six fields) and HEL (two) still decode, with `protocol` = 1.
Every constant (flags, modes, ERR codes, fault names) comes from `device.firmware.wire`.

Framing is apart from transport (like ``serial.threaded.Packetizer``): `HostParser.feed` takes whatever bytes the
port returned, keeps the partial line, and returns the messages completed so far. Every malformed input is counted
(garbage, overlong, checksum, parse error, unknown tag), never raised. No threads, no I/O. The framing and the
sentence encoder are the firmware's `device.firmware.nmea` (one implementation for both ends).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from device.firmware import nmea, wire

__all__ = ["Mode", "DeviceStatus", "Ack", "DeviceError", "Hello",
           "HostParser", "ParserCounters", "decode_fields"]  # fmt: skip

Mode = Literal["idle", "positioning", "insertion"]  # wire.MODES, in that order

checksum = nmea.checksum
encode = nmea.encode


def _seq(seq: int) -> int:
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < wire.SEQ_MODULO:
        raise ValueError(f"seq: expected a non-negative int below {wire.SEQ_MODULO}, got {seq!r}")
    return seq


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return value


def encode_set(seq: int, az_deg: float, el_deg: float) -> bytes:
    """``$SET,<seq>,<az>,<el>`` target angles in degrees, 2 decimals."""
    az = nmea.format_float(_finite("az_deg", az_deg), 2)
    el = nmea.format_float(_finite("el_deg", el_deg), 2)
    return encode("SET", (_seq(seq), az, el))


def encode_distance(seq: int, distance_mm: float | None) -> bytes:
    """``$DST,<seq>,<mm>`` distance to the target for the device display, 1 decimal; None or NaN -> ``-``
    (unknown: the display shows dashes)."""
    if distance_mm is None or (isinstance(distance_mm, float) and math.isnan(distance_mm)):
        return encode("DST", (_seq(seq), "-"))
    return encode("DST", (_seq(seq), nmea.format_float(_finite("distance_mm", distance_mm), 1)))


def encode_heartbeat(seq: int) -> bytes:
    """``$HBT,<seq>``."""
    return encode("HBT", (_seq(seq),))


def encode_mode(seq: int, mode: str) -> bytes:
    """``$MOD,<seq>,<positioning|insertion|idle>``."""
    if mode not in wire.MODES:
        raise ValueError(f"mode: expected one of {wire.MODES}, got {mode!r}")
    return encode("MOD", (_seq(seq), mode))


def encode_hold(seq: int) -> bytes:
    """``$HLD,<seq>``: hold position now."""
    return encode("HLD", (_seq(seq),))


def encode_release_cone(seq: int) -> bytes:
    """``$CEN,<seq>``: the needle is out of tissue, release the insertion cone (refused in insertion mode)."""
    return encode("CEN", (_seq(seq),))


def encode_reset(seq: int) -> bytes:
    """``$RST,<seq>``: clear a fault (it trips again if its cause is still there)."""
    return encode("RST", (_seq(seq),))


@dataclass(frozen=True)
class DeviceStatus:
    """One STA sentence as received.

    Attributes:
        t_rx: time.monotonic() seconds when the sentence's last byte was read.
        seq: the device's sequence field.
        button: True while the steering button is held.
        battery_pct: battery level, percent.
        az_deg, el_deg: the angles the device reports (degrees).
        flags: STA flag bits (wire.FLAG_*).
        mode: the mode the device is in ("idle", "positioning", "insertion"); None from a version-1 device.
        fault: the device's fault name (wire.FAULTS), "" when none.
        cone: (az, el) centre of the armed insertion cone, degrees, or None.
        protocol: 2, or 1 for a version-1 device (six fields; it has no mode, fault or cone).
    """

    t_rx: float
    seq: int
    button: bool
    battery_pct: float
    az_deg: float
    el_deg: float
    flags: int
    mode: str | None = None
    fault: str = ""
    cone: tuple[float, float] | None = None
    protocol: int = 2

    @property
    def faulted(self) -> bool:
        return bool(self.flags & wire.FLAG_FAULT) or bool(self.fault)

    @property
    def cone_armed(self) -> bool:
        return bool(self.flags & wire.FLAG_CONE)

    @property
    def homed(self) -> bool:
        return not self.flags & wire.FLAG_NOT_HOMED

    @property
    def flag_names(self) -> tuple[str, ...]:
        return wire.flag_names(self.flags)

    @property
    def clamped(self) -> bool:
        return bool(self.flags & wire.FLAG_CLAMPED)

    @property
    def heartbeat_hold(self) -> bool:
        return bool(self.flags & wire.FLAG_HEARTBEAT_HOLD)

    @property
    def moving(self) -> bool:
        return bool(self.flags & wire.FLAG_MOVING)

    @property
    def low_battery(self) -> bool:
        return bool(self.flags & wire.FLAG_LOW_BATTERY)


@dataclass(frozen=True)
class Ack:
    """``$ACK,<seq>``: the device accepted host sentence `seq`."""

    t_rx: float
    seq: int


@dataclass(frozen=True)
class DeviceError:
    """``$ERR,<seq>,<code>,<text>``: the device rejected host sentence `seq` (or reports a fault, seq may be -1)."""

    t_rx: float
    seq: int
    code: str
    text: str


@dataclass(frozen=True)
class Hello:
    """``$HEL,<firmware version>,<protocol version>[,<gear>]``: sent at device start and after > 1 s of host
    silence. `gear` (wire.GEARS: which needle angle the differential's carrier turns) is None from a version-1
    device."""

    t_rx: float
    firmware: str
    protocol: str
    gear: str | None = None


Message = DeviceStatus | Ack | DeviceError | Hello


@dataclass(frozen=True)
class ParserCounters:
    """What the host parser threw away, by cause (all since construction)."""

    sentences: int  # messages decoded
    garbage: int  # bytes outside any sentence (CR/LF excluded) + sentences cut off by a new `$`
    overlong: int  # sentences of >= nmea.MAX_SENTENCE bytes
    checksum_errors: int  # wrong checksum
    parse_errors: int  # no/bad `*HH`, bad bytes, empty tag, or a known tag with wrong fields
    unknown: int  # valid sentence with a tag the host does not take (incl. host->device tags echoed back)


def _parse_int(text: str) -> int:
    return int(text, 10)


def _parse_finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"expected a finite number, got {text!r}")
    return value


def decode_fields(tag: str, fields: list[str], t_rx: float) -> Message:
    """Typed message from a checked sentence's tag and fields.

    Raises:
        KeyError: tag not a device->host tag.
        ValueError: wrong number or format of fields.
    """
    if tag == "STA":
        if len(fields) not in (len(wire.STA_FIELDS_V1), len(wire.STA_FIELDS)):
            raise ValueError(
                f"STA: expected {len(wire.STA_FIELDS)} (or version 1: 6) fields, got {len(fields)}"
            )
        button = _parse_int(fields[1])
        if button not in (0, 1):
            raise ValueError(f"STA button: expected 0 or 1, got {fields[1]!r}")
        common = dict(
            t_rx=t_rx,
            seq=_parse_int(fields[0]),
            button=bool(button),
            battery_pct=_parse_finite(fields[2]),
            az_deg=_parse_finite(fields[3]),
            el_deg=_parse_finite(fields[4]),
            flags=int(fields[5], 16),
        )
        if len(fields) == len(wire.STA_FIELDS_V1):
            return DeviceStatus(**common, protocol=1)
        mode, fault, caz, cel = fields[6:10]
        if mode not in wire.MODES:
            raise ValueError(f"STA mode: expected one of {wire.MODES}, got {mode!r}")
        if not fault:
            raise ValueError("STA fault: expected a name or '-', got ''")
        cone = None if caz == wire.NONE_FIELD else (_parse_finite(caz), _parse_finite(cel))
        return DeviceStatus(
            **common, mode=mode, fault="" if fault == wire.NONE_FIELD else fault, cone=cone, protocol=2
        )
    if tag == "ACK":
        if len(fields) != 1:
            raise ValueError(f"ACK: expected 1 field, got {len(fields)}")
        return Ack(t_rx=t_rx, seq=_parse_int(fields[0]))
    if tag == "ERR":
        if len(fields) < 2:
            raise ValueError(f"ERR: expected >= 2 fields, got {len(fields)}")
        return DeviceError(t_rx=t_rx, seq=_parse_int(fields[0]), code=fields[1], text=",".join(fields[2:]))
    if tag == "HEL":
        if len(fields) not in (2, 3):
            raise ValueError(f"HEL: expected 3 (or version 1: 2) fields, got {len(fields)}")
        gear = fields[2] if len(fields) == 3 else None
        return Hello(t_rx=t_rx, firmware=fields[0], protocol=fields[1], gear=gear)
    raise KeyError(tag)


class HostParser:
    """Byte stream -> device messages. Survives any input; counts what it drops.

    Framing (`$`...`\\n`, checksum, overlong, resync on a new `$`) is the firmware's own `nmea.Parser`, so both
    ends frame identically; this class adds the typed decoding of the device->host sentences.
    """

    def __init__(self) -> None:
        self._framer = nmea.Parser(tags=wire.DEVICE_TAGS)
        self._decoded = 0
        self._field_errors = 0

    def counters(self) -> ParserCounters:
        f = self._framer
        return ParserCounters(
            sentences=self._decoded,
            garbage=f.garbage + f.partial,
            overlong=f.overlong,
            checksum_errors=f.bad_checksum,
            parse_errors=f.malformed + self._field_errors,
            unknown=f.unknown,
        )

    def reset(self) -> None:
        """Drop a half-received sentence (after the port reopened); counters are kept."""
        self._framer.reset()

    def feed(self, data: bytes, t_rx: float) -> list[Message]:
        """Consume `data` (any split); return the messages completed in it, stamped with `t_rx` (monotonic s)."""
        out: list[Message] = []
        for tag, fields in self._framer.feed(data):
            try:
                out.append(decode_fields(tag, fields, t_rx))
            except (KeyError, ValueError):
                self._field_errors += 1
                continue
            self._decoded += 1
        return out

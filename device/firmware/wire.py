"""The protocol's vocabulary, in one place for both ends: version, tags, modes, STA fields and flags, ERR codes,
fault names and gear layouts (docs/protocol.md is checked against this file by tests/device/test_protocol_doc.py).

The firmware (MicroPython) and the host (device/protocol.py, device/link.py) import these names; nobody else
spells a flag bit or an error code. MicroPython-compatible: constants only, no imports.
"""

PROTOCOL_VERSION = "2"
# protocol versions the host can still talk to read-only (status shown, nothing commanded)
READ_ONLY_VERSIONS = ("1",)

HOST_TAGS = ("SET", "DST", "HBT", "MOD", "HLD", "CEN", "RST")  # host -> device
DEVICE_TAGS = ("STA", "ACK", "ERR", "HEL")  # device -> host
ALL_TAGS = HOST_TAGS + DEVICE_TAGS

# One order everywhere (firmware, host, steering phases, docs).
MODES = ("idle", "positioning", "insertion")

# The host's sequence numbers: decimal digits only, 0 <= seq < SEQ_MODULO, incremented by one per sentence.
SEQ_MODULO = 65536
SEQ_MAX_DIGITS = 5

# STA fields, in order. Version 1 sent the first six only.
STA_FIELDS = (
    "seq",
    "button",
    "battery_pct",
    "az_deg",
    "el_deg",
    "flags",
    "mode",
    "fault",
    "cone_az_deg",
    "cone_el_deg",
)
STA_FIELDS_V1 = STA_FIELDS[:6]
NONE_FIELD = "-"  # an STA field with no value (no fault, no cone)

# STA flag bits
FLAG_CLAMPED = 0x01
FLAG_HEARTBEAT_HOLD = 0x02
FLAG_MOVING = 0x04
FLAG_LOW_BATTERY = 0x08
FLAG_BUTTON = 0x10
FLAG_FAULT = 0x20
FLAG_CONE = 0x40
FLAG_NOT_HOMED = 0x80
FLAG_NAMES = (
    (FLAG_CLAMPED, "clamped"),
    (FLAG_HEARTBEAT_HOLD, "heartbeat-hold"),
    (FLAG_MOVING, "moving"),
    (FLAG_LOW_BATTERY, "low-battery"),
    (FLAG_BUTTON, "button"),
    (FLAG_FAULT, "fault"),
    (FLAG_CONE, "cone"),
    (FLAG_NOT_HOMED, "not-homed"),
)

# ERR codes
ERR_FIELDS = 1  # wrong number of fields, a bad seq, or a number that is not finite: not executed
ERR_CLAMPED = 2  # SET clamped to the range or the insertion cone: executed clamped
ERR_NOT_ENABLED = 3  # SET while the button is released or the device is not homed: acknowledged, not executed
ERR_MODE = 4  # MOD with an unknown mode, or CEN in insertion mode: not executed
ERR_FRAMING = 5  # a dropped sentence (bad checksum, malformed, overlong, unknown tag, partial); seq = 0
ERR_FAULT = 6  # a fault stopped the motors (seq 0), or a SET refused while faulted / battery below cut-off
ERR_SEQ = 7  # seq not newer than the last one executed (duplicate or replayed): not executed
ERR_NAMES = (
    (ERR_FIELDS, "fields"),
    (ERR_CLAMPED, "clamped"),
    (ERR_NOT_ENABLED, "not-enabled"),
    (ERR_MODE, "mode"),
    (ERR_FRAMING, "framing"),
    (ERR_FAULT, "fault"),
    (ERR_SEQ, "seq"),
)

# Fault names (STA field `fault`, first word of an ERR code 6 text)
FAULT_ENCODER_STUCK = "encoder-stuck"
FAULT_ENCODER_REVERSED = "encoder-reversed"
FAULT_STALL = "stall"
FAULT_FOLLOWING = "following-error"
FAULT_RANGE = "range"
FAULT_BATTERY = "battery"
FAULT_HOMING = "homing"
FAULTS = (
    FAULT_ENCODER_STUCK,
    FAULT_ENCODER_REVERSED,
    FAULT_STALL,
    FAULT_FOLLOWING,
    FAULT_RANGE,
    FAULT_BATTERY,
    FAULT_HOMING,
)

# Which needle angle the differential's carrier turns (see device/firmware/kinematics.py and docs/protocol.md)
GEAR_EL_CARRIER = "el-carrier"  # side gears' axis = the base x axis: R = Rx(el) @ Ry(az) (reference build)
GEAR_AZ_CARRIER = "az-carrier"  # side gears' axis = the base y axis: R = Ry(az) @ Rx(el)
GEARS = (GEAR_EL_CARRIER, GEAR_AZ_CARRIER)


def flag_names(flags) -> tuple:
    """Names of the bits set in `flags`, in bit order."""
    return tuple(name for bit, name in FLAG_NAMES if flags & bit)

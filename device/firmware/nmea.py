# ruff: noqa: UP031  (firmware: %-formatting is the MicroPython-safe choice on small ports)
"""NMEA-style sentence framing for the needle-guide serial link (device and host share this file).

A sentence is `$TAG,f1,f2*HH\\r\\n`: ASCII, HH = XOR of every byte between `$` and `*` as two uppercase hex
digits. A whole sentence, from `$` to the final `\\n` inclusive, is at most MAX_SENTENCE - 1 = 95 bytes; 96 or
more is "overlong" and dropped. See docs/protocol.md.

MicroPython-compatible on purpose (this file runs on the microcontroller): no `__future__`, no dataclasses,
no typing imports, `%` formatting only. Annotations are plain names MicroPython ignores.
"""

from .wire import ALL_TAGS, DEVICE_TAGS, HOST_TAGS, PROTOCOL_VERSION  # noqa: F401  (re-exported)

MAX_SENTENCE = 96  # bytes; a sentence of this length or longer is overlong

_DOLLAR = 0x24
_STAR = 0x2A
_COMMA = 0x2C
_CR = 0x0D
_LF = 0x0A
_HEX = b"0123456789ABCDEF"


def checksum(payload) -> int:
    """XOR of the bytes of `payload` (the text between `$` and `*`).

    Args:
        payload: bytes, bytearray or ASCII str.
    Returns:
        int 0..255.
    """
    if isinstance(payload, str):
        payload = payload.encode()
    value = 0
    for b in payload:
        value ^= b
    return value


def format_float(value, decimals=2) -> str:
    """`value` with `decimals` decimals, never "-0.00" (so equal angles give equal bytes)."""
    text = ("%." + str(int(decimals)) + "f") % value
    if text.startswith("-") and float(text) == 0.0:
        text = text[1:]
    return text


def _field_text(value) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, int):
        return "%d" % value
    if isinstance(value, float):
        if value != value or value in (float("inf"), float("-inf")):
            raise ValueError("field: expected a finite number, got %r" % (value,))
        return format_float(value)
    if isinstance(value, str):
        return value
    raise ValueError("field: expected str, int or float, got %r" % (value,))


def _check_text(text, what) -> None:
    for ch in text:
        o = ord(ch)
        if o < 0x20 or o > 0x7E or ch in "$*,":
            raise ValueError("%s: expected printable ASCII without '$', '*' or ',', got %r" % (what, text))


def safe_text(text, limit=76) -> str:
    """`text` made fit for a field: forbidden characters ('$', '*', ',', control, non-ASCII) become '?', and it
    is cut to `limit` characters (76: an ERR with a 5-digit seq then stays under 96 bytes)."""
    out = []
    for ch in str(text)[:limit]:
        o = ord(ch)
        out.append("?" if (o < 0x20 or o > 0x7E or ch in "$*,") else ch)
    return "".join(out)


def encode(tag, fields=()) -> bytes:
    """One sentence as bytes.

    Args:
        tag: sentence tag, e.g. "STA" (uppercase letters and digits).
        fields: sequence of str / int / float / bool; floats get 2 decimals, bools 1/0.
    Returns:
        b"$TAG,f1,...*HH\\r\\n".
    Raises:
        ValueError: bad tag or field text, or the sentence would be >= MAX_SENTENCE bytes.
    """
    if not tag or not isinstance(tag, str):
        raise ValueError("tag: expected a non-empty str, got %r" % (tag,))
    for ch in tag:
        if not ("A" <= ch <= "Z" or "0" <= ch <= "9"):
            raise ValueError("tag: expected uppercase letters and digits, got %r" % (tag,))
    parts = [tag]
    for value in fields:
        text = _field_text(value)
        _check_text(text, "field")
        parts.append(text)
    payload = ",".join(parts).encode()
    cs = checksum(payload)
    sentence = b"$" + payload + b"*" + bytes((_HEX[cs >> 4], _HEX[cs & 15])) + b"\r\n"
    if len(sentence) >= MAX_SENTENCE:
        raise ValueError("sentence: expected < %d bytes, got %d" % (MAX_SENTENCE, len(sentence)))
    return sentence


def _hex_value(b) -> int:
    if 0x30 <= b <= 0x39:
        return b - 0x30
    if 0x41 <= b <= 0x46:
        return b - 0x41 + 10
    if 0x61 <= b <= 0x66:  # lowercase accepted on input (some serial monitors' tools write it)
        return b - 0x61 + 10
    return -1


# Parser states
_HUNT = 0  # outside a sentence, waiting for '$'
_IN = 1  # inside a sentence
_SKIP = 2  # inside an overlong sentence, discarding up to its end


class Parser:
    """Streaming sentence parser: feed it byte chunks of any size, get whole valid sentences back.

    Never raises on input bytes. Everything it drops is counted:

    - garbage: bytes outside any sentence (other than CR/LF between sentences)
    - partial: a sentence cut off by a new `$` before its line end
    - bad_checksum: checksum digits present but wrong
    - malformed: line end reached without `*HH`, non-ASCII/control bytes inside, or an empty tag
    - overlong: >= MAX_SENTENCE bytes without a line end
    - unknown: valid sentence whose tag is not in `tags`
    - valid: sentences returned

    Args:
        tags: tags to accept (default: every protocol tag); others count as unknown.
    """

    def __init__(self, tags=None) -> None:
        self.tags = tuple(tags) if tags is not None else ALL_TAGS
        self._buf = bytearray()
        self._state = _HUNT
        self.valid = 0
        self.garbage = 0
        self.partial = 0
        self.bad_checksum = 0
        self.malformed = 0
        self.overlong = 0
        self.unknown = 0
        self.last_error = ""

    def counters(self) -> dict:
        """All counters as a dict (name -> int)."""
        return {
            "valid": self.valid,
            "garbage": self.garbage,
            "partial": self.partial,
            "bad_checksum": self.bad_checksum,
            "malformed": self.malformed,
            "overlong": self.overlong,
            "unknown": self.unknown,
        }

    def errors(self) -> int:
        """Total dropped sentences (garbage bytes not included)."""
        return self.partial + self.bad_checksum + self.malformed + self.overlong + self.unknown

    def reset(self) -> None:
        """Drop any half-received sentence (e.g. after the port reopened); counters are kept."""
        self._buf = bytearray()
        self._state = _HUNT

    def feed(self, data) -> list:
        """Consume `data`; returns the list of (tag, fields) for every complete valid sentence in it.

        Args:
            data: bytes or bytearray (any split: half sentences are kept until the rest arrives).
        Returns:
            list of (tag: str, fields: list of str), in arrival order.
        """
        out = []
        buf = self._buf
        state = self._state
        for b in data:
            if state == _HUNT:
                if b == _DOLLAR:
                    buf = bytearray(b"$")
                    state = _IN
                elif b != _CR and b != _LF:
                    self.garbage += 1
            elif state == _IN:
                if b == _LF:
                    item = self._finish(buf)
                    if item is not None:
                        out.append(item)
                    buf = bytearray()
                    state = _HUNT
                elif b == _DOLLAR:
                    self.partial += 1
                    self.last_error = "partial"
                    buf = bytearray(b"$")
                else:
                    buf.append(b)
                    if len(buf) >= MAX_SENTENCE - 1:
                        # even if '\n' came next the sentence would be MAX_SENTENCE bytes long
                        self.overlong += 1
                        self.last_error = "overlong"
                        buf = bytearray()
                        state = _SKIP
            else:  # _SKIP
                if b == _LF:
                    state = _HUNT
                elif b == _DOLLAR:
                    buf = bytearray(b"$")
                    state = _IN
        self._buf = buf
        self._state = state
        return out

    def _finish(self, buf):
        # buf = b"$....", without the final '\n'
        n = len(buf)
        if n and buf[n - 1] == _CR:
            n -= 1
        # '$' + payload + '*' + 2 hex
        if n < 5 or buf[n - 3] != _STAR:
            self.malformed += 1
            self.last_error = "malformed: no checksum"
            return None
        hi = _hex_value(buf[n - 2])
        lo = _hex_value(buf[n - 1])
        if hi < 0 or lo < 0:
            self.malformed += 1
            self.last_error = "malformed: checksum digits"
            return None
        cs = 0
        for i in range(1, n - 3):
            c = buf[i]
            if c < 0x20 or c > 0x7E or c == _STAR:
                self.malformed += 1
                self.last_error = "malformed: bad byte"
                return None
            cs ^= c
        if cs != (hi << 4 | lo):
            self.bad_checksum += 1
            self.last_error = "bad checksum"
            return None
        parts = bytes(buf[1 : n - 3]).decode().split(",")
        tag = parts[0]
        if not tag:
            self.malformed += 1
            self.last_error = "malformed: empty tag"
            return None
        if tag not in self.tags:
            self.unknown += 1
            self.last_error = "unknown tag %s" % tag
            return None
        self.valid += 1
        return (tag, parts[1:])

"""device/firmware/nmea.py: exact bytes, checksums, and a parser that survives anything."""

from __future__ import annotations

import random
import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from device.firmware import nmea


def test_checksum_is_xor_of_payload():
    # hand-computed: 'H'^'B'^'T'^','^'1' = 0x48^0x42^0x54^0x2C^0x31 = 0x43
    assert nmea.checksum("HBT,1") == 0x43
    assert nmea.checksum(b"") == 0
    assert nmea.checksum(b"AA") == 0


def test_encode_exact_bytes():
    assert nmea.encode("HBT", [1]) == b"$HBT,1*43\r\n"
    assert nmea.encode("SET", [12, 10.5, -3.0]) == b"$SET,12,10.50,-3.00*77\r\n"
    assert nmea.encode("HEL", ["0.1.0", "1"]) == b"$HEL,0.1.0,1*41\r\n"
    assert nmea.encode("HLD", [7]) == b"$HLD,7*" + b"%02X" % nmea.checksum("HLD,7") + b"\r\n"


def test_encode_formats_floats_with_two_decimals_and_no_negative_zero():
    assert nmea.encode("SET", [1, -0.001, 0.004]).startswith(b"$SET,1,0.00,0.00*")
    assert nmea.encode("STA", [1, True, 90, 1.005, -45.0, "1F"]).startswith(b"$STA,1,1,90,")


@pytest.mark.parametrize(
    ("tag", "fields", "match"),
    [
        ("", [], "tag: expected a non-empty str"),
        ("set", [], "tag: expected uppercase letters and digits"),
        ("SET", ["a,b"], "field: expected printable ASCII"),
        ("SET", ["a*"], "field: expected printable ASCII"),
        ("SET", ["\n"], "field: expected printable ASCII"),
        ("SET", [float("nan")], "field: expected a finite number"),
        ("SET", [None], "field: expected str, int or float"),
        ("ERR", ["x" * 100], "sentence: expected < 96 bytes"),
    ],
)
def test_encode_rejects_bad_input(tag, fields, match):
    with pytest.raises(ValueError, match=match):
        nmea.encode(tag, fields)


def test_parser_roundtrip_and_any_chunking():
    stream = nmea.encode("STA", [1, 1, 88, 12.5, -3.25, "14"]) + nmea.encode("ACK", [3])
    for cut in range(len(stream) + 1):
        p = nmea.Parser()
        got = p.feed(stream[:cut]) + p.feed(stream[cut:])
        assert got == [("STA", ["1", "1", "88", "12.50", "-3.25", "14"]), ("ACK", ["3"])]
        assert p.counters()["valid"] == 2
        assert p.errors() == 0


def test_parser_byte_by_byte():
    p = nmea.Parser()
    got = []
    for b in nmea.encode("HBT", [42]):
        got += p.feed(bytes([b]))
    assert got == [("HBT", ["42"])]


def test_lf_only_and_lowercase_checksum_accepted():
    p = nmea.Parser()
    assert p.feed(b"$HBT,1*43\n") == [("HBT", ["1"])]
    p2 = nmea.Parser()
    assert p2.feed(b"$SET,12,10.50,-3.00*77\n") == [("SET", ["12", "10.50", "-3.00"])]
    # lowercase hex digits
    s = b"$SET,1,0.00,0.00*" + (b"%02x" % nmea.checksum("SET,1,0.00,0.00")) + b"\r\n"
    assert nmea.Parser().feed(s) == [("SET", ["1", "0.00", "0.00"])]


def test_garbage_between_sentences_is_counted_and_skipped():
    p = nmea.Parser()
    got = p.feed(b"noise\x00\xff" + nmea.encode("HBT", [1]) + b"\r\n\r\nxx" + nmea.encode("HBT", [2]))
    assert got == [("HBT", ["1"]), ("HBT", ["2"])]
    assert p.garbage == len(b"noise\x00\xff") + 2
    assert p.errors() == 0


def test_partial_line_cut_by_new_sentence():
    p = nmea.Parser()
    got = p.feed(b"$SET,1,2" + nmea.encode("HBT", [5]))
    assert got == [("HBT", ["5"])]
    assert p.partial == 1


def test_partial_kept_until_rest_arrives():
    p = nmea.Parser()
    assert p.feed(b"$HBT,") == []
    assert p.feed(b"1*43") == []
    assert p.feed(b"\r\n") == [("HBT", ["1"])]


def test_wrong_checksum_dropped_and_counted():
    p = nmea.Parser()
    assert p.feed(b"$HBT,1*44\r\n") == []
    assert p.bad_checksum == 1
    assert p.last_error == "bad checksum"
    # one flipped payload byte
    good = nmea.encode("SET", [3, 1.0, 2.0])
    bad = good.replace(b"1.00", b"1.01")
    assert p.feed(bad + good) == [("SET", ["3", "1.00", "2.00"])]
    assert p.bad_checksum == 2


@pytest.mark.parametrize(
    "line",
    [b"$HBT,1\r\n", b"$HBT,1*4\r\n", b"$HBT,1*4G\r\n", b"$*00\r\n", b"$HB\x01T,1*00\r\n", b"$\r\n"],
)
def test_malformed_lines_counted(line):
    p = nmea.Parser()
    assert p.feed(line + nmea.encode("HBT", [9])) == [("HBT", ["9"])]
    assert p.malformed == 1, p.counters()


def test_empty_tag_is_malformed():
    payload = ",1"
    line = b"$" + payload.encode() + b"*" + (b"%02X" % nmea.checksum(payload)) + b"\r\n"
    p = nmea.Parser()
    assert p.feed(line) == []
    assert p.malformed == 1


def test_overlong_dropped_and_resync():
    p = nmea.Parser()
    long_payload = "ERR,1,1," + "x" * 100
    line = b"$" + long_payload.encode() + b"*" + (b"%02X" % nmea.checksum(long_payload)) + b"\r\n"
    assert p.feed(line + nmea.encode("ACK", [1])) == [("ACK", ["1"])]
    assert p.overlong == 1
    assert p.bad_checksum == 0 and p.malformed == 0


def test_length_limit_exact():
    # 95 bytes total is the longest valid sentence, 96 is overlong
    def sentence(total):
        n_x = total - len("$ERR,1,1,*HH\r\n")
        payload = "ERR,1,1," + "x" * n_x
        s = b"$" + payload.encode() + b"*" + (b"%02X" % nmea.checksum(payload)) + b"\r\n"
        assert len(s) == total
        return s

    p = nmea.Parser()
    assert len(p.feed(sentence(95))) == 1
    assert p.feed(sentence(96)) == []
    assert p.overlong == 1
    assert len(nmea.Parser().feed(sentence(95)[:-2] + b"\n")) == 1  # 94 with LF only


def test_overlong_without_newline_resyncs_on_dollar():
    p = nmea.Parser()
    assert p.feed(b"$" + b"A" * 300 + nmea.encode("HBT", [3])) == [("HBT", ["3"])]
    assert p.overlong == 1


def test_unknown_tag_counted():
    p = nmea.Parser(nmea.HOST_TAGS)
    assert p.feed(nmea.encode("STA", [1, 0, 50, 0.0, 0.0, "00"]) + nmea.encode("FOO", [1])) == []
    assert p.unknown == 2
    assert p.last_error == "unknown tag FOO"


def test_reset_drops_half_sentence_keeps_counters():
    p = nmea.Parser()
    p.feed(b"junk$HBT,1*")
    p.reset()
    assert p.feed(b"43\r\n") == []
    assert p.garbage == 4 + 2  # 'junk', then '43' is outside any sentence after the reset
    assert p.feed(nmea.encode("HBT", [1])) == [("HBT", ["1"])]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=200), max_size=20))
def test_fuzz_random_bytes_never_raise_and_are_accounted(chunks):
    p = nmea.Parser()
    valid = []
    for chunk in chunks:
        valid += p.feed(chunk)
    assert len(valid) == p.valid
    for tag, fields in valid:
        assert tag in nmea.ALL_TAGS
        assert all(isinstance(f, str) for f in fields)


def _feed_in_pieces(parser: nmea.Parser, stream: bytes, rng: random.Random, most: int) -> list:
    """`stream` fed to `parser` in random pieces of 1..most bytes (as a serial port returns them): the messages."""
    got = []
    i = 0
    while i < len(stream):
        n = rng.randint(1, most)
        got += parser.feed(stream[i : i + n])
        i += n
    return got


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(nmea.ALL_TAGS),
            st.lists(st.integers(-(10**6), 10**6), max_size=5),
            st.binary(max_size=30),
        ),
        max_size=15,
    ),
    st.integers(0, 2**32 - 1),
)
def test_fuzz_valid_sentences_survive_interleaved_noise(items, seed):
    """Sentences separated by noise that contains no '$': every one of them comes out, in order."""
    rng = random.Random(seed)
    stream = b""
    expected = []
    for tag, ints, noise in items:
        noise = noise.replace(b"$", b"")
        stream += noise + b"\r\n" + nmea.encode(tag, ints)
        expected.append((tag, [str(i) for i in ints]))
    p = nmea.Parser()
    got = _feed_in_pieces(p, stream, rng, 40)
    assert got == expected
    assert p.bad_checksum == 0 and p.overlong == 0 and p.unknown == 0


def _mutated_stream(rng: random.Random, n: int) -> tuple[bytes, int]:
    """n sentences, about half of them damaged in one of several ways; returns (stream, untouched count)."""
    out = bytearray()
    untouched = 0
    for k in range(n):
        s = bytearray(nmea.encode(rng.choice(nmea.ALL_TAGS), [k, rng.uniform(-90, 90), rng.randint(0, 100)]))
        kind = rng.randrange(8)
        if kind == 1:  # one corrupted byte in the payload
            s[rng.randrange(1, len(s) - 5)] ^= 1 << rng.randrange(7)
        elif kind == 2:  # truncated (lost tail)
            s = s[: rng.randrange(1, len(s) - 1)]
        elif kind == 3:  # random burst inserted
            pos = rng.randrange(len(s))
            s[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 20)))
        elif kind == 4:  # overlong
            s[3:3] = b"," + b"9" * 120
        elif kind == 5:  # unknown tag with a good checksum
            s = bytearray(nmea.encode("ZZZ", [k]))
        elif kind == 6:  # line noise between sentences
            out += bytes(rng.choice(b"abc\x00\xff ") for _ in range(rng.randrange(1, 10)))
            untouched += 1
        else:
            untouched += 1
        out += s
    return bytes(out), untouched


def test_fuzz_counts_report():
    """Fixed-seed random and damaged streams: everything is counted, nothing raises (numbers for the report)."""
    rng = random.Random(1234)
    data = bytes(rng.randrange(256) for _ in range(200_000))
    p = nmea.Parser()
    for i in range(0, len(data), 997):
        p.feed(data[i : i + 997])
    c_random = p.counters()
    assert c_random["garbage"] > 0 and c_random["partial"] > 0 and c_random["malformed"] > 0

    stream, untouched = _mutated_stream(rng, 20_000)
    p = nmea.Parser()
    got = _feed_in_pieces(p, stream, rng, 64)
    c = p.counters()
    assert len(got) == c["valid"]
    for key in ("garbage", "partial", "bad_checksum", "malformed", "overlong", "unknown"):
        assert c[key] > 0, (key, c)
    # an undamaged sentence can only be lost when the damaged one before it swallowed its '$' (a burst)
    assert c["valid"] >= 0.9 * untouched, (c, untouched)
    print(f"\nfuzz: random 200 kB -> {c_random}; 20000 sentences ({untouched} undamaged) -> {c}")


def test_every_example_in_the_protocol_doc_has_a_correct_checksum():
    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    examples = re.findall(r"\$[^$*\n`]*\*[0-9A-F]{2}", doc)
    assert len(examples) >= 15, examples
    p = nmea.Parser()
    got = p.feed(b"".join(e.encode() + b"\r\n" for e in examples))
    assert len(got) == len(examples) and p.errors() == 0, p.counters()

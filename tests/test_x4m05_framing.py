"""MCP framing and message layouts: round trips, escapes, and resynchronisation after damage."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.x4m05 import framing
from drivers.x4m05 import messages as msg


def _random_payloads(rng: np.random.Generator, count: int) -> list[bytes]:
    """Payloads rich in flag bytes so that escaping is exercised on most of them."""
    out = []
    for _ in range(count):
        size = int(rng.integers(1, 300))
        data = rng.integers(0, 256, size=size, dtype=np.uint8)
        flags = rng.random(size) < 0.2
        data[flags] = rng.choice([framing.START, framing.END, framing.ESC], size=int(flags.sum()))
        out.append(data.tobytes())
    return out


def test_round_trip_random_payloads_in_one_stream() -> None:
    payloads = _random_payloads(np.random.default_rng(1), 400)
    stream = b"".join(framing.encode(p) for p in payloads)
    parser = framing.FrameParser()
    assert parser.feed(stream) == payloads
    assert parser.stats.frames == 400 and parser.stats.crc_errors == 0 and parser.stats.garbage_bytes == 0


def test_round_trip_survives_any_chunking() -> None:
    rng = np.random.default_rng(2)
    payloads = _random_payloads(rng, 50)
    stream = b"".join(framing.encode(p) for p in payloads)
    cuts = np.sort(rng.choice(np.arange(1, len(stream)), size=200, replace=False))
    parser = framing.FrameParser()
    got = []
    for chunk in np.split(np.frombuffer(stream, dtype=np.uint8), cuts):
        got += parser.feed(chunk.tobytes())
    assert got == payloads


def test_encoded_frame_has_flags_only_at_the_ends_and_escaped_crc() -> None:
    # 0x7D XOR 0x00 = 0x7D: the CRC of payload b"\x00" is itself a flag and must be escaped.
    wire = framing.encode(b"\x00")
    assert wire == bytes([0x7D, 0x00, 0x7F, 0x7D, 0x7E])
    for payload in _random_payloads(np.random.default_rng(3), 100):
        inner = framing.encode(payload)[1:-1]
        unescaped_flags = [i for i, b in enumerate(inner) if b in (framing.START, framing.END) and (i == 0 or inner[i - 1] != framing.ESC)]
        assert unescaped_flags == []


def test_checksum_is_xor_from_start_byte() -> None:
    assert framing.checksum(b"\x01\xae\xea\xaa\xee") == 0x7D ^ 0x01 ^ 0xAE ^ 0xEA ^ 0xAA ^ 0xEE


def test_parser_counts_each_kind_of_damage_and_recovers() -> None:
    good = framing.encode(b"\x10")
    bad_crc = bytearray(framing.encode(b"\x10\x01\x02"))
    bad_crc[2] ^= 0x04
    stream = (
        b"junk!"  # 5 garbage bytes
        + good
        + bytes(bad_crc)
        + framing.encode(b"\x20\x01\x02\x03\x04")[:4]  # truncated by the next start byte
        + good
        + bytes([framing.START]) + b"\x01" * 100 + bytes([framing.END])  # oversized for max 64
        + bytes([framing.START, framing.ESC, 0x41, framing.END])  # bad escape; its end byte is then garbage
        + bytes([framing.START, framing.END])  # empty frame
        + good
    )
    parser = framing.FrameParser(max_payload=64)
    assert parser.feed(stream) == [b"\x10"] * 3
    s = parser.stats
    assert (s.garbage_bytes, s.crc_errors, s.truncated_frames, s.oversized_frames, s.bad_escapes) == (5 + 1, 1, 2, 1, 1)


def test_encode_rejects_empty_payload() -> None:
    with pytest.raises(ValueError):
        framing.encode(b"")


def test_baseband_frame_layout_matches_xep_appdata() -> None:
    iq = (np.arange(5) + 1j * np.arange(5, 10)).astype(np.complex64)
    frame = msg.BasebandFrame(7, msg.BIN_LENGTH_M, msg.BASEBAND_HZ, msg.CARRIER_HZ, 0.25, iq, 123_456_789_012)
    payload = msg.encode_baseband_frame(frame)
    assert payload[0] == 0x50 and payload[1:5] == (0x0C).to_bytes(4, "little")
    assert int.from_bytes(payload[5:9], "little") == 7 and int.from_bytes(payload[9:13], "little") == 5
    assert np.frombuffer(payload, "<f4", 5, 29).tolist() == [0, 1, 2, 3, 4]  # I block after the 29-byte header
    assert np.frombuffer(payload, "<f4", 5, 49).tolist() == [5, 6, 7, 8, 9]  # then Q
    assert int.from_bytes(payload[69:77], "little") == 123_456_789_012 and len(payload) == 77
    back = msg.decode_baseband_frame(payload)
    assert back.frame_counter == 7 and back.timestamp_us == 123_456_789_012
    np.testing.assert_array_equal(back.iq, iq)
    np.testing.assert_allclose(back.range_m, 0.25 + msg.BIN_LENGTH_M * np.arange(5), rtol=1e-6)


def test_baseband_frame_length_is_checked_against_num_bins() -> None:
    frame = msg.BasebandFrame(1, 0.05, 2.9e9, 7.29e9, 0.0, np.zeros(10, np.complex64), 0)
    payload = msg.encode_baseband_frame(frame)
    with pytest.raises(msg.MessageError, match="10 bins"):
        msg.decode_baseband_frame(payload[:-1])
    with pytest.raises(msg.MessageError, match="content id"):
        msg.decode_baseband_frame(payload[:1] + b"\x0d" + payload[2:])


def test_x4_constants_and_frame_rate_model() -> None:
    assert msg.BIN_LENGTH_M == pytest.approx(0.0514, abs=1e-4)
    assert msg.MAX_BINS * msg.BIN_LENGTH_M == pytest.approx(9.67, abs=0.01)
    assert msg.actual_frame_rate(17) == pytest.approx(17.049, abs=5e-4)
    rates = [msg.actual_frame_rate(f) for f in range(1, 35)]
    assert all(abs(r - f) / f < 0.03 for f, r in zip(range(1, 35), rates))
    start, end, bins = msg.quantise_frame_area(0.3, 4.0)
    assert start <= 0.3 < start + msg.BIN_LENGTH_M and end >= 4.0 and bins == round((end - start) / msg.BIN_LENGTH_M)


def test_device_messages_round_trip() -> None:
    assert msg.decode_device_message(msg.encode_pong()) == msg.Pong(msg.PONG_READY)
    assert msg.decode_device_message(msg.encode_error(msg.ErrorCode.BUSY)).name == "BUSY"
    ack = msg.decode_device_message(msg.encode_ack(msg.X4Parameter.FRAME_AREA, (0.25, 4.0), 73))
    assert ack.parameter == msg.X4Parameter.FRAME_AREA and ack.bins == 73
    assert msg.decode_device_message(msg.encode_time_reply(9, 1, 2**40)) == msg.TimeReply(9, 1, 2**40)
    assert msg.decode_device_message(msg.encode_string_reply(3, "v1")).text == "v1"
    with pytest.raises(msg.MessageError, match="0xEE at byte 0"):
        msg.decode_device_message(b"\xee\x00")

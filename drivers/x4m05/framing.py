"""XeThru MCP byte framing: ``0x7D payload CRC 0x7E`` with ``0x7F`` escapes.

The ESP32-S3 firmware frames every message the way Novelda's XEP firmware does
(see PROTOCOL.md §2), so a logic-analyser capture reads the same in Novelda's
tools. This module only knows bytes; message meaning lives in ``messages.py``.

The parser is a byte-at-a-time state machine because a serial stream has no
boundaries of its own: after garbage, a flipped bit, a dropped byte or a frame
cut short it must find the next start byte and carry on, counting what it threw
away so that a bad cable shows up in ``stats`` instead of as silence.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

START = 0x7D
"""Start-of-frame flag (XTS_FLAG_START)."""
END = 0x7E
"""End-of-frame flag (XTS_FLAG_END)."""
ESC = 0x7F
"""Escape (XTS_FLAG_ESC): the next byte is data even if it equals a flag."""
FLAGS = frozenset((START, END, ESC))

DEFAULT_MAX_PAYLOAD = 4096
"""Largest payload accepted, counted unescaped, message code included, CRC byte not (PROTOCOL.md §2);
an X4 frame of 188 bins is 1 541 bytes."""


def checksum(payload: bytes) -> int:
    """XOR of the start byte and every unescaped payload byte (MCP's 'CRC')."""
    crc = START
    for byte in payload:
        crc ^= byte
    return crc


def _escape(data: bytes) -> bytes:
    """Prefix every flag byte with ESC."""
    out = bytearray()
    for byte in data:
        if byte in FLAGS:
            out.append(ESC)
        out.append(byte)
    return bytes(out)


def encode(payload: bytes) -> bytes:
    """Frame one message: start, escaped payload and CRC, end."""
    if not payload:
        raise ValueError("an MCP frame needs at least one payload byte (the message code)")
    return bytes((START,)) + _escape(bytes(payload) + bytes((checksum(payload),))) + bytes((END,))


@dataclass
class ParserStats:
    """What the parser delivered and what it had to throw away, by cause."""

    frames: int = 0
    """Frames with a valid CRC handed on."""
    crc_errors: int = 0
    """Complete frames whose CRC byte did not match."""
    garbage_bytes: int = 0
    """Bytes seen outside any frame (before a start byte)."""
    truncated_frames: int = 0
    """Frames cut short: a new start byte arrived before the end byte, or start+end with no payload."""
    oversized_frames: int = 0
    """Frames longer than ``max_payload``; dropped up to the next start byte."""
    bad_escapes: int = 0
    """An escape followed by a byte that is not a flag; the frame is dropped."""

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class FrameParser:
    """Streaming de-framer: feed it bytes, get back the payloads of good frames."""

    def __init__(self, max_payload: int = DEFAULT_MAX_PAYLOAD) -> None:
        self.max_payload = max_payload
        self.stats = ParserStats()
        self._buffer = bytearray()
        self._in_frame = False
        self._escaped = False
        self._skipping_oversized = False

    def feed(self, data: bytes) -> list[bytes]:
        """Consume ``data``; return each complete, CRC-valid payload in order."""
        out: list[bytes] = []
        for byte in data:
            payload = self._step(byte)
            if payload is not None:
                out.append(payload)
        return out

    def _step(self, byte: int) -> bytes | None:
        """Advance the state machine by one byte."""
        if self._in_frame and self._escaped:
            self._escaped = False
            if byte not in FLAGS:
                self.stats.bad_escapes += 1
                self._reset()
                return None
            return self._append(byte)
        if byte == START:
            if self._in_frame:
                self.stats.truncated_frames += 1
            self._reset()
            self._in_frame = True
            return None
        if not self._in_frame:
            if not self._skipping_oversized:
                self.stats.garbage_bytes += 1
            return None
        if byte == ESC:
            self._escaped = True
            return None
        if byte == END:
            return self._finish()
        return self._append(byte)

    def _append(self, byte: int) -> None:
        """Add a data byte, dropping the frame if it grows past the limit (+1 for the CRC)."""
        self._buffer.append(byte)
        if len(self._buffer) > self.max_payload + 1:
            self.stats.oversized_frames += 1
            self._reset()
            self._skipping_oversized = True
        return None

    def _finish(self) -> bytes | None:
        """End byte seen: split off the CRC and check it."""
        body = bytes(self._buffer)
        self._reset()
        if len(body) < 2:
            self.stats.truncated_frames += 1
            return None
        payload, crc = body[:-1], body[-1]
        if checksum(payload) != crc:
            self.stats.crc_errors += 1
            return None
        self.stats.frames += 1
        return payload

    def _reset(self) -> None:
        self._buffer.clear()
        self._in_frame = False
        self._escaped = False
        self._skipping_oversized = False

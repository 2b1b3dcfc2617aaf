"""Message codes and payload layouts of the ESP32-S3 ↔ host protocol (PROTOCOL.md §3–§5).

Codes are XeThru MCP's where MCP has the command (ping/pong, ack, error,
system status, X4 driver set, sensor mode, system info, baseband IQ app data);
the one command MCP lacks, the clock-sync time request, uses a code MCP leaves
free (0xD0). All multi-byte fields are little-endian, as on the XEP.

Every ``decode_*`` raises :class:`MessageError` naming the field and byte
offset on a malformed payload; the driver counts those instead of crashing.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

# --- message codes (first payload byte) -------------------------------------------------


class Command(IntEnum):
    """Host → device message codes (XTS_SPC_*)."""

    PING = 0x01
    MOD_SETMODE = 0x20
    X4DRIVER = 0x50
    DIR_COMMAND = 0x90
    TIME_REQUEST = 0xD0
    """Not in MCP: clock-sync request (PROTOCOL.md §4.6)."""


class Response(IntEnum):
    """Device → host message codes (XTS_SPR_*)."""

    PONG = 0x01
    ACK = 0x10
    REPLY = 0x11
    ERROR = 0x20
    SYSTEM = 0x30
    APPDATA = 0x50
    TIME_REPLY = 0xD0
    """Not in MCP: clock-sync reply (PROTOCOL.md §4.6)."""


class X4DriverAction(IntEnum):
    SET = 0x10  # XTS_SPCX_SET
    GET = 0x11  # XTS_SPCX_GET


class X4Parameter(IntEnum):
    FPS = 0x10  # XTS_SPCXI_FPS
    FRAME_AREA = 0x14  # XTS_SPCXI_FRAMEAREA


class SensorMode(IntEnum):
    RUN = 0x01  # XTID_SM_RUN: stream baseband frames
    IDLE = 0x11  # XTID_SM_IDLE
    STOP = 0x13  # XTID_SM_STOP: stop the X4 frame timer


class ErrorCode(IntEnum):
    """Error reply codes (XTS_SPRE_*; 0xA0+ are XTS_SPRE_USER codes of this firmware)."""

    NOT_RECOGNIZED = 0x01
    CRC_FAILED = 0x02
    BUSY = 0x03
    COMMAND_FAILED = 0x21
    INVALID_PARAMETER = 0xA1
    """A value outside its documented range (e.g. fps 35)."""
    INVALID_LENGTH = 0xA2
    """The command payload is shorter or longer than its layout."""
    NOT_STOPPED = 0xA3
    """Frame area or fps changed while streaming; send STOP first."""


class SystemCode(IntEnum):
    BOOTING = 0x10  # XTS_SPRS_BOOTING
    READY = 0x11  # XTS_SPRS_READY


DIR_GET_SYSTEM_INFO = 0x58
"""XTS_SDC_SYSTEM_GET_INFO, the second byte of a DIR_COMMAND."""
INFO_FIRMWARE_VERSION = 0x03
"""XTS_SSIC_VERSION."""
DATATYPE_STRING = 0x13
"""XTS_SPRD_STRING, the datatype byte of a REPLY."""
PING_VALUE = 0xEEAAEAAE
"""XTS_DEF_PINGVAL, sent by the host."""
PONG_READY = 0xAAEEAEEA
"""XTS_DEF_PONGVAL_READY."""
PONG_NOT_READY = 0xAEEAEEAA
"""XTS_DEF_PONGVAL_NOTREADY."""
CONTENT_BASEBAND_IQ = 0x0000000C
"""XTS_ID_BASEBAND_IQ, the content id of an APPDATA baseband frame."""

# --- X4 facts ---------------------------------------------------------------------------

SPEED_OF_LIGHT_M_S = 299_792_458.0
SAMPLER_HZ = 23.328e9
"""X4 RF sampling rate."""
DECIMATION = 8
"""Baseband decimation of the X4 downconverter."""
BASEBAND_HZ = SAMPLER_HZ / DECIMATION
"""Baseband bin rate (2.916 GHz), the 'sampling frequency' field of a frame."""
BIN_LENGTH_M = SPEED_OF_LIGHT_M_S / (2 * BASEBAND_HZ)
"""Range covered by one baseband bin: c / (2 · 2.916 GHz) = 0.05140474245541838 m (binary64).

PROTOCOL.md §4.4 gives this exact value because snapping with the rounded
0.0514 picks a different first bin (start 5.1402 m: bin 99 exact, bin 100 with 0.0514)."""
MAX_BINS = 188
"""Bins of a full X4 frame: 188 · BIN_LENGTH_M = 9.6641 m, so [0, 9.664] m is the widest area."""
CARRIER_HZ = 7.29e9
"""TX centre frequency of the X4 low band (8.748 GHz is the high band)."""
FPS_MIN, FPS_MAX = 1, 34
FRAME_TIMER_HZ = 1040.0
"""Clock of the emulated X4 frame timer (PROTOCOL.md §4.3): a period is an integer
number of its ticks, so 17 fps becomes 1040/61 = 17.049 fps."""
FPS_TOLERANCE = 0.02
"""The acknowledged rate is within 2 % of the request (PROTOCOL.md §4.3)."""


def timer_ticks(requested_fps: int, timer_hz: int = int(FRAME_TIMER_HZ)) -> int:
    """Whole timer ticks per frame: F/fps rounded half up, in integers (PROTOCOL.md §4.3).

    Integer arithmetic because the one tie in 1…34 fps (1040/32 = 32.5) rounds
    differently under C's ``lround`` and Python's ``round``; the spec fixes it up.
    """
    return (2 * timer_hz + requested_fps) // (2 * requested_fps)


def actual_frame_rate(requested_fps: int, timer_hz: int = int(FRAME_TIMER_HZ)) -> float:
    """The rate the X4 frame timer really runs at for an integer request: F / ticks."""
    return timer_hz / timer_ticks(requested_fps, timer_hz)


def quantise_frame_area(start_m: float, end_m: float, bin_m: float = BIN_LENGTH_M) -> tuple[float, float, int]:
    """Snap a requested range window to whole bins (PROTOCOL.md §4.4): (applied start, applied end, bins).

    Computed in binary64 from the f32 command values; ``bins`` may exceed
    :data:`MAX_BINS` (the caller refuses that) but is never negative.
    """
    first = max(0, int(np.floor(start_m / bin_m)))
    bins = max(0, int(np.ceil((end_m - first * bin_m) / bin_m)))
    return first * bin_m, (first + bins) * bin_m, bins


class MessageError(ValueError):
    """A CRC-valid frame whose payload does not match its documented layout."""


# --- host → device ----------------------------------------------------------------------


def encode_ping() -> bytes:
    return struct.pack("<BI", Command.PING, PING_VALUE)


def encode_get_firmware_version() -> bytes:
    return struct.pack("<BBB", Command.DIR_COMMAND, DIR_GET_SYSTEM_INFO, INFO_FIRMWARE_VERSION)


def encode_set_fps(fps: float) -> bytes:
    """MCP's x4driver_set_fps carries a float32; this firmware accepts whole numbers 1–34."""
    return struct.pack("<BBIf", Command.X4DRIVER, X4DriverAction.SET, X4Parameter.FPS, fps)


def encode_set_frame_area(start_m: float, end_m: float) -> bytes:
    return struct.pack(
        "<BBIff", Command.X4DRIVER, X4DriverAction.SET, X4Parameter.FRAME_AREA, start_m, end_m
    )


def encode_set_mode(mode: SensorMode) -> bytes:
    return struct.pack("<BB", Command.MOD_SETMODE, mode)


def encode_time_request(sequence: int) -> bytes:
    return struct.pack("<BI", Command.TIME_REQUEST, sequence & 0xFFFFFFFF)


# --- device → host ----------------------------------------------------------------------


@dataclass(frozen=True)
class Ack:
    """ACK; for X4 'set' commands it carries the value actually applied."""

    parameter: int | None = None
    values: tuple[float, ...] = ()
    bins: int | None = None


@dataclass(frozen=True)
class ErrorReply:
    code: int

    @property
    def name(self) -> str:
        try:
            return ErrorCode(self.code).name
        except ValueError:
            return f"0x{self.code:08X}"


@dataclass(frozen=True)
class Pong:
    value: int

    @property
    def ready(self) -> bool:
        return self.value == PONG_READY


@dataclass(frozen=True)
class StringReply:
    info_code: int
    text: str


@dataclass(frozen=True)
class SystemStatus:
    code: int


@dataclass(frozen=True)
class TimeReply:
    """Clock-sync reply: ESP32 µs at request reception (t1) and at reply transmission (t2)."""

    sequence: int
    receive_us: int
    transmit_us: int


@dataclass(frozen=True)
class BasebandFrame:
    """One X4 baseband IQ frame as the firmware sent it (APPDATA, XTS_ID_BASEBAND_IQ)."""

    frame_counter: int
    bin_length_m: float
    sampling_hz: float
    carrier_hz: float
    range_offset_m: float
    iq: np.ndarray
    """complex64, one value per bin."""
    timestamp_us: int
    """ESP32 esp_timer µs at the X4 data-ready interrupt (appended after Q, PROTOCOL.md §5)."""

    @property
    def range_m(self) -> np.ndarray:
        return self.range_offset_m + self.bin_length_m * np.arange(self.iq.size)


DeviceMessage = Ack | ErrorReply | Pong | StringReply | SystemStatus | TimeReply | BasebandFrame

_BASEBAND_HEADER = struct.Struct("<BIIIffff")
_TIMESTAMP = struct.Struct("<Q")


def encode_ack(parameter: int | None = None, values: tuple[float, ...] = (), bins: int | None = None) -> bytes:
    if parameter is None:
        return bytes((Response.ACK,))
    out = struct.pack("<BI", Response.ACK, parameter) + struct.pack(f"<{len(values)}f", *values)
    if bins is not None:
        out += struct.pack("<I", bins)
    return out


def encode_error(code: int) -> bytes:
    return struct.pack("<BI", Response.ERROR, code)


def encode_pong(value: int = PONG_READY) -> bytes:
    return struct.pack("<BI", Response.PONG, value)


def encode_string_reply(info_code: int, text: str) -> bytes:
    data = text.encode("ascii")
    return struct.pack("<BBIII", Response.REPLY, DATATYPE_STRING, DIR_GET_SYSTEM_INFO, info_code, len(data)) + data


def encode_system_status(code: int) -> bytes:
    return struct.pack("<BI", Response.SYSTEM, code)


def encode_time_reply(sequence: int, receive_us: int, transmit_us: int) -> bytes:
    return struct.pack("<BIQQ", Response.TIME_REPLY, sequence, receive_us, transmit_us)


def encode_baseband_frame(frame: BasebandFrame) -> bytes:
    iq = np.asarray(frame.iq, dtype=np.complex64)
    header = _BASEBAND_HEADER.pack(
        Response.APPDATA,
        CONTENT_BASEBAND_IQ,
        frame.frame_counter & 0xFFFFFFFF,
        iq.size,
        frame.bin_length_m,
        frame.sampling_hz,
        frame.carrier_hz,
        frame.range_offset_m,
    )
    i = np.ascontiguousarray(iq.real, dtype="<f4").tobytes()
    q = np.ascontiguousarray(iq.imag, dtype="<f4").tobytes()
    return header + i + q + _TIMESTAMP.pack(frame.timestamp_us)


def _need(payload: bytes, size: int, what: str) -> None:
    if len(payload) != size:
        raise MessageError(f"{what}: payload is {len(payload)} bytes, layout needs {size}")


def decode_baseband_frame(payload: bytes) -> BasebandFrame:
    """Parse an APPDATA baseband-IQ payload, checking its length against ``num_bins``."""
    if len(payload) < _BASEBAND_HEADER.size:
        raise MessageError(
            f"baseband frame: {len(payload)} bytes, shorter than its {_BASEBAND_HEADER.size}-byte header"
        )
    _, content, counter, bins, bin_len, fs, fc, offset = _BASEBAND_HEADER.unpack_from(payload)
    if content != CONTENT_BASEBAND_IQ:
        raise MessageError(f"appdata: content id 0x{content:08X} at byte 1 is not XTS_ID_BASEBAND_IQ")
    if bins > MAX_BINS:
        raise MessageError(f"baseband frame {counter}: num_bins {bins} at byte 9 exceeds {MAX_BINS}")
    _need(payload, _BASEBAND_HEADER.size + 8 * bins + _TIMESTAMP.size, f"baseband frame {counter} ({bins} bins)")
    i_start = _BASEBAND_HEADER.size
    i = np.frombuffer(payload, dtype="<f4", count=bins, offset=i_start)
    q = np.frombuffer(payload, dtype="<f4", count=bins, offset=i_start + 4 * bins)
    (timestamp,) = _TIMESTAMP.unpack_from(payload, i_start + 8 * bins)
    iq = (i.astype(np.float32) + 1j * q.astype(np.float32)).astype(np.complex64)
    return BasebandFrame(counter, bin_len, fs, fc, offset, iq, timestamp)


def _decode_ack(payload: bytes) -> Ack:
    if len(payload) == 1:
        return Ack()
    if len(payload) < 5:
        raise MessageError(f"ack: {len(payload)} bytes; a parameter ack needs at least 5")
    (parameter,) = struct.unpack_from("<I", payload, 1)
    if parameter == X4Parameter.FPS:
        _need(payload, 9, "fps ack")
        return Ack(parameter, struct.unpack_from("<f", payload, 5))
    if parameter == X4Parameter.FRAME_AREA:
        _need(payload, 17, "frame-area ack")
        start, end, bins = struct.unpack_from("<ffI", payload, 5)
        return Ack(parameter, (start, end), bins)
    raise MessageError(f"ack: unknown parameter id 0x{parameter:X} at byte 1")


def _decode_string_reply(payload: bytes) -> StringReply:
    if len(payload) < 14:
        raise MessageError(f"reply: {len(payload)} bytes, shorter than its 14-byte header")
    _, datatype, _content, info, length = struct.unpack_from("<BBIII", payload)
    if datatype != DATATYPE_STRING:
        raise MessageError(f"reply: datatype 0x{datatype:02X} at byte 1 is not XTS_SPRD_STRING")
    _need(payload, 14 + length, "string reply")
    return StringReply(info, payload[14:].decode("ascii", errors="replace"))


def _decode_u32_message(payload: bytes, what: str) -> int:
    _need(payload, 5, what)
    return struct.unpack_from("<I", payload, 1)[0]


def decode_device_message(payload: bytes) -> DeviceMessage:
    """Turn one CRC-valid device payload into its dataclass."""
    code = payload[0]
    if code == Response.APPDATA:
        return decode_baseband_frame(payload)
    if code == Response.ACK:
        return _decode_ack(payload)
    if code == Response.ERROR:
        return ErrorReply(_decode_u32_message(payload, "error reply"))
    if code == Response.PONG:
        return Pong(_decode_u32_message(payload, "pong"))
    if code == Response.SYSTEM:
        return SystemStatus(_decode_u32_message(payload, "system status"))
    if code == Response.REPLY:
        return _decode_string_reply(payload)
    if code == Response.TIME_REPLY:
        _need(payload, 21, "time reply")
        return TimeReply(*struct.unpack_from("<IQQ", payload, 1))
    raise MessageError(f"unknown message code 0x{code:02X} at byte 0")

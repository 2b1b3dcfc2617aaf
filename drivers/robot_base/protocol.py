"""Wire format of the robot base's Nordic-UART protocol (see PROTOCOL.md).

Every GATT write/notification carries exactly one frame::

    type:u8 | seq:u8 | payload (fixed size per type) | crc16:u16 (LE)

All integers are little-endian. The largest frame is 20 bytes so that every
message fits one ATT PDU at the default MTU of 23: some hosts (older BlueZ)
never negotiate a larger one, and the protocol must not depend on it.
"""

from __future__ import annotations

import binascii
import enum
import hashlib
import hmac
import struct
from dataclasses import dataclass
from typing import ClassVar

from rig.errors import RigError

NUS_SERVICE_UUID = "6e400001-b5a3-f393-e0a9-e50e24dcca9e"
NUS_RX_UUID = "6e400002-b5a3-f393-e0a9-e50e24dcca9e"  # write: host -> base
NUS_TX_UUID = "6e400003-b5a3-f393-e0a9-e50e24dcca9e"  # notify: base -> host

MAX_FRAME_BYTES = 20  # ATT_MTU 23 minus the 3-byte ATT header
HEADER = struct.Struct("<BB")
CRC = struct.Struct("<H")

VELOCITY_UNIT_M_S = 1e-4  # 0.1 mm/s
POSITION_UNIT_M = 1e-6  # 1 µm
ACCEL_UNIT_M_S2 = 1e-3  # 1 mm/s²
U48_MAX = (1 << 48) - 1
PAIRING_KEY_BYTES = 32
AUTH_NONCE_BYTES = 16
AUTH_MAC_BYTES = 16
AUTH_DOMAIN = b"lidar-rig-base auth v1"  # domain separation: this MAC authenticates nothing else


class MsgType(enum.IntEnum):
    """Message type byte: host->base below 0x80, base->host from 0x80."""

    SET_VELOCITY = 0x01
    MOVE_BY = 0x02
    STOP = 0x03
    HEARTBEAT = 0x04
    CLEAR_FAULTS = 0x05
    AUTH_BEGIN = 0x06
    AUTH_RESPONSE = 0x07
    SET_TRAVEL_LIMIT = 0x08
    ACK = 0x81
    NACK = 0x82
    HEARTBEAT_REPLY = 0x83
    TELEMETRY = 0x84
    AUTH_CHALLENGE = 0x85


HOST_TO_BASE = frozenset(t for t in MsgType if t < 0x80)
"""Types the base accepts; a base->host type sent to the base is ``UNKNOWN_TYPE`` (PROTOCOL.md, NACK order)."""


class NackReason(enum.IntEnum):
    """Why the base refused a frame (NACK payload byte 1)."""

    BAD_CRC = 1
    BAD_LENGTH = 2
    UNKNOWN_TYPE = 3
    LIMIT = 4  # beyond the firmware's speed/accel/travel limits
    FAULTED = 5  # a latched fault must be cleared first
    NO_HEARTBEAT = 6  # motion refused: no heartbeat within the watchdog timeout
    NOT_AUTHENTICATED = 7  # this connection has not completed the pairing challenge
    AUTH_FAILED = 8  # wrong MAC, or no challenge outstanding on this connection
    BUSY = 9  # another authenticated central holds control of the base


class Fault(enum.IntFlag):
    """Latched fault flags reported in telemetry; any of them stops the base."""

    NONE = 0
    WATCHDOG = 0x01  # heartbeats stopped: base stopped itself
    MOTOR_STALL = 0x02
    LOW_BATTERY = 0x04
    TRAVEL_LIMIT = 0x08  # firmware travel limit reached


class BaseState(enum.IntEnum):
    """What the base's motion controller is doing."""

    IDLE = 0
    VELOCITY = 1  # tracking a velocity set-point
    MOVING = 2  # executing a MOVE_BY profile
    STOPPING = 3  # decelerating after STOP, watchdog or fault
    FAULT = 4  # stopped with a latched fault


class FrameError(RigError):
    """A frame that cannot be decoded; ``reason`` is what the base NACKs with."""

    def __init__(self, message: str, reason: NackReason) -> None:
        super().__init__(message)
        self.reason = reason


# --- messages -------------------------------------------------------------------------


@dataclass(frozen=True)
class SetVelocity:
    """Track ``velocity_m_s`` (+ = toward the scene) ramping at ``accel_m_s2``."""

    velocity_m_s: float
    accel_m_s2: float
    TYPE: ClassVar[MsgType] = MsgType.SET_VELOCITY
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<hH")


@dataclass(frozen=True)
class MoveBy:
    """Travel ``distance_m`` from the current position with a trapezoidal profile."""

    distance_m: float
    speed_m_s: float
    accel_m_s2: float
    TYPE: ClassVar[MsgType] = MsgType.MOVE_BY
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<iHH")


@dataclass(frozen=True)
class Stop:
    """Decelerate to rest at the base's maximum deceleration."""

    TYPE: ClassVar[MsgType] = MsgType.STOP
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<")


@dataclass(frozen=True)
class Heartbeat:
    """Keeps the watchdog fed; ``host_time_us`` is echoed for clock estimation."""

    host_time_us: int
    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<Q")


@dataclass(frozen=True)
class ClearFaults:
    """Unlatch faults whose cause is gone (a stall that persists stays latched)."""

    TYPE: ClassVar[MsgType] = MsgType.CLEAR_FAULTS
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<")


@dataclass(frozen=True)
class AuthBegin:
    """Ask the base for this connection's pairing challenge (a fresh nonce)."""

    TYPE: ClassVar[MsgType] = MsgType.AUTH_BEGIN
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<")


@dataclass(frozen=True)
class AuthResponse:
    """Proof of the pairing key: :func:`auth_mac` over the base's nonce."""

    mac: bytes
    TYPE: ClassVar[MsgType] = MsgType.AUTH_RESPONSE
    LAYOUT: ClassVar[struct.Struct] = struct.Struct(f"<{AUTH_MAC_BYTES}s")


@dataclass(frozen=True)
class SetTravelLimit:
    """Narrow the firmware travel window to ``[low_m, high_m]`` of odometry (within ±1 m, containing the position)."""

    low_m: float
    high_m: float
    TYPE: ClassVar[MsgType] = MsgType.SET_TRAVEL_LIMIT
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<ii")


@dataclass(frozen=True)
class Ack:
    """The command with the frame's ``seq`` was accepted."""

    acked_type: int
    TYPE: ClassVar[MsgType] = MsgType.ACK
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<B")


@dataclass(frozen=True)
class Nack:
    """The command with the frame's ``seq`` was refused, and why."""

    acked_type: int
    reason: NackReason
    TYPE: ClassVar[MsgType] = MsgType.NACK
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<BB")


@dataclass(frozen=True)
class HeartbeatReply:
    """NTP-style timestamps: host send time (low 32 bits), base receive and transmit."""

    host_time_us_low32: int
    base_rx_us: int
    base_tx_us: int
    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT_REPLY
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<I6s6s")


@dataclass(frozen=True)
class Telemetry:
    """One odometry sample, stamped with the base's own clock."""

    device_time_us: int
    position_m: float  # wheel odometry since power-on, + = toward the scene
    velocity_m_s: float
    battery_pct: int
    faults: Fault
    state: BaseState
    TYPE: ClassVar[MsgType] = MsgType.TELEMETRY
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<6sihBBB")


@dataclass(frozen=True)
class AuthChallenge:
    """The base's nonce for this connection (seq = the AUTH_BEGIN's); answered by AUTH_RESPONSE."""

    nonce: bytes
    TYPE: ClassVar[MsgType] = MsgType.AUTH_CHALLENGE
    LAYOUT: ClassVar[struct.Struct] = struct.Struct(f"<{AUTH_NONCE_BYTES}s")


Message = (SetVelocity | MoveBy | Stop | Heartbeat | ClearFaults | AuthBegin | AuthResponse | SetTravelLimit | Ack | Nack
           | HeartbeatReply | Telemetry | AuthChallenge)
MESSAGE_CLASSES: dict[MsgType, type] = {
    cls.TYPE: cls
    for cls in (SetVelocity, MoveBy, Stop, Heartbeat, ClearFaults, AuthBegin, AuthResponse, SetTravelLimit, Ack, Nack,
                HeartbeatReply, Telemetry, AuthChallenge)
}


@dataclass(frozen=True)
class Frame:
    """A decoded frame: its sequence number and message."""

    seq: int
    message: Message


# --- CRC ------------------------------------------------------------------------------


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection): ``binascii.crc_hqx`` is exactly this, in C."""
    return binascii.crc_hqx(data, crc)


# --- pairing --------------------------------------------------------------------------


def auth_mac(key: bytes, nonce: bytes) -> bytes:
    """HMAC-SHA256(key, AUTH_DOMAIN || nonce) truncated to 16 bytes (128 bits: enough against online guessing)."""
    if len(key) != PAIRING_KEY_BYTES:
        raise RigError(f"robot-base pairing key is {len(key)} bytes, expected {PAIRING_KEY_BYTES}")
    return hmac.new(key, AUTH_DOMAIN + nonce, hashlib.sha256).digest()[:AUTH_MAC_BYTES]


# --- field quantisation ---------------------------------------------------------------


def _quantise(value: float, unit: float, lo: int, hi: int, field: str) -> int:
    """Round a physical value to wire units, refusing values the field cannot hold."""
    q = round(value / unit)
    if not lo <= q <= hi:
        raise RigError(f"robot-base message field {field}={value!r} does not fit the wire range [{lo * unit:g}, {hi * unit:g}]")
    return q


def _u48(value: int, field: str) -> bytes:
    if not 0 <= value <= U48_MAX:
        raise RigError(f"robot-base message field {field}={value!r} does not fit 48 bits")
    return value.to_bytes(6, "little")


def _payload_fields(msg: Message) -> tuple:
    """The message's fields as the integers its struct layout packs."""
    name = type(msg).__name__
    match msg:
        case SetVelocity():
            return (
                _quantise(msg.velocity_m_s, VELOCITY_UNIT_M_S, -32767, 32767, f"{name}.velocity_m_s"),
                _quantise(msg.accel_m_s2, ACCEL_UNIT_M_S2, 0, 65535, f"{name}.accel_m_s2"),
            )
        case MoveBy():
            return (
                _quantise(msg.distance_m, POSITION_UNIT_M, -(2**31), 2**31 - 1, f"{name}.distance_m"),
                _quantise(msg.speed_m_s, VELOCITY_UNIT_M_S, 0, 65535, f"{name}.speed_m_s"),
                _quantise(msg.accel_m_s2, ACCEL_UNIT_M_S2, 0, 65535, f"{name}.accel_m_s2"),
            )
        case Stop() | ClearFaults() | AuthBegin():
            return ()
        case AuthResponse():
            if len(msg.mac) != AUTH_MAC_BYTES:
                raise RigError(f"robot-base message field {name}.mac is {len(msg.mac)} bytes, expected {AUTH_MAC_BYTES}")
            return (bytes(msg.mac),)
        case AuthChallenge():
            if len(msg.nonce) != AUTH_NONCE_BYTES:
                raise RigError(f"robot-base message field {name}.nonce is {len(msg.nonce)} bytes, expected {AUTH_NONCE_BYTES}")
            return (bytes(msg.nonce),)
        case SetTravelLimit():
            return (
                _quantise(msg.low_m, POSITION_UNIT_M, -(2**31), 2**31 - 1, f"{name}.low_m"),
                _quantise(msg.high_m, POSITION_UNIT_M, -(2**31), 2**31 - 1, f"{name}.high_m"),
            )
        case Heartbeat():
            if not 0 <= msg.host_time_us < 2**64:
                raise RigError(f"robot-base message field {name}.host_time_us={msg.host_time_us!r} does not fit 64 bits")
            return (msg.host_time_us,)
        case Ack():
            return (int(msg.acked_type),)
        case Nack():
            return (int(msg.acked_type), int(msg.reason))
        case HeartbeatReply():
            return (
                msg.host_time_us_low32 & 0xFFFFFFFF,
                _u48(msg.base_rx_us, f"{name}.base_rx_us"),
                _u48(msg.base_tx_us, f"{name}.base_tx_us"),
            )
        case Telemetry():
            return (
                _u48(msg.device_time_us, f"{name}.device_time_us"),
                _quantise(msg.position_m, POSITION_UNIT_M, -(2**31), 2**31 - 1, f"{name}.position_m"),
                _quantise(msg.velocity_m_s, VELOCITY_UNIT_M_S, -32767, 32767, f"{name}.velocity_m_s"),
                min(max(int(msg.battery_pct), 0), 100),
                int(msg.faults),
                int(msg.state),
            )
    raise TypeError(f"not a robot-base message: {msg!r}")


def _message_from_fields(msg_type: MsgType, fields: tuple) -> Message:
    """Inverse of :func:`_payload_fields`: wire integers back to physical units."""
    match msg_type:
        case MsgType.SET_VELOCITY:
            return SetVelocity(fields[0] * VELOCITY_UNIT_M_S, fields[1] * ACCEL_UNIT_M_S2)
        case MsgType.MOVE_BY:
            return MoveBy(fields[0] * POSITION_UNIT_M, fields[1] * VELOCITY_UNIT_M_S, fields[2] * ACCEL_UNIT_M_S2)
        case MsgType.STOP:
            return Stop()
        case MsgType.CLEAR_FAULTS:
            return ClearFaults()
        case MsgType.HEARTBEAT:
            return Heartbeat(fields[0])
        case MsgType.AUTH_BEGIN:
            return AuthBegin()
        case MsgType.AUTH_RESPONSE:
            return AuthResponse(fields[0])
        case MsgType.AUTH_CHALLENGE:
            return AuthChallenge(fields[0])
        case MsgType.SET_TRAVEL_LIMIT:
            return SetTravelLimit(fields[0] * POSITION_UNIT_M, fields[1] * POSITION_UNIT_M)
        case MsgType.ACK:
            return Ack(fields[0])
        case MsgType.NACK:
            try:
                reason = NackReason(fields[1])
            except ValueError:
                raise FrameError(f"robot-base frame: unknown NACK reason {fields[1]} at byte offset 3", NackReason.BAD_LENGTH) from None
            return Nack(fields[0], reason)
        case MsgType.HEARTBEAT_REPLY:
            return HeartbeatReply(fields[0], int.from_bytes(fields[1], "little"), int.from_bytes(fields[2], "little"))
        case MsgType.TELEMETRY:
            return Telemetry(
                device_time_us=int.from_bytes(fields[0], "little"),
                position_m=fields[1] * POSITION_UNIT_M,
                velocity_m_s=fields[2] * VELOCITY_UNIT_M_S,
                battery_pct=fields[3],
                faults=Fault(fields[4] & 0xFF),
                state=_state_or_error(fields[5]),
            )


def _state_or_error(value: int) -> BaseState:
    try:
        return BaseState(value)
    except ValueError:
        raise FrameError(f"robot-base frame: unknown base state {value} at byte offset 16", NackReason.BAD_LENGTH) from None


# --- frames ---------------------------------------------------------------------------


def encode(msg: Message, seq: int) -> bytes:
    """Serialise ``msg`` with sequence number ``seq`` (taken modulo 256) and its CRC."""
    body = HEADER.pack(int(msg.TYPE), seq & 0xFF) + msg.LAYOUT.pack(*_payload_fields(msg))
    return body + CRC.pack(crc16_ccitt(body))


def frame_length(msg_type: MsgType) -> int:
    """Total on-air size of a frame of ``msg_type``."""
    return HEADER.size + MESSAGE_CLASSES[msg_type].LAYOUT.size + CRC.size


def decode(data: bytes | bytearray, accept: frozenset[MsgType] | None = None) -> Frame:
    """Parse one frame, naming the byte offset of whatever is wrong with it.

    The checks run in the order PROTOCOL.md fixes (length ≥ 4, type, length of
    that type, CRC), so the base's NACK reason is defined for every bad frame.
    ``accept`` limits the types (the base passes :data:`HOST_TO_BASE`).
    """
    data = bytes(data)
    if len(data) < HEADER.size + CRC.size:
        raise FrameError(f"robot-base frame: {len(data)} bytes, shorter than the 4-byte minimum", NackReason.BAD_LENGTH)
    try:
        msg_type = MsgType(data[0])
        if accept is not None and msg_type not in accept:
            raise ValueError(msg_type)
    except ValueError:
        raise FrameError(f"robot-base frame: unknown message type 0x{data[0]:02X} at byte offset 0", NackReason.UNKNOWN_TYPE) from None
    expected = frame_length(msg_type)
    if len(data) != expected:
        raise FrameError(
            f"robot-base frame: {msg_type.name} is {len(data)} bytes, expected {expected} (byte offset {min(len(data), expected)})",
            NackReason.BAD_LENGTH,
        )
    (crc_got,) = CRC.unpack_from(data, expected - CRC.size)
    crc_want = crc16_ccitt(data[: expected - CRC.size])
    if crc_got != crc_want:
        raise FrameError(
            f"robot-base frame: CRC 0x{crc_got:04X} at byte offset {expected - CRC.size} does not match computed 0x{crc_want:04X}",
            NackReason.BAD_CRC,
        )
    fields = MESSAGE_CLASSES[msg_type].LAYOUT.unpack_from(data, HEADER.size)
    return Frame(seq=data[1], message=_message_from_fields(msg_type, fields))


def nack_for(data: bytes | bytearray, reason: NackReason) -> tuple[int, Nack]:
    """The ``(seq, NACK)`` a base answers a bad frame with: byte 1 and byte 0 of what it got, 0 where missing."""
    return (data[1] if len(data) > 1 else 0), Nack(data[0] if data else 0, reason)

"""Robot-base wire format and firmware logic, without Bluetooth (fast, deterministic)."""

from __future__ import annotations

import binascii

import pytest

from drivers.robot_base.protocol import (
    HOST_TO_BASE,
    MAX_FRAME_BYTES,
    MESSAGE_CLASSES,
    Ack,
    AuthBegin,
    AuthChallenge,
    AuthResponse,
    BaseState,
    ClearFaults,
    Fault,
    FrameError,
    Heartbeat,
    HeartbeatReply,
    MoveBy,
    MsgType,
    Nack,
    NackReason,
    SetTravelLimit,
    SetVelocity,
    Stop,
    Telemetry,
    auth_mac,
    crc16_ccitt,
    decode,
    encode,
    frame_length,
)
from drivers.robot_base.simulator import BaseFirmware, BasePhysics, OdometryError, RobotBaseSimConfig
from drivers.sim.clock import DeviceClock
from drivers.sim.motion import CommandedBase
from rig.errors import RigError

SAMPLES = [
    SetVelocity(-0.1234, 0.5),
    MoveBy(0.25, 0.1, 0.3),
    Stop(),
    Heartbeat(2**40 + 123),
    ClearFaults(),
    AuthBegin(),
    AuthResponse(bytes(range(16))),
    SetTravelLimit(-0.25, 0.125),
    Ack(int(MsgType.MOVE_BY)),
    Nack(int(MsgType.SET_VELOCITY), NackReason.NO_HEARTBEAT),
    HeartbeatReply(0xDEADBEEF, 2**47, 2**47 + 40),
    Telemetry(2**45 + 7, -0.123456, 0.2999, 87, Fault.WATCHDOG | Fault.MOTOR_STALL, BaseState.FAULT),
    AuthChallenge(bytes(range(100, 116))),
]


def _bitwise_crc(data: bytes) -> int:
    """The CRC-16/CCITT-FALSE definition, bit by bit (what a firmware without a table computes)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = (((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)) & 0xFFFF
    return crc


@pytest.mark.parametrize("data", [b"123456789", b"", b"\x00", b"\xff" * 20, bytes(range(256))])
def test_crc_is_crc_hqx_and_the_ccitt_false_definition(data: bytes) -> None:
    assert crc16_ccitt(data) == binascii.crc_hqx(data, 0xFFFF) == _bitwise_crc(data)


def test_crc_check_value_and_its_byte_order_on_the_wire() -> None:
    assert crc16_ccitt(b"123456789") == 0x29B1
    assert encode(Stop(), seq=1) == bytes.fromhex("03017d58")  # CRC 0x587D sent low byte first (PROTOCOL.md)


def test_auth_mac_is_truncated_hmac_sha256_and_rejects_a_short_key() -> None:
    import hashlib
    import hmac

    key, nonce = bytes(range(32)), bytes(16)
    assert auth_mac(key, nonce) == hmac.new(key, b"lidar-rig-base auth v1" + nonce, hashlib.sha256).digest()[:16]
    assert auth_mac(key, nonce) != auth_mac(key, b"\x01" + bytes(15))
    with pytest.raises(RigError, match="pairing key is 31 bytes, expected 32"):
        auth_mac(bytes(31), nonce)


def test_base_to_host_types_are_unknown_to_the_base() -> None:
    for msg in SAMPLES:
        frame = encode(msg, seq=5)
        if msg.TYPE in HOST_TO_BASE:
            assert decode(frame, accept=HOST_TO_BASE).message.TYPE == msg.TYPE
        else:
            with pytest.raises(FrameError, match="unknown message type") as err:
                decode(frame, accept=HOST_TO_BASE)
            assert err.value.reason is NackReason.UNKNOWN_TYPE


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips_and_fits_one_att_pdu_at_default_mtu(msg) -> None:
    frame = encode(msg, seq=300)  # seq wraps to 300 % 256
    assert len(frame) == frame_length(msg.TYPE) <= MAX_FRAME_BYTES
    decoded = decode(frame)
    assert decoded.seq == 300 % 256
    assert type(decoded.message) is type(msg)
    for name, value in vars(msg).items():
        got = getattr(decoded.message, name)
        if isinstance(value, float):
            assert got == pytest.approx(value, abs=1e-6), name
        else:
            assert got == value, name


def test_all_types_are_covered_by_the_samples() -> None:
    assert {m.TYPE for m in SAMPLES} == set(MESSAGE_CLASSES)


def test_corrupted_byte_is_reported_as_a_crc_error_with_its_offset() -> None:
    frame = bytearray(encode(SetVelocity(0.1, 0.5), seq=1))
    frame[3] ^= 0x40
    with pytest.raises(FrameError, match=r"CRC .* at byte offset 6") as err:
        decode(frame)
    assert err.value.reason is NackReason.BAD_CRC


def test_wrong_length_and_unknown_type_are_named() -> None:
    frame = encode(Stop(), seq=1)
    with pytest.raises(FrameError, match="STOP is 5 bytes, expected 4") as err:
        decode(frame + b"\x00")
    assert err.value.reason is NackReason.BAD_LENGTH
    with pytest.raises(FrameError, match="unknown message type 0x42 at byte offset 0"):
        decode(b"\x42\x01\x00\x00")
    with pytest.raises(FrameError, match="shorter than"):
        decode(b"\x03")


def test_values_outside_the_wire_range_are_refused_not_wrapped() -> None:
    with pytest.raises(RigError, match=r"SetVelocity.velocity_m_s=5.0"):
        encode(SetVelocity(5.0, 0.5), seq=0)
    with pytest.raises(RigError, match=r"MoveBy.speed_m_s=-0.1"):
        encode(MoveBy(0.1, -0.1, 0.5), seq=0)


# --- physics and firmware, stepped with synthetic true time ---------------------------


def test_physics_respects_the_acceleration_limit_and_lands_on_a_move_goal() -> None:
    physics = BasePhysics()
    physics.move_to(0.3, speed_m_s=0.2, accel_m_s2=0.5)
    dt, velocities = 0.01, []
    for _ in range(400):
        physics.step(dt)
        velocities.append(physics.velocity_m_s)
    steps = [abs(b - a) for a, b in zip([0.0, *velocities], velocities)]
    assert max(steps) <= 0.5 * dt + 1e-12
    assert max(velocities) == pytest.approx(0.2, abs=1e-9)
    assert physics.position_m == pytest.approx(0.3, abs=2e-4)
    assert physics.at_rest


def _firmware(**overrides) -> tuple[BaseFirmware, CommandedBase]:
    motion = CommandedBase()
    config = RobotBaseSimConfig(odometry=OdometryError(scale_error=0.02, noise_per_metre=0.0, velocity_noise_m_s=0.0), **overrides)
    return BaseFirmware(config, DeviceClock(offset_s=5.0, drift_ppm=100.0), motion), motion


def _run(firmware: BaseFirmware, t0: float, t1: float, heartbeat_every_s: float | None = 0.1) -> float:
    t, next_hb = t0, t0
    while t < t1 - 1e-9:
        t = round(t + 0.01, 6)
        if heartbeat_every_s is not None and t >= next_hb:
            firmware.handle(encode(Heartbeat(int(t * 1e6)), seq=0), t)
            next_hb = t + heartbeat_every_s
        firmware.tick(t)
    return t


def test_firmware_refuses_motion_without_heartbeat_and_beyond_its_limits() -> None:
    firmware, _ = _firmware()
    [(_, reply)] = firmware.handle(encode(SetVelocity(0.1, 0.5), seq=7), 0.0)
    assert reply == Nack(int(MsgType.SET_VELOCITY), NackReason.NO_HEARTBEAT)
    firmware.handle(encode(Heartbeat(1), seq=8), 0.0)
    [(seq, reply)] = firmware.handle(encode(SetVelocity(0.6, 0.5), seq=9), 0.0)
    assert (seq, reply) == (9, Nack(int(MsgType.SET_VELOCITY), NackReason.LIMIT))
    [(_, reply)] = firmware.handle(encode(MoveBy(1.5, 0.1, 0.5), seq=10), 0.0)
    assert reply.reason is NackReason.LIMIT
    [(_, reply)] = firmware.handle(encode(SetVelocity(0.1, 0.5), seq=11), 0.0)
    assert reply == Ack(int(MsgType.SET_VELOCITY))
    [(_, reply)] = firmware.handle(b"\x01\x02\x03\x04\x05\x06\x07", 0.0)
    assert reply.reason is NackReason.BAD_LENGTH


def test_firmware_odometry_carries_the_scale_error_and_the_scene_gets_the_truth() -> None:
    firmware, motion = _firmware()
    _run(firmware, 0.0, 0.05)
    firmware.handle(encode(SetVelocity(0.2, 1.0), seq=1), 0.05)
    t = _run(firmware, 0.05, 1.05)
    # the firmware's speed loop runs on odometry: the true speed is the set-point / (1 + scale error)
    v_true, a_true = 0.2 / 1.02, 1.0 / 1.02
    assert firmware.physics.velocity_m_s == pytest.approx(v_true)
    true_z, _ = motion.position(t)
    assert true_z == pytest.approx(firmware.physics.position_m)
    assert true_z == pytest.approx(v_true * 1.0 - v_true**2 / (2 * a_true), abs=2e-3)  # ramp, then cruise
    assert firmware.odometry_m == pytest.approx(true_z * 1.02, rel=1e-9)
    _, telemetry = firmware.telemetry(t)
    assert telemetry.velocity_m_s == pytest.approx(0.2)  # odometry velocity: equals the set-point
    assert telemetry.device_time_us == round((5.0 + t * (1 + 100e-6)) * 1e6)


def test_firmware_watchdog_stops_the_base_and_latches_until_cleared() -> None:
    firmware, _ = _firmware()
    _run(firmware, 0.0, 0.05)
    firmware.handle(encode(SetVelocity(0.2, 1.0), seq=1), 0.05)
    t = _run(firmware, 0.05, 1.0)
    last_hb = firmware.log.last_heartbeat_true_s
    t = _run(firmware, t, 2.0, heartbeat_every_s=None)
    [trip] = firmware.log.watchdog_trips
    assert 0.3 <= trip - last_hb <= 0.3 + 0.011
    assert firmware.physics.at_rest and firmware.state is BaseState.FAULT
    assert firmware.faults == Fault.WATCHDOG
    firmware.handle(encode(Heartbeat(1), seq=2), t)
    [(_, reply)] = firmware.handle(encode(SetVelocity(0.1, 0.5), seq=3), t)
    assert reply.reason is NackReason.FAULTED
    firmware.handle(encode(ClearFaults(), seq=4), t)
    assert firmware.faults == Fault.NONE and firmware.state is BaseState.IDLE


def test_motor_stall_latches_while_the_wheels_are_blocked() -> None:
    firmware, _ = _firmware()
    firmware.stall(True, 0.0)
    firmware.handle(encode(ClearFaults(), seq=1), 0.0)
    assert firmware.faults == Fault.MOTOR_STALL
    firmware.stall(False, 0.0)
    firmware.handle(encode(ClearFaults(), seq=2), 0.0)
    assert firmware.faults == Fault.NONE


def _fed(firmware: BaseFirmware, t: float = 0.0) -> None:
    firmware.handle(encode(Heartbeat(1), seq=0), t)


def test_nack_order_and_the_seq_of_short_frames() -> None:
    firmware, _ = _firmware()
    cases = [
        (b"", 0, 0, NackReason.BAD_LENGTH),  # nothing to echo: seq 0, type 0
        (b"\x02", 0, 0x02, NackReason.BAD_LENGTH),
        (b"\x02\x09\x00", 9, 0x02, NackReason.BAD_LENGTH),
        (b"\x42\x07\x00\x00", 7, 0x42, NackReason.UNKNOWN_TYPE),
        (encode(Ack(1), seq=8), 8, 0x81, NackReason.UNKNOWN_TYPE),  # base->host type: unknown, not BAD_LENGTH
        (b"\x81\x08\x00", 8, 0x81, NackReason.BAD_LENGTH),  # shorter than 4 is checked first
        (encode(Stop(), seq=3) + b"\x00", 3, 0x03, NackReason.BAD_LENGTH),  # type before length before CRC
        (encode(Stop(), seq=4)[:-1] + b"\x00", 4, 0x03, NackReason.BAD_CRC),
    ]
    for data, seq, acked, reason in cases:
        assert firmware.handle(data, 0.0) == [(seq, Nack(acked, reason))], data.hex()


def test_firmware_refusal_precedence_and_move_by_zero_fields() -> None:
    firmware, _ = _firmware()
    firmware.latch_fault(Fault.MOTOR_STALL, 0.0)
    # a fault and no heartbeat: FAULTED wins
    assert firmware.handle(encode(MoveBy(0.01, 0.1, 0.5), seq=1), 0.0)[0][1].reason is NackReason.FAULTED
    firmware.handle(encode(ClearFaults(), seq=2), 0.0)
    assert firmware.handle(encode(MoveBy(0.01, 0.1, 0.5), seq=3), 0.0)[0][1].reason is NackReason.NO_HEARTBEAT
    _fed(firmware)
    [(_, reply)] = firmware.handle(encode(MoveBy(0.01, 0.0, 0.5), seq=4), 0.0)
    assert reply == Nack(int(MsgType.MOVE_BY), NackReason.LIMIT)  # speed 0 is refused, never "MOVING" forever
    [(_, reply)] = firmware.handle(encode(MoveBy(0.0, 0.1, 0.5), seq=5), 0.0)
    assert reply == Ack(int(MsgType.MOVE_BY)) and firmware.state is BaseState.IDLE  # distance 0: done at once
    [(_, reply)] = firmware.handle(encode(MoveBy(0.01, 0.1, 0.0), seq=6), 0.0)
    assert reply == Ack(int(MsgType.MOVE_BY)) and firmware.physics.accel_m_s2 == pytest.approx(1.0 / 1.02)  # 0: maximum


def test_unpaired_firmware_refuses_everything_but_the_challenge() -> None:
    key = bytes(range(32))
    firmware = BaseFirmware(RobotBaseSimConfig(), DeviceClock(), None, pairing_key=key)
    rig, stranger = object(), object()
    for msg in (Heartbeat(1), Stop(), MoveBy(0.01, 0.1, 0.5), ClearFaults()):
        [(_, reply)] = firmware.handle(encode(msg, seq=1), 0.0, stranger)
        assert reply == Nack(int(msg.TYPE), NackReason.NOT_AUTHENTICATED)
    [(_, reply)] = firmware.handle(encode(AuthResponse(bytes(16)), seq=2), 0.0, rig)
    assert reply.reason is NackReason.AUTH_FAILED  # no challenge outstanding
    [(_, challenge)] = firmware.handle(encode(AuthBegin(), seq=3), 0.0, rig)
    [(_, reply)] = firmware.handle(encode(AuthResponse(auth_mac(key, challenge.nonce)), seq=4), 0.0, rig)
    assert reply == Ack(int(MsgType.AUTH_RESPONSE)) and firmware.controller is rig
    # the stranger replays the rig's response: its nonce differs (and is consumed), so it fails
    firmware.handle(encode(AuthBegin(), seq=5), 0.0, stranger)
    [(_, reply)] = firmware.handle(encode(AuthResponse(auth_mac(key, challenge.nonce)), seq=6), 0.0, stranger)
    assert reply.reason is NackReason.AUTH_FAILED
    # even with the key, a second central does not take control while the rig holds it
    [(_, challenge2)] = firmware.handle(encode(AuthBegin(), seq=7), 0.0, stranger)
    [(_, reply)] = firmware.handle(encode(AuthResponse(auth_mac(key, challenge2.nonce)), seq=8), 0.0, stranger)
    assert reply.reason is NackReason.BUSY
    firmware.disconnected(rig)
    assert firmware.controller is None


@pytest.mark.parametrize("speed", [0.05, 0.2, 0.5])
def test_travel_limit_brakes_to_rest_at_the_bound_not_past_it(speed: float) -> None:
    firmware, _ = _firmware()
    _run(firmware, 0.0, 0.05)
    firmware.handle(encode(SetTravelLimit(-0.5, 0.2), seq=1), 0.05)
    firmware.handle(encode(SetVelocity(speed, 1.0), seq=2), 0.05)
    _run(firmware, 0.05, 0.05 + 0.2 / speed + 1.5)
    assert firmware.faults == Fault.TRAVEL_LIMIT and firmware.physics.at_rest
    assert 0.2 - 0.5e-3 <= firmware.odometry_m <= 0.2 + 1e-6  # rests at the bound: v1 overshot by v × 10 ms


def test_v1_late_braking_overshoots_and_is_a_defect() -> None:
    from drivers.robot_base.simulator import SimDefects

    firmware, _ = _firmware(defects=SimDefects(late_braking=True))
    _run(firmware, 0.0, 0.05)
    firmware.handle(encode(SetTravelLimit(-0.5, 0.2), seq=1), 0.05)
    firmware.handle(encode(SetVelocity(0.5, 1.0), seq=2), 0.05)
    _run(firmware, 0.05, 2.0)
    assert firmware.odometry_m - 0.2 > 2e-3

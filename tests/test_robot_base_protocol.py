"""Robot-base wire format and firmware logic, without Bluetooth (fast, deterministic)."""

from __future__ import annotations

import pytest

from drivers.robot_base.protocol import (
    MAX_FRAME_BYTES,
    MESSAGE_CLASSES,
    Ack,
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
    SetVelocity,
    Stop,
    Telemetry,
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
    Ack(int(MsgType.MOVE_BY)),
    Nack(int(MsgType.SET_VELOCITY), NackReason.NO_HEARTBEAT),
    HeartbeatReply(0xDEADBEEF, 2**47, 2**47 + 40),
    Telemetry(2**45 + 7, -0.123456, 0.2999, 87, Fault.WATCHDOG | Fault.MOTOR_STALL, BaseState.FAULT),
]


def test_crc_matches_the_ccitt_false_check_value() -> None:
    assert crc16_ccitt(b"123456789") == 0x29B1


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
    assert firmware.physics.velocity_m_s == pytest.approx(0.2)
    true_z, _ = motion.position(t)
    assert true_z == pytest.approx(firmware.physics.position_m)
    assert true_z == pytest.approx(0.2 * 1.0 - 0.2**2 / 2, abs=2e-3)  # 0.2 s ramp at 1 m/s²
    assert firmware.odometry_m == pytest.approx(true_z * 1.02, rel=1e-9)
    _, telemetry = firmware.telemetry(t)
    assert telemetry.velocity_m_s == pytest.approx(0.2 * 1.02)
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

"""The robot-base driver end to end: bleak's real client over a bumble GATT server.

Everything runs in one asyncio loop: ``RobotBase`` -> ``bleak.BleakClient`` ->
our bumble backend -> bumble host/controller -> LocalLink -> the simulated
base's controller/host -> GATT server -> firmware -> physics -> CommandedBase.
Every test is bounded by ``asyncio.timeout``.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import AsyncIterator, Awaitable, Callable

import pytest

from drivers.robot_base.bumble_backend import VirtualAir
from drivers.robot_base.driver import RobotBase, RobotBaseConfig
from drivers.robot_base.protocol import Fault, MoveBy, SetVelocity, Stop
from drivers.robot_base.simulator import RobotBaseSimConfig, RobotBaseSimulator
from drivers.sim.clock import DeviceClock
from drivers.sim.motion import CommandedBase
from rig.errors import RigError

pytestmark = pytest.mark.usefixtures("no_collector_pauses")

SCALE_ERROR = RobotBaseSimConfig().odometry.scale_error


def run(test: Callable[[], Awaitable[None]], timeout_s: float = 20.0) -> None:
    async def bounded() -> None:
        async with asyncio.timeout(timeout_s):
            await test()

    asyncio.run(bounded())


@contextlib.asynccontextmanager
async def rig(config: RobotBaseConfig = RobotBaseConfig(), clock: DeviceClock | None = None) -> AsyncIterator[tuple[RobotBase, RobotBaseSimulator, CommandedBase]]:
    air = VirtualAir()
    motion = CommandedBase()
    async with RobotBaseSimulator(air, motion=motion, clock=clock) as sim:
        async with RobotBase(config, backend=air.bleak_backend()) as base:
            yield base, sim, motion


async def wait_for(condition: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Poll ``condition``; returns the seconds it took."""
    start = time.monotonic()
    while not condition():
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"{what} not within {timeout_s} s")
        await asyncio.sleep(0.01)
    return time.monotonic() - start


def sent(sim: RobotBaseSimulator, kind: type) -> list:
    assert sim.firmware is not None
    return [msg for _, _, msg in sim.firmware.log.received if isinstance(msg, kind)]


def test_velocity_setpoint_moves_the_base_and_odometry_at_the_commanded_speed() -> None:
    clock = DeviceClock(offset_s=42.0, drift_ppm=30.0)

    async def body() -> None:
        # name=None: found by the Nordic UART service UUID alone
        async with rig(RobotBaseConfig(name=None), clock=clock) as (base, sim, motion):
            await base.set_velocity(0.2)
            await asyncio.sleep(0.8)  # 0.4 s ramp at 0.5 m/s², then cruise
            t1 = sim.now() - 0.05  # 50 ms back: inside the recorded history, not past its last tick
            await asyncio.sleep(0.3)
            t2 = sim.now() - 0.05
            (z1, _), (z2, _) = motion.position(t1), motion.position(t2)
            # PROTOCOL.md v2: set-points and telemetry are odometry quantities; the wheels' scale error
            # makes the true speed the set-point / (1 + scale error), and telemetry reads the set-point.
            assert (z2 - z1) / (t2 - t1) == pytest.approx(0.2 / (1 + SCALE_ERROR), rel=0.02)
            assert base.latest.telemetry.velocity_m_s == pytest.approx(0.2, abs=3e-3)
            true_now = sim.firmware.physics.position_m
            assert base.latest.position_from_start_m == pytest.approx(true_now * (1 + SCALE_ERROR), abs=0.015)
            assert base.latest.host_receive_ns <= time.monotonic_ns()

            # the NTP-style estimate against the truth: base clock minus host clock
            host_us = time.monotonic_ns() / 1000
            true_offset_us = clock.device_time(sim.now()) * 1e6 - host_us
            assert abs(base.clock_offset_us - true_offset_us) < 3000

    run(body)


def test_move_by_travels_the_odometry_distance() -> None:
    async def body() -> None:
        async with rig() as (base, sim, _motion):
            await base.move_by(0.1, 0.15)
            sample = await base.wait_until_idle(3.0)
            assert sample.position_from_start_m == pytest.approx(0.1, abs=1e-3)
            assert sim.firmware.physics.position_m == pytest.approx(0.1 / (1 + SCALE_ERROR), abs=1e-3)

    run(body)


def test_commands_beyond_speed_or_travel_limits_are_refused_and_never_sent() -> None:
    async def body() -> None:
        async with rig() as (base, sim, _motion):
            with pytest.raises(RigError, match=r"speed 0.35 m/s exceeds max_speed_m_s=0.3"):
                await base.set_velocity(0.35)
            with pytest.raises(RigError, match=r"would end at \+0.600 m from start, outside travel_limits_m"):
                await base.move_by(0.6, 0.1)
            with pytest.raises(RigError, match="acceleration 2.0"):
                await base.set_velocity(0.1, accel_m_s2=2.0)
            await asyncio.sleep(0.1)
            assert sent(sim, SetVelocity) == [] and sent(sim, MoveBy) == []
            assert sim.firmware.physics.position_m == 0.0

    run(body)


def test_travel_guard_stops_a_velocity_setpoint_inside_the_limit() -> None:
    async def body() -> None:
        async with rig(RobotBaseConfig(travel_limits_m=(-0.1, 0.1))) as (base, sim, _motion):
            await base.set_velocity(0.2)
            await wait_for(lambda: len(sent(sim, Stop)) > 0, 3.0, "guard STOP")
            await wait_for(lambda: sim.firmware.physics.at_rest, 2.0, "base at rest")
            assert 0.03 < base.latest.position_from_start_m <= 0.1

    run(body)


def test_watchdog_stops_the_base_when_the_host_stops_heartbeating() -> None:
    async def body() -> None:
        async with rig() as (base, sim, _motion):
            await base.set_velocity(0.2)
            await asyncio.sleep(0.5)
            base.heartbeat_task.cancel()  # the host "dies": no more heartbeats, no STOP
            fw = sim.firmware
            await wait_for(lambda: bool(fw.log.watchdog_trips), 1.0, "watchdog trip")
            gap = fw.log.watchdog_trips[0] - fw.log.last_heartbeat_true_s
            assert 0.3 <= gap <= 0.3 + 0.03  # documented 300 ms timeout, checked each 10 ms tick (+ loop jitter)
            braking_s = await wait_for(lambda: fw.physics.at_rest, 1.0, "base at rest")
            assert braking_s <= 0.2 / 1.0 + 0.05  # from 0.2 m/s at the 1 m/s² firmware deceleration
            await wait_for(lambda: bool(base.base_faults & Fault.WATCHDOG), 0.5, "WATCHDOG in telemetry")

    run(body)


def test_link_loss_sets_the_event_then_reconnects_with_backoff_and_telemetry_resumes() -> None:
    async def body() -> None:
        async with rig(RobotBaseConfig(backoff_initial_s=0.1, scan_timeout_s=0.3)) as (base, sim, _motion):
            replies_before = len(base.clock_samples)
            await sim.drop_link(advertise_again_after_s=0.8)  # first attempts find nothing: back-off
            await wait_for(base.disconnected.is_set, 1.0, "disconnected event")
            took = await wait_for(lambda: base.reconnect_count == 1, 6.0, "reconnect")
            assert took >= 0.7
            assert sim.connection_count == 2
            reconnected_ns = time.monotonic_ns()
            await wait_for(lambda: base.latest.host_receive_ns > reconnected_ns, 1.0, "telemetry after reconnect")
            await wait_for(lambda: len(base.clock_samples) > replies_before, 1.0, "heartbeat replies after reconnect")
            await base.move_by(0.02, 0.1)  # commands work again
            await base.wait_until_idle(2.0)

    run(body)


def test_leaving_the_context_by_exception_sends_stop() -> None:
    async def body() -> None:
        air, motion = VirtualAir(), CommandedBase()
        async with RobotBaseSimulator(air, motion=motion) as sim:
            with pytest.raises(ZeroDivisionError):
                async with RobotBase(backend=air.bleak_backend()) as base:
                    await base.set_velocity(0.1)
                    await asyncio.sleep(0.2)
                    _ = 1 / 0
            assert len(sent(sim, Stop)) == 1
            assert sim.firmware.faults == Fault.NONE  # stopped by STOP, not by the watchdog
            await wait_for(lambda: sim.firmware.physics.at_rest, 1.0, "base at rest")

    run(body)


def test_unanswered_heartbeats_latch_a_host_fault_and_stop_the_base() -> None:
    async def body() -> None:
        async with rig() as (base, sim, _motion):
            await base.set_velocity(0.1)
            sim.answer_heartbeats(False)
            await wait_for(lambda: base.fault_reason is not None, 1.0, "host fault")
            assert "no heartbeat reply" in base.fault_reason
            await wait_for(lambda: len(sent(sim, Stop)) == 1, 1.0, "STOP")
            with pytest.raises(RigError, match="fault latched"):
                await base.set_velocity(0.1)
            sim.answer_heartbeats(True)
            await base.clear_faults()
            await base.set_velocity(0.05)

    run(body)


def test_motor_stall_is_reported_and_the_next_command_fails_with_a_stop() -> None:
    async def body() -> None:
        async with rig() as (base, sim, _motion):
            await base.set_velocity(0.1)
            await asyncio.sleep(0.2)
            sim.stall_motor()
            await wait_for(lambda: bool(base.base_faults & Fault.MOTOR_STALL), 0.5, "MOTOR_STALL in telemetry")
            with pytest.raises(RigError, match="refused SetVelocity .*FAULTED"):
                await base.set_velocity(0.1)
            assert len(sent(sim, Stop)) == 1

    run(body)


@pytest.mark.hardware
@pytest.mark.skipif(os.environ.get("RIG_HARDWARE") != "1" or not os.environ.get("RIG_ROBOT_NAME"), reason="needs RIG_HARDWARE=1 and RIG_ROBOT_NAME")
def test_real_base_moves_5_cm_and_back() -> None:
    async def body() -> None:
        async with RobotBase(RobotBaseConfig(name=os.environ["RIG_ROBOT_NAME"])) as base:
            start = base.latest.position_from_start_m
            await base.move_by(0.05, 0.05)
            assert (await base.wait_until_idle(5.0)).position_from_start_m == pytest.approx(start + 0.05, abs=0.005)
            await base.move_by(-0.05, 0.05)
            await base.wait_until_idle(5.0)
            assert base.clock_offset_us is not None

    run(body, timeout_s=30.0)


# --- pairing, reboot, link loss -----------------------------------------------------


async def _raw_central(air: VirtualAir, sim: RobotBaseSimulator) -> tuple[object, object, object, list[bytes]]:
    """A second BLE central on the same air that knows the protocol but not the key: (connection, rx, tx, received)."""
    from bumble.device import Peer

    from drivers.robot_base.protocol import NUS_RX_UUID, NUS_TX_UUID

    device = air.new_device("intruder")
    await device.power_on()
    seen: asyncio.Future = asyncio.get_running_loop().create_future()
    device.on("advertisement", lambda adv: seen.done() or seen.set_result(adv.address))
    await device.start_scanning()  # connect to the address as advertised (its type matters to the controller)
    address = await seen
    await device.stop_scanning()
    connection = await device.connect(address, timeout=5.0)
    peer = Peer(connection)
    await peer.discover_services()
    for service in peer.services:
        await service.discover_characteristics()
    [rx] = peer.get_characteristics_by_uuid(UUID(NUS_RX_UUID))
    [tx] = peer.get_characteristics_by_uuid(UUID(NUS_TX_UUID))
    received: list[bytes] = []
    await tx.subscribe(lambda value: received.append(bytes(value)))
    return connection, rx, tx, received


from bumble.core import UUID  # noqa: E402


def test_an_unpaired_second_central_is_refused_gets_no_telemetry_and_the_rig_keeps_control() -> None:
    from drivers.robot_base.protocol import Heartbeat, MoveBy as Move, Nack, NackReason, decode, encode

    async def body() -> None:
        air, motion = VirtualAir(), CommandedBase()
        async with RobotBaseSimulator(air, motion=motion) as sim:
            async with RobotBase(RobotBaseConfig(), backend=air.bleak_backend()) as base:
                connection, rx, _tx, received = await _raw_central(air, sim)
                assert len(sim.device.connections) == 2
                for seq, msg in enumerate((Heartbeat(1), Move(0.05, 0.1, 0.5), Stop()), start=1):
                    await rx.write_value(encode(msg, seq), with_response=False)
                await wait_for(lambda: len(received) >= 3, 2.0, "three NACKs to the intruder")
                await asyncio.sleep(0.3)  # 6 telemetry periods: none of them may reach the intruder
                frames = [decode(f) for f in received]
                by_seq = {f.seq: f.message for f in frames}
                assert by_seq == {seq: Nack(t, NackReason.NOT_AUTHENTICATED) for seq, t in ((1, 0x04), (2, 0x02), (3, 0x03))}
                await asyncio.sleep(0.1)
                assert sim.firmware.physics.position_m == 0.0 and sim.firmware.physics.at_rest  # logged, refused, not obeyed
                # the rig, meanwhile, still drives the base and reads its telemetry
                await base.move_by(0.02, 0.1)
                sample = await base.wait_until_idle(3.0)
                assert sample.position_from_start_m == pytest.approx(0.02, abs=1e-3)
                assert len(received) == 3
                await connection.disconnect()

    run(body)


def test_a_wrong_pairing_key_is_one_clear_error_and_nothing_is_retried() -> None:
    async def body() -> None:
        air = VirtualAir()
        async with RobotBaseSimulator(air, pairing_key=b"k" * 32) as sim:
            with pytest.raises(RigError, match=r"^robot base lidar-rig-base: pairing refused \(wrong key\?\)$"):
                await RobotBase(RobotBaseConfig(pairing_key=b"w" * 32), backend=air.bleak_backend()).connect()
            assert sim.connection_count == 1  # a refusal is final: no back-off loop against the base
            # no key at all: the base stays silent, and the error says why that may be
            with pytest.raises(RigError, match="no telemetry .*is a pairing key needed"):
                await RobotBase(RobotBaseConfig(command_timeout_s=0.2), backend=air.bleak_backend(pairing_key=None)).connect()
            async with RobotBase(RobotBaseConfig(pairing_key=b"k" * 32), backend=air.bleak_backend()) as base:
                await base.move_by(0.01, 0.1)

    run(body)


def test_a_rebooted_base_sets_loss_reason_and_latches_a_fault() -> None:
    async def body() -> None:
        async with rig(RobotBaseConfig(backoff_initial_s=0.1)) as (base, sim, _motion):
            await asyncio.sleep(0.3)
            assert base.loss_reason is None
            await sim.reboot()
            await wait_for(lambda: base.loss_reason is not None, 6.0, "loss_reason")
            assert base.loss_reason.startswith("base rebooted: device clock went back 1")  # 12.5 s offset + uptime
            assert base.reconnect_count == 1 and base.fault_reason is not None
            with pytest.raises(RigError, match="base rebooted"):
                await base.move_by(0.01, 0.1)

    run(body)


def test_an_exhausted_reconnect_budget_sets_loss_reason() -> None:
    async def body() -> None:
        config = RobotBaseConfig(backoff_initial_s=0.05, backoff_max_s=0.05, scan_timeout_s=0.2, connect_attempts=2)
        async with rig(config) as (base, sim, _motion):
            await sim.drop_link(advertise_again_after_s=60.0)
            await wait_for(lambda: base.loss_reason is not None, 5.0, "loss_reason")
            assert base.loss_reason.startswith("link lost: not reconnected after 2 attempts")

    run(body)

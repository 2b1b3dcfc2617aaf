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
            assert (z2 - z1) / (t2 - t1) == pytest.approx(0.2, rel=0.02)
            assert base.latest.telemetry.velocity_m_s == pytest.approx(0.2 * (1 + SCALE_ERROR), abs=3e-3)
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

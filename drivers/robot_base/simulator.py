"""Simulated robot base: firmware + physics behind a real bumble GATT server.

Three layers, each testable on its own:

* :class:`BasePhysics` – true 1-D kinematics along the optical axis with an
  acceleration limit (velocity tracking, trapezoidal moves, braking).
* :class:`BaseFirmware` – what the ESP32 firmware does with each frame:
  limits, NACKs, the heartbeat watchdog, latched faults, wheel odometry with
  scale error and noise, telemetry, all stamped with its own drifting
  :class:`~drivers.sim.clock.DeviceClock`.
* :class:`RobotBaseSimulator` – the Nordic UART GATT service on a bumble
  device on a :class:`~drivers.robot_base.bumble_backend.VirtualAir`, the
  100 Hz physics tick and 20 Hz telemetry, a transport delay each way, and
  fault injection. Each tick writes the true position to the scene's
  :class:`~drivers.sim.motion.CommandedBase`, which moves the rendered camera.

True time is ``time.monotonic()`` since :meth:`RobotBaseSimulator.start`
unless a ``time_source`` (the scene's clock) is given.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from bumble import gatt
from bumble.core import UUID, AdvertisingData
from bumble.device import Connection, Device

from drivers.robot_base.bumble_backend import VirtualAir
from drivers.robot_base.protocol import (
    NUS_RX_UUID,
    NUS_SERVICE_UUID,
    NUS_TX_UUID,
    Ack,
    BaseState,
    ClearFaults,
    Fault,
    FrameError,
    Heartbeat,
    HeartbeatReply,
    Message,
    MoveBy,
    Nack,
    NackReason,
    SetVelocity,
    Stop,
    Telemetry,
    decode,
    encode,
)
from drivers.sim.clock import DeviceClock, TransportDelay

log = logging.getLogger(__name__)


class PositionSink(Protocol):
    """Where the base's true position goes (``drivers.sim.motion.CommandedBase``)."""

    def set_position(self, t: float, z_m: float, yaw_rad: float = 0.0) -> None: ...


@dataclass(frozen=True)
class FirmwareLimits:
    """Limits burnt into the firmware: the last line of defence behind the driver's."""

    max_speed_m_s: float = 0.5
    max_accel_m_s2: float = 1.0  # also the STOP / watchdog deceleration
    travel_limit_m: float = 1.0  # |odometry| from power-on
    watchdog_timeout_s: float = 0.3
    low_battery_pct: float = 10.0


@dataclass(frozen=True)
class OdometryError:
    """Wheel odometry versus truth: a scale error (wheel radius, slip) and per-tick noise."""

    scale_error: float = 0.01  # odometry reads 1 % long
    noise_per_metre: float = 0.002  # std of the per-tick error per metre travelled
    velocity_noise_m_s: float = 0.0005


@dataclass(frozen=True)
class RobotBaseSimConfig:
    """Everything about the simulated base that a test may want to vary."""

    name: str = "lidar-rig-base"
    limits: FirmwareLimits = FirmwareLimits()
    odometry: OdometryError = OdometryError()
    tick_hz: float = 100.0
    telemetry_hz: float = 20.0
    battery_start_pct: float = 95.0
    battery_drain_pct_per_s: float = 0.005
    advertising_interval_ms: float = 20.0  # bumble's default makes connecting take ~1 s
    processing_us: int = 40  # firmware time between receiving a heartbeat and replying
    seed: int = 0


# --- physics --------------------------------------------------------------------------


class BasePhysics:
    """True motion of the base along the optical axis (+ = toward the scene)."""

    def __init__(self) -> None:
        self.position_m = 0.0
        self.velocity_m_s = 0.0
        self.target_velocity_m_s = 0.0
        self.accel_m_s2 = 1.0
        self.goal_m: float | None = None  # set while executing a move
        self.move_speed_m_s = 0.0
        self.stalled = False

    def track_velocity(self, velocity_m_s: float, accel_m_s2: float) -> None:
        self.goal_m, self.target_velocity_m_s, self.accel_m_s2 = None, velocity_m_s, accel_m_s2

    def move_to(self, goal_m: float, speed_m_s: float, accel_m_s2: float) -> None:
        self.goal_m, self.move_speed_m_s, self.accel_m_s2 = goal_m, speed_m_s, accel_m_s2

    def brake(self, decel_m_s2: float) -> None:
        self.track_velocity(0.0, decel_m_s2)

    @property
    def at_rest(self) -> bool:
        return self.velocity_m_s == 0.0 and self.target_velocity_m_s == 0.0 and self.goal_m is None

    def step(self, dt: float) -> float:
        """Advance ``dt`` seconds; returns the true distance travelled."""
        if self.stalled:
            self.velocity_m_s, self.goal_m, self.target_velocity_m_s = 0.0, None, 0.0
            return 0.0
        desired = self._desired_velocity()
        dv = float(np.clip(desired - self.velocity_m_s, -self.accel_m_s2 * dt, self.accel_m_s2 * dt))
        v_prev, v_next = self.velocity_m_s, self.velocity_m_s + dv
        travelled = 0.5 * (v_prev + v_next) * dt
        self.position_m += travelled
        self.velocity_m_s = v_next
        self._finish_move_if_arrived(v_prev, dt)
        return travelled

    def _desired_velocity(self) -> float:
        if self.goal_m is None:
            return self.target_velocity_m_s
        remaining = self.goal_m - self.position_m
        braking_speed = math.sqrt(2 * self.accel_m_s2 * abs(remaining))
        return math.copysign(min(self.move_speed_m_s, braking_speed), remaining)

    def _finish_move_if_arrived(self, v_prev: float, dt: float) -> None:
        """Settle on the goal once within 0.2 mm, if coming to rest is within this tick's acceleration."""
        if self.goal_m is not None and abs(self.goal_m - self.position_m) < 2e-4 and abs(v_prev) <= self.accel_m_s2 * dt:
            self.position_m, self.velocity_m_s, self.goal_m, self.target_velocity_m_s = self.goal_m, 0.0, None, 0.0


# --- firmware -------------------------------------------------------------------------


@dataclass
class FirmwareLog:
    """Ground truth the tests compare the driver's view against (true times in s)."""

    received: list[tuple[float, int, Message]] = field(default_factory=list)  # (true t, seq, msg)
    rejected_frames: list[tuple[float, str]] = field(default_factory=list)
    watchdog_trips: list[float] = field(default_factory=list)
    last_heartbeat_true_s: float | None = None
    telemetry: list[tuple[float, Telemetry, float]] = field(default_factory=list)  # (true t, sent, true position)


class BaseFirmware:
    """The base's command handling, watchdog, faults and odometry, driven with true time."""

    def __init__(self, config: RobotBaseSimConfig, clock: DeviceClock, sink: PositionSink | None, start_true_s: float = 0.0) -> None:
        self.config = config
        self.clock = clock
        self.sink = sink
        self.physics = BasePhysics()
        self.faults = Fault.NONE
        self.state = BaseState.IDLE
        self.odometry_m = 0.0
        self.battery_pct = config.battery_start_pct
        self.log = FirmwareLog()
        self.answer_heartbeats = True
        self._rng = np.random.default_rng(config.seed)
        self._last_heartbeat_dev_s: float | None = None
        self._last_tick_true_s = start_true_s
        self._telemetry_seq = 0
        if sink is not None:
            sink.set_position(start_true_s, 0.0)

    def device_us(self, true_s: float) -> int:
        return max(int(round(float(self.clock.device_time(true_s)) * 1e6)), 0)

    # commands

    def handle(self, data: bytes, true_s: float) -> list[tuple[int, Message]]:
        """Process one received frame; returns ``(seq, reply)`` pairs to notify."""
        try:
            frame = decode(data)
        except FrameError as exc:
            self.log.rejected_frames.append((true_s, str(exc)))
            msg_type = data[0] if data else 0
            return [(data[1] if len(data) > 1 else 0, Nack(msg_type, exc.reason))]
        self.log.received.append((true_s, frame.seq, frame.message))
        msg = frame.message
        if isinstance(msg, Heartbeat):
            return self._on_heartbeat(frame.seq, msg, true_s)
        refusal = self._refusal(msg)
        if refusal is not None:
            return [(frame.seq, Nack(int(msg.TYPE), refusal))]
        self._apply(msg)
        return [(frame.seq, Ack(int(msg.TYPE)))]

    def _on_heartbeat(self, seq: int, msg: Heartbeat, true_s: float) -> list[tuple[int, Message]]:
        self._last_heartbeat_dev_s = float(self.clock.device_time(true_s))
        self.log.last_heartbeat_true_s = true_s
        if not self.answer_heartbeats:
            return []
        rx = self.device_us(true_s)
        return [(seq, HeartbeatReply(msg.host_time_us & 0xFFFFFFFF, rx, rx + self.config.processing_us))]

    def _heartbeat_fresh(self, true_s: float | None = None) -> bool:
        if self._last_heartbeat_dev_s is None:
            return False
        now_dev = float(self.clock.device_time(self._last_tick_true_s if true_s is None else true_s))
        return now_dev - self._last_heartbeat_dev_s <= self.config.limits.watchdog_timeout_s

    def _refusal(self, msg: Message) -> NackReason | None:
        """Why a command must be refused, or None to accept it."""
        limits = self.config.limits
        if isinstance(msg, (Stop, ClearFaults)):
            return None
        if not isinstance(msg, (SetVelocity, MoveBy)):
            return NackReason.UNKNOWN_TYPE  # base->host types sent to the base
        if self.faults:
            return NackReason.FAULTED
        if not self._heartbeat_fresh():
            return NackReason.NO_HEARTBEAT
        speed = abs(msg.velocity_m_s) if isinstance(msg, SetVelocity) else msg.speed_m_s
        if speed > limits.max_speed_m_s or msg.accel_m_s2 > limits.max_accel_m_s2:
            return NackReason.LIMIT
        if isinstance(msg, MoveBy) and abs(self.odometry_m + msg.distance_m) > limits.travel_limit_m:
            return NackReason.LIMIT
        return None

    def _apply(self, msg: Message) -> None:
        accel_default = self.config.limits.max_accel_m_s2
        match msg:
            case SetVelocity():
                self.physics.track_velocity(msg.velocity_m_s, msg.accel_m_s2 or accel_default)
                self.state = BaseState.VELOCITY if msg.velocity_m_s else BaseState.STOPPING
            case MoveBy():
                # The firmware measures the move with its wheels, so the true distance carries the odometry scale error.
                true_distance = msg.distance_m / (1 + self.config.odometry.scale_error)
                self.physics.move_to(self.physics.position_m + true_distance, msg.speed_m_s, msg.accel_m_s2 or accel_default)
                self.state = BaseState.MOVING
            case Stop():
                self.physics.brake(accel_default)
                if self.state != BaseState.FAULT:
                    self.state = BaseState.STOPPING
            case ClearFaults():
                self._clear_faults()

    def _clear_faults(self) -> None:
        keep = Fault.NONE
        if self.physics.stalled:
            keep |= Fault.MOTOR_STALL
        if self.battery_pct < self.config.limits.low_battery_pct:
            keep |= Fault.LOW_BATTERY
        self.faults = keep
        if not keep:
            self.state = BaseState.IDLE if self.physics.at_rest else BaseState.STOPPING

    def latch_fault(self, fault: Fault, true_s: float) -> None:
        """Stop with ``fault`` latched; motion is refused until ClearFaults."""
        if fault == Fault.WATCHDOG and not self.faults & Fault.WATCHDOG:
            self.log.watchdog_trips.append(true_s)
        self.faults |= fault
        self.physics.brake(self.config.limits.max_accel_m_s2)
        self.state = BaseState.FAULT

    # physics tick

    def tick(self, true_s: float) -> None:
        """Integrate motion up to ``true_s``, run the watchdog and limit checks, publish the true pose."""
        dt = true_s - self._last_tick_true_s
        if dt <= 0:
            return
        self._last_tick_true_s = true_s
        self._watchdog(true_s)
        self._travel_limit()
        travelled = self.physics.step(dt)
        self._integrate_odometry(travelled)
        self._drain_battery(dt, true_s)
        if self.state in (BaseState.STOPPING, BaseState.MOVING) and self.physics.at_rest:
            self.state = BaseState.IDLE
        if self.sink is not None:
            self.sink.set_position(true_s, self.physics.position_m)

    def _watchdog(self, true_s: float) -> None:
        moving = not self.physics.at_rest
        if moving and not self._heartbeat_fresh(true_s) and not self.faults & Fault.WATCHDOG:
            log.warning("robot-base firmware: watchdog: no heartbeat for > %.0f ms, stopping", self.config.limits.watchdog_timeout_s * 1e3)
            self.latch_fault(Fault.WATCHDOG, true_s)

    def _travel_limit(self) -> None:
        """Brake early enough to stop inside the firmware travel limit."""
        v = self.physics.velocity_m_s
        braking = v * abs(v) / (2 * self.config.limits.max_accel_m_s2)
        if abs(self.odometry_m + braking) >= self.config.limits.travel_limit_m and v * self.odometry_m > 0:
            if not self.faults & Fault.TRAVEL_LIMIT:
                self.latch_fault(Fault.TRAVEL_LIMIT, self._last_tick_true_s)

    def _integrate_odometry(self, travelled: float) -> None:
        err = self.config.odometry
        noise = self._rng.normal(0.0, err.noise_per_metre * abs(travelled)) if travelled else 0.0
        self.odometry_m += travelled * (1 + err.scale_error) + noise

    def _drain_battery(self, dt: float, true_s: float) -> None:
        self.battery_pct = max(self.battery_pct - self.config.battery_drain_pct_per_s * dt, 0.0)
        if self.battery_pct < self.config.limits.low_battery_pct and not self.faults & Fault.LOW_BATTERY:
            self.latch_fault(Fault.LOW_BATTERY, true_s)

    def telemetry(self, true_s: float) -> tuple[int, Telemetry]:
        """The next telemetry frame (seq, message), recorded with the truth it was sampled from."""
        err = self.config.odometry
        velocity = self.physics.velocity_m_s * (1 + err.scale_error)
        if velocity:
            velocity += self._rng.normal(0.0, err.velocity_noise_m_s)
        msg = Telemetry(
            device_time_us=self.device_us(true_s),
            position_m=self.odometry_m,
            velocity_m_s=velocity,
            battery_pct=int(self.battery_pct),
            faults=self.faults,
            state=self.state,
        )
        self.log.telemetry.append((true_s, msg, self.physics.position_m))
        self._telemetry_seq = (self._telemetry_seq + 1) & 0xFF
        return self._telemetry_seq, msg

    def stall(self, stalled: bool, true_s: float) -> None:
        """Fault injection: wheels blocked (True) or freed (False)."""
        self.physics.stalled = stalled
        if stalled:
            self.latch_fault(Fault.MOTOR_STALL, true_s)


# --- BLE peripheral -------------------------------------------------------------------


class RobotBaseSimulator:
    """The simulated base as a BLE peripheral on ``air``; ``async with`` starts and stops it."""

    def __init__(
        self,
        air: VirtualAir,
        config: RobotBaseSimConfig = RobotBaseSimConfig(),
        *,
        motion: PositionSink | None = None,
        clock: DeviceClock | None = None,
        uplink_delay: TransportDelay | None = None,
        downlink_delay: TransportDelay | None = None,
        time_source: Callable[[], float] | None = None,
    ) -> None:
        self.air = air
        self.config = config
        self.motion = motion
        self.clock = clock if clock is not None else DeviceClock(offset_s=12.5, drift_ppm=20.0)
        self.uplink_delay = uplink_delay if uplink_delay is not None else TransportDelay(mean_s=0.004, jitter_s=0.002, seed=config.seed)
        self.downlink_delay = downlink_delay if downlink_delay is not None else TransportDelay(mean_s=0.004, jitter_s=0.002, seed=config.seed + 1)
        self._time_source = time_source
        self._t0 = 0.0
        self.firmware: BaseFirmware | None = None
        self.device: Device | None = None
        self._tx: gatt.Characteristic | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._outbox: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
        self._inbox_ready_s = 0.0
        self._advertise = True
        self._advertising_task: asyncio.Task[None] | None = None
        self.connection_count = 0

    def now(self) -> float:
        """True scene time in seconds."""
        return self._time_source() if self._time_source is not None else time.monotonic() - self._t0

    async def __aenter__(self) -> RobotBaseSimulator:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def start(self) -> None:
        """Power on: build the GATT server, start advertising and the physics tick."""
        self._t0 = time.monotonic()
        self.firmware = BaseFirmware(self.config, self.clock, self.motion, start_true_s=self.now())
        self.device = self._build_device()
        await self.device.power_on()
        await self._start_advertising()
        self._tasks = [
            asyncio.create_task(self._physics_loop(), name="robot-base-sim-physics"),
            asyncio.create_task(self._send_loop(), name="robot-base-sim-sender"),
        ]

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks = []
        if self.device is not None:
            self._advertise = False
            for connection in list(self.device.connections.values()):
                await self._disconnect(connection)
            if self._advertising_task is not None:
                await asyncio.gather(self._advertising_task, return_exceptions=True)
            await self.device.power_off()

    def _build_device(self) -> Device:
        device = self.air.new_device(self.config.name)
        self._tx = gatt.Characteristic(NUS_TX_UUID, gatt.Characteristic.Properties.NOTIFY, gatt.Characteristic.READABLE, b"")
        rx = gatt.Characteristic(
            NUS_RX_UUID,
            gatt.Characteristic.Properties.WRITE | gatt.Characteristic.Properties.WRITE_WITHOUT_RESPONSE,
            gatt.Characteristic.WRITEABLE,
            gatt.CharacteristicValue(write=self._on_write),
        )
        device.add_service(gatt.Service(NUS_SERVICE_UUID, [rx, self._tx]))
        device.advertising_data = bytes(
            AdvertisingData(
                [
                    (AdvertisingData.COMPLETE_LOCAL_NAME, self.config.name.encode()),
                    (AdvertisingData.INCOMPLETE_LIST_OF_128_BIT_SERVICE_CLASS_UUIDS, UUID(NUS_SERVICE_UUID).to_bytes()),
                ]
            )
        )
        device.on(Device.EVENT_CONNECTION, self._on_connection)
        return device

    async def _start_advertising(self) -> None:
        assert self.device is not None
        interval = self.config.advertising_interval_ms
        await self.device.start_advertising(advertising_interval_min=interval, advertising_interval_max=interval)

    def _on_connection(self, connection: Connection) -> None:
        self.connection_count += 1
        connection.on(connection.EVENT_DISCONNECTION, lambda _reason: self._after_disconnection())

    def _after_disconnection(self) -> None:
        if self._advertise and self.device is not None and self.device.powered_on:
            self._restart_advertising()

    def _restart_advertising(self) -> None:
        """Advertise again in a tracked task, so that close() can let its HCI commands finish."""
        self._advertising_task = asyncio.get_running_loop().create_task(self._start_advertising())

    # traffic

    def _on_write(self, _connection: Connection, value: bytes) -> None:
        """RX characteristic write: deliver to the firmware after the uplink delay, in order."""
        now = self.now()
        self._inbox_ready_s = max(self._inbox_ready_s, now + self.uplink_delay.sample())
        asyncio.get_running_loop().call_later(self._inbox_ready_s - now, self._deliver, bytes(value))

    def _deliver(self, data: bytes) -> None:
        if self.firmware is None:
            return
        for seq, reply in self.firmware.handle(data, self.now()):
            self._queue(encode(reply, seq))

    def _queue(self, frame: bytes) -> None:
        self._outbox.put_nowait((self.now() + self.downlink_delay.sample(), frame))

    async def _send_loop(self) -> None:
        """Notify queued frames in order, each no earlier than its downlink delay allows."""
        assert self.device is not None and self._tx is not None
        while True:
            due_s, frame = await self._outbox.get()
            wait = due_s - self.now()
            if wait > 0:
                await asyncio.sleep(wait)
            if self.device.connections:
                try:
                    await self.device.notify_subscribers(self._tx, frame)
                except Exception as exc:  # a link dropping mid-notify must not kill the firmware
                    log.debug("robot-base sim: notify failed: %s", exc)

    async def _physics_loop(self) -> None:
        assert self.firmware is not None
        tick_s = 1.0 / self.config.tick_hz
        telemetry_every = max(int(round(self.config.tick_hz / self.config.telemetry_hz)), 1)
        n, next_tick_s = 0, self.now()
        while True:
            next_tick_s += tick_s  # absolute schedule: rates do not drift with loop latency
            await asyncio.sleep(max(next_tick_s - self.now(), 0.0))
            self.firmware.tick(self.now())
            n += 1
            if n % telemetry_every == 0 and self.device is not None and self.device.connections:
                seq, telemetry = self.firmware.telemetry(self.now())
                self._queue(encode(telemetry, seq))

    # fault injection

    async def drop_link(self, advertise_again_after_s: float = 0.0) -> None:
        """Disconnect from the peripheral side (range, power glitch); stay silent for a while."""
        assert self.device is not None
        self._advertise = False
        for connection in list(self.device.connections.values()):
            await self._disconnect(connection)
        if self.device.is_advertising:
            await self.device.stop_advertising()
        asyncio.get_running_loop().call_later(advertise_again_after_s, self._resume_advertising)

    def _resume_advertising(self) -> None:
        self._advertise = True
        if self.device is not None and not self.device.connections and not self.device.is_advertising:
            self._restart_advertising()

    async def _disconnect(self, connection: Connection) -> None:
        try:
            async with asyncio.timeout(1.0):
                await connection.disconnect()
        except Exception as exc:
            log.debug("robot-base sim: disconnect: %s", exc)

    def answer_heartbeats(self, answer: bool) -> None:
        """Fault injection: stop (or resume) replying to heartbeats; the watchdog is still fed."""
        assert self.firmware is not None
        self.firmware.answer_heartbeats = answer

    def stall_motor(self, stalled: bool = True) -> None:
        """Fault injection: block the wheels; the firmware latches MOTOR_STALL and stops."""
        assert self.firmware is not None
        self.firmware.stall(stalled, self.now())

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
  100 Hz physics tick and 20 Hz telemetry, a transport delay each way,
  per-connection pairing (only the authenticated central is answered with
  telemetry and may command), fault injection, a reboot, and deliberate
  protocol defects (:class:`SimDefects`) that ``rig check base`` must catch. Each tick writes the true position to the scene's
  :class:`~drivers.sim.motion.CommandedBase`, which moves the rendered camera.

True time is ``time.monotonic()`` since :meth:`RobotBaseSimulator.start`
unless a ``time_source`` (the scene's clock) is given.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import math
import secrets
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
    AUTH_NONCE_BYTES,
    HOST_TO_BASE,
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
    Message,
    MoveBy,
    MsgType,
    Nack,
    NackReason,
    SetTravelLimit,
    SetVelocity,
    Stop,
    Telemetry,
    auth_mac,
    decode,
    encode,
    nack_for,
)
from drivers.sim.clock import DeviceClock, TransportDelay

log = logging.getLogger(__name__)

SIM_PAIRING_KEY = bytes(range(0x40, 0x60))
"""The simulated base's default 32-byte pairing key (``VirtualAir.bleak_backend()`` offers it to the driver).
Public on purpose: it protects nothing but a simulator; a real base's key is per rig and secret."""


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
class SimDefects:
    """Deliberate departures from PROTOCOL.md, one per conformance clause, to show ``rig check base`` catches each.

    The default is a conforming base. (A wrong telemetry rate needs no field
    here: set ``RobotBaseSimConfig.telemetry_hz``.)
    """

    watchdog_extra_s: float = 0.0  # the watchdog trips this much later than its 300 ms
    unknown_type_as_bad_length: bool = False  # base->host types sent to the base NACKed BAD_LENGTH (v1's bug)
    clock_step_back_us: int = 0  # the device clock steps back once by this much ...
    clock_step_back_after_heartbeats: int = 5  # ... when this many heartbeats have been obeyed
    ack_delay_s: float = 0.0  # ACK/NACK notified this much later
    late_braking: bool = False  # v1's travel-limit braking: starts a tick late, overshoots by v·10 ms to v·20 ms
    accept_unauthenticated: bool = False  # any central may command and gets telemetry
    ignore_speed_limit: bool = False  # speeds beyond the firmware's 0.5 m/s are accepted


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
    max_connections: int = 2  # it keeps advertising while below this, so a second central can connect
    boot_s: float = 0.3  # silence of a reboot before it advertises again
    seed: int = 0
    defects: SimDefects = SimDefects()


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
        start_m = self.position_m
        self.position_m += 0.5 * (v_prev + v_next) * dt
        self.velocity_m_s = v_next
        self._finish_move_if_arrived(v_prev, dt)
        return self.position_m - start_m  # the settling step included: odometry sees it too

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

    def __init__(
        self,
        config: RobotBaseSimConfig,
        clock: DeviceClock,
        sink: PositionSink | None,
        start_true_s: float = 0.0,
        *,
        pairing_key: bytes | None = None,
        physics: BasePhysics | None = None,
    ) -> None:
        """``pairing_key=None`` is bench firmware that needs no pairing (the frame-level unit tests);
        :class:`RobotBaseSimulator` always passes a key. ``physics`` carries the true pose across a reboot."""
        self.config = config
        self.defects = config.defects
        self.clock = clock
        self.sink = sink
        self.pairing_key = pairing_key
        self.physics = physics if physics is not None else BasePhysics()
        self.physics.track_velocity(0.0, config.limits.max_accel_m_s2)
        self.physics.velocity_m_s = 0.0  # a (re)booting base starts with its motors off
        self.travel_window_m = (-config.limits.travel_limit_m, config.limits.travel_limit_m)
        self.controller: object | None = None  # the authenticated connection
        self._nonces: dict[object, bytes] = {}
        self._start_true_s = start_true_s
        self._heartbeats = 0
        self._stepped_back_s = 0.0
        self._epoch_dev_s = float(clock.device_time(start_true_s)) if physics is not None else 0.0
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
            sink.set_position(start_true_s, self.physics.position_m)

    @property
    def _scale(self) -> float:
        """True distance × this = odometry distance: the firmware's loops run on odometry."""
        return 1.0 + self.config.odometry.scale_error

    def device_s(self, true_s: float) -> float:
        """The device clock: time since boot plus the crystal's offset and drift (and an injected step back)."""
        return float(self.clock.device_time(true_s)) - self._epoch_dev_s - self._stepped_back_s

    def device_us(self, true_s: float) -> int:
        return max(int(round(self.device_s(true_s) * 1e6)), 0)

    # pairing

    def may_command(self, conn: object) -> bool:
        """Whether frames from ``conn`` are obeyed (and it gets telemetry)."""
        return self.pairing_key is None or self.defects.accept_unauthenticated or (conn is not None and conn == self.controller)

    def disconnected(self, conn: object) -> None:
        """The link to ``conn`` closed: forget its nonce; control is free again."""
        self._nonces.pop(conn, None)
        if conn is not None and conn == self.controller:
            self.controller = None

    def _on_auth_begin(self, seq: int, conn: object) -> list[tuple[int, Message]]:
        nonce = secrets.token_bytes(AUTH_NONCE_BYTES)  # fresh per request: a recorded response never fits again
        self._nonces[conn] = nonce
        return [(seq, AuthChallenge(nonce))]

    def _on_auth_response(self, seq: int, msg: AuthResponse, conn: object) -> list[tuple[int, Message]]:
        nonce = self._nonces.pop(conn, None)  # consumed by the first answer, right or wrong
        kind = int(MsgType.AUTH_RESPONSE)
        if self.pairing_key is None:
            return [(seq, Ack(kind))]
        if nonce is None or not hmac.compare_digest(msg.mac, auth_mac(self.pairing_key, nonce)):
            return [(seq, Nack(kind, NackReason.AUTH_FAILED))]
        if self.controller is not None and self.controller != conn:
            return [(seq, Nack(kind, NackReason.BUSY))]
        self.controller = conn
        return [(seq, Ack(kind))]

    # commands

    def handle(self, data: bytes, true_s: float, conn: object = None) -> list[tuple[int, Message]]:
        """Process one frame received from connection ``conn``; returns ``(seq, reply)`` pairs to notify it.

        The checks run in PROTOCOL.md's order: frame (length ≥ 4, type, length,
        CRC), then pairing, then the command's own refusals.
        """
        try:
            frame = decode(data, accept=HOST_TO_BASE)
        except FrameError as exc:
            self.log.rejected_frames.append((true_s, str(exc)))
            reason = exc.reason
            if self.defects.unknown_type_as_bad_length and reason is NackReason.UNKNOWN_TYPE and data[0] in set(MsgType):
                reason = NackReason.BAD_LENGTH
            return [nack_for(data, reason)]
        self.log.received.append((true_s, frame.seq, frame.message))
        msg = frame.message
        if isinstance(msg, AuthBegin):
            return self._on_auth_begin(frame.seq, conn)
        if isinstance(msg, AuthResponse):
            return self._on_auth_response(frame.seq, msg, conn)
        if not self.may_command(conn):
            return [(frame.seq, Nack(int(msg.TYPE), NackReason.NOT_AUTHENTICATED))]
        if isinstance(msg, Heartbeat):
            return self._on_heartbeat(frame.seq, msg, true_s)
        refusal = self._refusal(msg)
        if refusal is not None:
            return [(frame.seq, Nack(int(msg.TYPE), refusal))]
        self._apply(msg)
        return [(frame.seq, Ack(int(msg.TYPE)))]

    def _on_heartbeat(self, seq: int, msg: Heartbeat, true_s: float) -> list[tuple[int, Message]]:
        self._heartbeats += 1
        if self.defects.clock_step_back_us and self._heartbeats == self.defects.clock_step_back_after_heartbeats:
            self._stepped_back_s = self.defects.clock_step_back_us * 1e-6
        self._last_heartbeat_dev_s = self.device_s(true_s)
        self.log.last_heartbeat_true_s = true_s
        if not self.answer_heartbeats:
            return []
        rx = self.device_us(true_s)
        return [(seq, HeartbeatReply(msg.host_time_us & 0xFFFFFFFF, rx, rx + self.config.processing_us))]

    def _heartbeat_fresh(self, true_s: float | None = None) -> bool:
        if self._last_heartbeat_dev_s is None:
            return False
        now_dev = self.device_s(self._last_tick_true_s if true_s is None else true_s)
        return now_dev - self._last_heartbeat_dev_s <= self.config.limits.watchdog_timeout_s

    def _refusal(self, msg: Message) -> NackReason | None:
        """Why a command must be refused, or None to accept it (PROTOCOL.md: FAULTED, then NO_HEARTBEAT, then LIMIT)."""
        limits = self.config.limits
        if isinstance(msg, (Stop, ClearFaults)):
            return None
        if isinstance(msg, SetTravelLimit):
            lo, hi = msg.low_m, msg.high_m
            inside = -limits.travel_limit_m <= lo <= self.odometry_m <= hi <= limits.travel_limit_m and lo < hi
            return None if inside else NackReason.LIMIT
        if not isinstance(msg, (SetVelocity, MoveBy)):
            return NackReason.UNKNOWN_TYPE
        if self.faults:
            return NackReason.FAULTED
        if not self._heartbeat_fresh():
            return NackReason.NO_HEARTBEAT
        speed = abs(msg.velocity_m_s) if isinstance(msg, SetVelocity) else msg.speed_m_s
        if speed > limits.max_speed_m_s + 1e-9 and not self.defects.ignore_speed_limit:
            return NackReason.LIMIT
        if msg.accel_m_s2 > limits.max_accel_m_s2 + 1e-9:
            return NackReason.LIMIT
        if isinstance(msg, MoveBy):
            lo, hi = self.travel_window_m
            if msg.speed_m_s <= 0 or not lo <= self.odometry_m + msg.distance_m <= hi:
                return NackReason.LIMIT
        return None

    def _apply(self, msg: Message) -> None:
        """Obey an accepted command; speeds, accelerations and distances are odometry quantities."""
        accel_default = self.config.limits.max_accel_m_s2
        k = self._scale
        match msg:
            case SetVelocity():
                self.physics.track_velocity(msg.velocity_m_s / k, (msg.accel_m_s2 or accel_default) / k)
                if msg.velocity_m_s:
                    self.state = BaseState.VELOCITY
                elif self.state != BaseState.FAULT:
                    self.state = BaseState.IDLE if self.physics.at_rest else BaseState.STOPPING
            case MoveBy():
                if msg.distance_m == 0.0 and self.physics.at_rest:
                    return  # nothing to do: ACKed, stays IDLE
                self.physics.move_to(self.physics.position_m + msg.distance_m / k, msg.speed_m_s / k, (msg.accel_m_s2 or accel_default) / k)
                self.state = BaseState.MOVING
            case Stop():
                self.physics.brake(accel_default / k)
                if self.state != BaseState.FAULT:
                    self.state = BaseState.IDLE if self.physics.at_rest else BaseState.STOPPING
            case ClearFaults():
                self._clear_faults()
            case SetTravelLimit():
                self.travel_window_m = (msg.low_m, msg.high_m)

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
        self.physics.brake(self.config.limits.max_accel_m_s2 / self._scale)
        self.state = BaseState.FAULT

    # physics tick

    def tick(self, true_s: float) -> None:
        """Integrate motion up to ``true_s`` in control ticks of at most 1/tick_hz, so that a late
        event loop changes nothing but the latency: the watchdog and the travel limit act at the
        simulated time they are due, as the firmware's timer interrupt would."""
        tick_s = 1.0 / self.config.tick_hz
        while true_s - self._last_tick_true_s > 1e-9:
            self._control_tick(min(self._last_tick_true_s + tick_s, true_s))

    def _control_tick(self, true_s: float) -> None:
        dt = true_s - self._last_tick_true_s
        self._last_tick_true_s = true_s
        self._watchdog(true_s)
        self._travel_limit(dt)
        travelled = self.physics.step(dt)
        self._integrate_odometry(travelled)
        self._drain_battery(dt, true_s)
        if self.state in (BaseState.STOPPING, BaseState.MOVING) and self.physics.at_rest:
            self.state = BaseState.IDLE
        if self.sink is not None:
            self.sink.set_position(true_s, self.physics.position_m)

    def _watchdog(self, true_s: float) -> None:
        """Trip when not at rest (a velocity set-point, an unfinished move, or wheels turning) and the
        last heartbeat is older than the timeout."""
        if self.physics.at_rest or self.faults & Fault.WATCHDOG:
            return
        timeout = self.config.limits.watchdog_timeout_s + self.defects.watchdog_extra_s
        last = self._last_heartbeat_dev_s
        if last is None or self.device_s(true_s) - last > timeout:
            log.warning("robot-base firmware: watchdog: no heartbeat for > %.0f ms, stopping", timeout * 1e3)
            self.latch_fault(Fault.WATCHDOG, true_s)

    def _travel_limit(self, dt: float) -> None:
        """Come to rest *at* the travel window's bound, never past it.

        Rule (PROTOCOL.md): in each control tick the firmware adds to its
        odometry the distance of one more tick at the present speed plus the
        braking distance at the maximum deceleration; if that reaches the bound
        ahead, it latches TRAVEL_LIMIT and follows a braking profile that ends
        on the bound.
        """
        v_true = self.physics.velocity_m_s
        if v_true == 0.0 or self.faults & Fault.TRAVEL_LIMIT:
            return
        v = v_true * self._scale  # odometry speed
        a = self.config.limits.max_accel_m_s2
        lo, hi = self.travel_window_m
        ahead = hi - self.odometry_m if v > 0 else self.odometry_m - lo
        if self.defects.late_braking:  # v1: decides on the odometry of the tick before, no look-ahead, plain braking
            if v * v / (2 * a) >= ahead + abs(v) * dt:
                self.latch_fault(Fault.TRAVEL_LIMIT, self._last_tick_true_s)
            return
        if abs(v) * dt + v * v / (2 * a) >= ahead:
            self.latch_fault(Fault.TRAVEL_LIMIT, self._last_tick_true_s)
            goal_true = self.physics.position_m + math.copysign(max(ahead, 0.0), v) / self._scale
            self.physics.move_to(goal_true, abs(v_true), a / self._scale)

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
        velocity = self.physics.velocity_m_s * self._scale  # odometry velocity: d(position)/dt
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
        pairing_key: bytes = SIM_PAIRING_KEY,
    ) -> None:
        """``pairing_key``: the 32-byte key of the rig this base is paired with (default :data:`SIM_PAIRING_KEY`)."""
        if len(pairing_key) != 32:
            raise ValueError(f"RobotBaseSimulator pairing_key is {len(pairing_key)} bytes, expected 32")
        self.air = air
        self.config = config
        self.pairing_key = pairing_key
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
        self._outbox: asyncio.Queue[tuple[float, Connection | None, bytes]] = asyncio.Queue()  # None: the controller
        self._inbox_ready_s = 0.0
        self._advertise = True
        self._advertising_task: asyncio.Task[None] | None = None
        self.connection_count = 0
        self.reboots = 0
        self.on_telemetry: Callable[[float, Telemetry], None] | None = None
        """Called (on the event loop) with each telemetry frame's true sampling time and content: the truth channel."""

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
        self.firmware = BaseFirmware(self.config, self.clock, self.motion, start_true_s=self.now(), pairing_key=self.pairing_key)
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
        connection.on(connection.EVENT_DISCONNECTION, lambda _reason: self._after_disconnection(connection))
        # Legacy advertising stops on connect; a base that takes several centrals advertises on.
        if self._advertise and self.device is not None and len(self.device.connections) < self.config.max_connections:
            self._restart_advertising()

    def _after_disconnection(self, connection: Connection) -> None:
        if self.firmware is not None:
            self.firmware.disconnected(connection)
        if self._advertise and self.device is not None and self.device.powered_on and not self.device.is_advertising:
            self._restart_advertising()

    def _restart_advertising(self) -> None:
        """Advertise again in a tracked task, so that close() can let its HCI commands finish."""
        self._advertising_task = asyncio.get_running_loop().create_task(self._start_advertising())

    # traffic

    def _on_write(self, connection: Connection, value: bytes) -> None:
        """RX characteristic write: deliver to the firmware after the uplink delay, in order."""
        now = self.now()
        # strictly later than the previous frame: asyncio does not order timers that are due at the same instant
        self._inbox_ready_s = max(self._inbox_ready_s + 1e-6, now + self.uplink_delay.sample())
        asyncio.get_running_loop().call_later(self._inbox_ready_s - now, self._deliver, connection, bytes(value))

    def _deliver(self, connection: Connection, data: bytes) -> None:
        firmware = self.firmware
        if firmware is None or self.device is None or connection not in self.device.connections.values():
            return  # the link closed (or the base rebooted) while the frame was in flight
        late = self.config.defects.ack_delay_s
        for seq, reply in firmware.handle(data, self.now(), connection):
            frame = encode(reply, seq)
            if late and isinstance(reply, (Ack, Nack)):
                asyncio.get_running_loop().call_later(late, self._queue, frame, connection)
            else:
                self._queue(frame, connection)

    def _queue(self, frame: bytes, connection: Connection | None = None) -> None:
        """Send ``frame`` to ``connection`` (None: telemetry, to every connection the firmware obeys)."""
        self._outbox.put_nowait((self.now() + self.downlink_delay.sample(), connection, frame))

    async def _send_loop(self) -> None:
        """Notify queued frames in order, each no earlier than its downlink delay allows."""
        assert self.device is not None and self._tx is not None
        while True:
            due_s, connection, frame = await self._outbox.get()
            wait = due_s - self.now()
            if wait > 0:
                await asyncio.sleep(wait)
            firmware = self.firmware
            live = list(self.device.connections.values())
            if connection is not None:
                targets = [connection] if connection in live else []
            else:
                targets = [c for c in live if firmware is not None and firmware.may_command(c)]
            for target in targets:
                try:
                    await self.device.notify_subscriber(target, self._tx, frame)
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
            firmware = self.firmware
            firmware.tick(self.now())
            n += 1
            if n % telemetry_every == 0 and self.device is not None and self.device.connections:
                true_s = self.now()
                seq, telemetry = firmware.telemetry(true_s)
                self._queue(encode(telemetry, seq))
                if self.on_telemetry is not None:
                    self.on_telemetry(true_s, telemetry)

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

    async def reboot(self) -> None:
        """Simulate a firmware reset (brown-out, watchdog reset): the link drops, the motors stop, the
        device clock restarts from 0, odometry restarts from 0 and faults clear; the true pose stays.
        It advertises again after ``config.boot_s``."""
        assert self.firmware is not None and self.device is not None
        old = self.firmware
        await self.drop_link(advertise_again_after_s=self.config.boot_s)
        self.firmware = BaseFirmware(
            self.config, self.clock, self.motion, start_true_s=self.now(), pairing_key=self.pairing_key, physics=old.physics
        )
        self.firmware.battery_pct = old.battery_pct
        self.reboots += 1

    def answer_heartbeats(self, answer: bool) -> None:
        """Fault injection: stop (or resume) replying to heartbeats; the watchdog is still fed."""
        assert self.firmware is not None
        self.firmware.answer_heartbeats = answer

    def stall_motor(self, stalled: bool = True) -> None:
        """Fault injection: block the wheels; the firmware latches MOTOR_STALL and stops."""
        assert self.firmware is not None
        self.firmware.stall(stalled, self.now())

"""Host-side driver for the four-wheeled robot base over Bluetooth LE (bleak).

The base carries people's equipment, so the driver is defensive by design:
speed, acceleration and travel limits are checked *before* anything is sent;
any failed command is followed by a stop; a heartbeat task feeds the base's
watchdog (the base stops itself if the host goes silent, because the host
cannot send STOP over a lost link); a lost link is re-established with
back-off and notifications are re-subscribed; leaving the ``async with``
block, normally or by exception, sends STOP.

Only the rig the base is paired with may drive it: with
``RobotBaseConfig.pairing_key`` the driver answers the base's challenge right
after every connect (PROTOCOL.md, Pairing). A base that rebooted (its clock
went back) or a link that could not be re-established sets
:attr:`RobotBase.loss_reason`, which a recorder treats as the end of a trial.

``backend=None`` uses the platform's bleak backend (the lab);
``VirtualAir.bleak_backend()`` from :mod:`drivers.robot_base.bumble_backend`
runs the same code against the simulator.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from dataclasses import dataclass, field
from types import TracebackType

from bleak import BleakClient, BleakScanner
from bleak.backends.client import BaseBleakClient
from bleak.backends.device import BLEDevice
from bleak.backends.scanner import AdvertisementData, BaseBleakScanner
from bleak.exc import BleakError

from drivers.robot_base.protocol import (
    NUS_RX_UUID,
    NUS_SERVICE_UUID,
    NUS_TX_UUID,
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
    Nack,
    NackReason,
    SetVelocity,
    Stop,
    Telemetry,
    auth_mac,
    decode,
    encode,
)
from rig.clock.samples import ProbeSample, probe_offset_s, probe_round_trip_s
from rig.errors import RigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BleakBackendClasses:
    """The pair of bleak backend classes to use instead of the platform's."""

    client: type[BaseBleakClient]
    scanner: type[BaseBleakScanner]
    pairing_key: bytes | None = None
    """Key of the bases this backend reaches, used when ``RobotBaseConfig.pairing_key`` is None
    (the simulated air offers its simulators' key, so callers that build both need not pass it)."""


class PairingRefused(RigError):
    """The base refused this rig's pairing answer: retrying with the same key cannot help."""


REBOOT_CLOCK_TOLERANCE_S = 1.0
"""A telemetry device time this far behind the previous frame's means the base rebooted: the base's u48 µs
clock never wraps in practice (8.9 years) and never steps back while powered, and both stamps are the base's,
so a busy host cannot fake it."""
REBOOT_PREDICTION_TOLERANCE_S = 10.0
"""... or this far behind where the clock estimate predicts it (host arrival + offset): catches a reboot hidden by
a reconnect that took longer than the base had been up; generous, since a stalled host loop delays arrivals."""


@dataclass(frozen=True)
class RobotBaseConfig:
    """Where to find the base and the host-side safety envelope.

    The driver's limits are tighter than the firmware's (0.5 m/s, 1 m/s², ±1 m;
    see PROTOCOL.md): the firmware limits are the last line of defence.
    """

    name: str | None = "lidar-rig-base"  # advertised local name; None: first base with the NUS service
    address: str | None = None  # overrides ``name`` when given
    max_speed_m_s: float = 0.30
    max_accel_m_s2: float = 0.5
    travel_limits_m: tuple[float, float] = (-0.5, 0.5)  # from the position at first connect
    base_stop_decel_m_s2: float = 1.0  # deceleration the firmware uses for STOP
    guard_latency_s: float = 0.15  # telemetry period + link latency, allowed for by the travel guard
    heartbeat_period_s: float = 0.1
    heartbeat_reply_timeout_s: float = 0.3  # host declares the link unhealthy after this silence
    command_timeout_s: float = 0.5  # wait for ACK/NACK
    scan_timeout_s: float = 5.0
    connect_timeout_s: float = 5.0
    connect_attempts: int = 6
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 2.0
    telemetry_queue_size: int = 256
    pairing_key: bytes | None = field(default=None, repr=False)
    """This rig's 32-byte key (PROTOCOL.md, Pairing); None: the backend's key, or no pairing attempted."""

    def __post_init__(self) -> None:
        if self.pairing_key is not None and len(self.pairing_key) != 32:
            raise RigError(f"RobotBaseConfig.pairing_key is {len(self.pairing_key)} bytes, expected 32")
        lo, hi = self.travel_limits_m
        if not lo <= 0.0 <= hi:
            raise RigError(f"RobotBaseConfig.travel_limits_m={self.travel_limits_m} must contain 0 (the start position)")
        for field in ("max_speed_m_s", "max_accel_m_s2", "base_stop_decel_m_s2", "heartbeat_period_s", "command_timeout_s"):
            if getattr(self, field) <= 0:
                raise RigError(f"RobotBaseConfig.{field}={getattr(self, field)} must be > 0")
        if self.heartbeat_reply_timeout_s <= self.heartbeat_period_s:
            raise RigError("RobotBaseConfig.heartbeat_reply_timeout_s must exceed heartbeat_period_s")


@dataclass(frozen=True)
class TelemetrySample:
    """A telemetry frame with the host's receive time and the start-relative position."""

    telemetry: Telemetry
    host_receive_ns: int  # time.monotonic_ns() when the notification arrived
    position_from_start_m: float


class RobotBase:
    """Async driver for the base: ``async with RobotBase(config) as base: await base.move_by(0.2, 0.1)``."""

    def __init__(self, config: RobotBaseConfig = RobotBaseConfig(), *, backend: BleakBackendClasses | None = None) -> None:
        self.config = config
        self.backend = backend
        self.disconnected = asyncio.Event()  # set by bleak's disconnect callback
        self.telemetry: asyncio.Queue[TelemetrySample] = asyncio.Queue(config.telemetry_queue_size)
        self.latest: TelemetrySample | None = None
        self.clock_samples: collections.deque[ProbeSample] = collections.deque(maxlen=64)
        """Raw heartbeat exchanges in seconds (host: ``time.monotonic``; base: its clock); newest last."""
        self.heartbeat_task: asyncio.Task[None] | None = None
        self.reconnect_count = 0
        self.fault_reason: str | None = None  # host-side latched fault; cleared by clear_faults()
        self.loss_reason: str | None = None
        """Set, and never cleared, when the trial's base is gone: it rebooted, or the link could not be re-made."""
        self.bad_frames = 0
        self._client: BleakClient | None = None
        self._supervisor: asyncio.Task[None] | None = None
        self._pending: dict[int, tuple[type, asyncio.Future[Message]]] = {}  # seq -> (command class, reply)
        self._heartbeats_sent: dict[int, int] = {}  # seq -> host send time (µs)
        self._last_reply_us: int | None = None
        self._seq = 0
        self._origin_m: float | None = None
        self._first_telemetry = asyncio.Event()
        self._first_reply = asyncio.Event()  # a heartbeat came back: the base's watchdog is fed, motion may start
        self._guard_tripped = False
        self._closing = False
        self._link_error: str | None = None

    # --- lifecycle ------------------------------------------------------------------

    async def __aenter__(self) -> RobotBase:
        await self.connect()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        await self.close()

    async def connect(self) -> None:
        """Find, connect and pair, then wait for telemetry to fix the start position and for a heartbeat reply."""
        self._closing = False
        await self._connect_with_backoff()
        self._start_heartbeat()
        self._supervisor = asyncio.create_task(self._supervise(), name="robot-base-supervisor")
        try:
            async with asyncio.timeout(self.config.command_timeout_s * 4):
                await self._first_telemetry.wait()
                await self._first_reply.wait()  # else a command sent at once could beat the first heartbeat (NO_HEARTBEAT)
        except TimeoutError:
            await self.close()
            what = "heartbeat reply" if self._first_telemetry.is_set() else "telemetry"
            hint = "" if self._pairing_key() else " (a paired base sends telemetry only after pairing: is a pairing key needed?)"
            raise RigError(f"robot base {self._target()}: connected but no {what} within {self.config.command_timeout_s * 4} s{hint}") from None

    async def close(self) -> None:
        """Stop the base, stop heartbeating and disconnect; safe to call twice."""
        self._closing = True
        for task in (self._supervisor,):
            if task is not None:
                task.cancel()
        if self._client is not None and self._client.is_connected:
            await self._stop_quietly()
        await self._cancel_heartbeat()
        client, self._client = self._client, None
        if client is not None:
            try:
                async with asyncio.timeout(self.config.connect_timeout_s):
                    await client.disconnect()
            except (BleakError, TimeoutError) as exc:
                log.warning("robot base: disconnect failed: %s", exc)
        self._fail_pending("driver closed")

    def _target(self) -> str:
        return self.config.address or self.config.name or f"with service {NUS_SERVICE_UUID}"

    @property
    def address(self) -> str | None:
        """The BLE address of the base this driver is connected to (None while not connected)."""
        return self._client.address if self._client is not None else None

    async def _find_device(self) -> BLEDevice:
        """Scan by address, name or the NUS service UUID, using the same backend as the client."""
        wanted_address = self.config.address.upper() if self.config.address else None

        def matches(device: BLEDevice, adv: AdvertisementData) -> bool:
            if wanted_address is not None:
                return device.address.upper() == wanted_address
            if self.config.name is not None:
                return self.config.name in (adv.local_name, device.name)
            return NUS_SERVICE_UUID in adv.service_uuids

        device = await BleakScanner.find_device_by_filter(
            matches,
            timeout=self.config.scan_timeout_s,
            service_uuids=None if wanted_address else [NUS_SERVICE_UUID],
            backend=self.backend.scanner if self.backend else None,
        )
        if device is None:
            raise RigError(f"robot base {self._target()}: not found within {self.config.scan_timeout_s} s of scanning")
        return device

    async def _connect_once(self) -> BleakClient:
        """One attempt with a fresh BleakClient (bleak clients are not reusable after failure)."""
        device = await self._find_device()
        client = BleakClient(
            device,
            disconnected_callback=self._on_disconnect,
            timeout=self.config.connect_timeout_s,
            backend=self.backend.client if self.backend else None,
        )
        try:
            async with asyncio.timeout(self.config.connect_timeout_s * 2):
                await client.connect()
                await client.start_notify(NUS_TX_UUID, self._on_notification)
            await self._authenticate(client)
        except BaseException:
            if client.is_connected:
                await client.disconnect()
            raise
        return client

    def _pairing_key(self) -> bytes | None:
        if self.config.pairing_key is not None:
            return self.config.pairing_key
        return self.backend.pairing_key if self.backend is not None else None

    async def _authenticate(self, client: BleakClient) -> None:
        """Answer this connection's challenge (PROTOCOL.md, Pairing); no key: nothing is attempted."""
        key = self._pairing_key()
        if key is None:
            return
        _, challenge = await self._request(client, AuthBegin())
        if not isinstance(challenge, AuthChallenge):
            raise PairingRefused(f"robot base {self._target()}: pairing refused ({_why(challenge)})")
        _, answer = await self._request(client, AuthResponse(auth_mac(key, challenge.nonce)))
        if isinstance(answer, Nack):
            if answer.reason is NackReason.BUSY:
                raise RigError(f"robot base {self._target()}: pairing refused: another central controls the base")
            raise PairingRefused(f"robot base {self._target()}: pairing refused (wrong key?)")

    async def _connect_with_backoff(self) -> None:
        delay = self.config.backoff_initial_s
        last_error: BaseException | None = None
        for attempt in range(1, self.config.connect_attempts + 1):
            try:
                client = await self._connect_once()
            except PairingRefused as exc:
                self._link_error = str(exc).removeprefix(f"robot base {self._target()}: ")
                raise
            except (BleakError, RigError, TimeoutError, OSError) as exc:
                last_error = exc
                log.info("robot base: connect attempt %d failed (%s); retrying in %.2f s", attempt, exc, delay)
                await asyncio.sleep(delay)
                delay = min(delay * 2, self.config.backoff_max_s)
                continue
            self._client = client
            self._last_reply_us = None
            self._link_error = None
            self.disconnected.clear()
            return
        self._link_error = f"not connected after {self.config.connect_attempts} attempts: {last_error}"
        raise RigError(f"robot base {self._target()}: {self._link_error}")

    def _on_disconnect(self, client: BleakClient) -> None:
        """bleak's disconnect callback: only flags the event; the supervisor does the work."""
        if client is self._client:
            self.disconnected.set()

    async def _supervise(self) -> None:
        """Reconnect after an unsolicited disconnect and resume heartbeats and telemetry."""
        while not self._closing:
            await self.disconnected.wait()
            if self._closing:
                return
            log.warning("robot base: link lost; the base's watchdog stops it; reconnecting")
            await self._cancel_heartbeat()
            self._client = None
            self._fail_pending("link lost")
            try:
                await self._connect_with_backoff()
            except PairingRefused as exc:
                self._declare_lost(f"link lost: reconnected but {self._link_error}")
                log.error("%s", exc)
                return
            except RigError as exc:
                self._declare_lost(f"link lost: not reconnected after {self.config.connect_attempts} attempts ({exc})")
                log.error("%s", exc)
                return
            self.reconnect_count += 1
            self._start_heartbeat()

    # --- heartbeat and clock --------------------------------------------------------

    def _start_heartbeat(self) -> None:
        self.heartbeat_task = asyncio.create_task(self._heartbeat_loop(), name="robot-base-heartbeat")

    async def _cancel_heartbeat(self) -> None:
        task, self.heartbeat_task = self.heartbeat_task, None
        if task is not None and not task.done():
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass

    async def _heartbeat_loop(self) -> None:
        """Feed the base's watchdog; declare a fault when its replies stop."""
        started_us = time.monotonic_ns() // 1000
        while True:
            client = self._client
            if client is None or not client.is_connected:
                return
            now_us = time.monotonic_ns() // 1000
            seq = self._next_seq()
            self._heartbeats_sent[seq] = now_us
            try:
                await client.write_gatt_char(NUS_RX_UUID, encode(Heartbeat(now_us), seq), response=False)
            except BleakError as exc:
                log.warning("robot base: heartbeat write failed: %s", exc)
            last_reply = self._last_reply_us if self._last_reply_us is not None else started_us
            silence_s = (now_us - last_reply) / 1e6
            if silence_s > self.config.heartbeat_reply_timeout_s and self.fault_reason is None:
                self._latch_fault(f"no heartbeat reply for {silence_s:.2f} s (limit {self.config.heartbeat_reply_timeout_s} s)")
            await asyncio.sleep(self.config.heartbeat_period_s)

    def _on_heartbeat_reply(self, seq: int, reply: HeartbeatReply, host_receive_us: int) -> None:
        sent_us = self._heartbeats_sent.pop(seq, None)
        if sent_us is None or (sent_us & 0xFFFFFFFF) != reply.host_time_us_low32:
            log.debug("robot base: heartbeat reply seq %d matches no heartbeat sent", seq)
            return
        self._last_reply_us = host_receive_us
        self._first_reply.set()
        self.clock_samples.append(ProbeSample(sent_us / 1e6, reply.base_rx_us / 1e6, reply.base_tx_us / 1e6, host_receive_us / 1e6))

    def _best_probe(self) -> ProbeSample | None:
        return min(self.clock_samples, key=probe_round_trip_s) if self.clock_samples else None

    @property
    def clock_offset_us(self) -> float | None:
        """Base clock minus host clock, from the recent exchange with the shortest round trip."""
        best = self._best_probe()
        return None if best is None else probe_offset_s(best) * 1e6

    @property
    def round_trip_us(self) -> float | None:
        """The shortest recent heartbeat round trip (the bound on the offset's error, ×2)."""
        best = self._best_probe()
        return None if best is None else probe_round_trip_s(best) * 1e6

    def device_time_to_host_ns(self, device_time_us: int) -> int:
        """Map a base timestamp onto ``time.monotonic_ns()`` using the clock estimate."""
        offset = self.clock_offset_us
        if offset is None:
            raise RigError("robot base: no heartbeat reply yet, the base clock offset is unknown")
        return round((device_time_us - offset) * 1000)

    # --- notifications --------------------------------------------------------------

    def _on_notification(self, _characteristic: object, data: bytearray) -> None:
        host_receive_ns = time.monotonic_ns()
        try:
            frame = decode(data)
        except FrameError as exc:
            self.bad_frames += 1
            log.warning("robot base: dropped notification: %s", exc)
            return
        match frame.message:
            case Ack() | Nack() | AuthChallenge() as reply:
                pending = self._pending.get(frame.seq)
                answers = AuthBegin.TYPE if isinstance(reply, AuthChallenge) else reply.acked_type
                if pending is not None and pending[0].TYPE == answers and not pending[1].done():
                    pending[1].set_result(reply)
            case HeartbeatReply() as reply:
                self._on_heartbeat_reply(frame.seq, reply, host_receive_ns // 1000)
            case Telemetry() as telemetry:
                self._on_telemetry(telemetry, host_receive_ns)

    def _on_telemetry(self, telemetry: Telemetry, host_receive_ns: int) -> None:
        if self.latest is not None and self._rebooted(telemetry, host_receive_ns):
            return
        if self._origin_m is None:
            self._origin_m = telemetry.position_m
        sample = TelemetrySample(telemetry, host_receive_ns, telemetry.position_m - self._origin_m)
        if self.latest is not None and telemetry.faults & ~self.latest.telemetry.faults:
            log.warning("robot base reports fault %r", telemetry.faults)
        self.latest = sample
        if self.telemetry.full():
            self.telemetry.get_nowait()  # keep the newest: a slow consumer must not stall the link
        self.telemetry.put_nowait(sample)
        self._first_telemetry.set()
        self._guard_travel(sample)

    def _rebooted(self, telemetry: Telemetry, host_receive_ns: int) -> bool:
        """Detect a base that restarted since the last telemetry: its clock (and odometry) began again at 0.

        Compared with the last telemetry and with the clock estimate, so that a
        reboot is seen even after a long reconnect. Latches a fault (the start
        position is meaningless now) and sets :attr:`loss_reason`; the rebooted
        base's telemetry is not delivered (its positions belong to another origin).
        """
        assert self.latest is not None
        now_us = telemetry.device_time_us
        back_s = (self.latest.telemetry.device_time_us - now_us) / 1e6
        offset = self.clock_offset_us
        behind_s = 0.0 if offset is None else (host_receive_ns / 1000 + offset - now_us) / 1e6
        if back_s <= REBOOT_CLOCK_TOLERANCE_S and behind_s <= REBOOT_PREDICTION_TOLERANCE_S:
            return False
        if self.loss_reason is None:
            went_back = back_s if back_s > REBOOT_CLOCK_TOLERANCE_S else behind_s
            self._declare_lost(f"base rebooted: device clock went back {went_back:.1f} s (odometry restarted)")
            self._latch_fault(self.loss_reason or "base rebooted")
            self.clock_samples.clear()  # exchanges with the old clock would corrupt the offset
        return True

    def _declare_lost(self, reason: str) -> None:
        if self.loss_reason is None:
            self.loss_reason = reason
            log.error("robot base %s: %s", self._target(), reason)

    def _guard_travel(self, sample: TelemetrySample) -> None:
        """Stop before the travel limit: the base only knows its own, wider limits."""
        v = sample.telemetry.velocity_m_s
        predicted = self._stopping_position(sample.position_from_start_m, v)
        lo, hi = self.config.travel_limits_m
        outward = (predicted > hi and v > 0) or (predicted < lo and v < 0)
        if outward and not self._guard_tripped:
            self._guard_tripped = True
            log.warning("robot base: %.3f m predicted beyond travel limits %s; stopping", predicted, self.config.travel_limits_m)
            asyncio.get_running_loop().create_task(self._stop_quietly())
        elif not outward and abs(v) < 1e-3:
            self._guard_tripped = False

    def _stopping_position(self, position_m: float, velocity_m_s: float) -> float:
        """Where the base comes to rest if STOP is decided now (latency, then full deceleration)."""
        braking = velocity_m_s * abs(velocity_m_s) / (2 * self.config.base_stop_decel_m_s2)
        return position_m + velocity_m_s * self.config.guard_latency_s + braking

    # --- commands -------------------------------------------------------------------

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFF
        return self._seq

    def _require_ready(self) -> BleakClient:
        if self.loss_reason is not None:
            raise RigError(f"robot base {self._target()}: {self.loss_reason}")
        if self._link_error is not None:
            raise RigError(f"robot base {self._target()}: {self._link_error}")
        if self._client is None or not self._client.is_connected:
            raise RigError(f"robot base {self._target()}: not connected")
        if self.fault_reason is not None:
            raise RigError(f"robot base: fault latched ({self.fault_reason}); call clear_faults()")
        return self._client

    async def _command(self, msg: Message) -> None:
        """Send ``msg`` and wait for its ACK; a NACK or silence is a RigError."""
        client = self._client
        if client is None or not client.is_connected:
            raise RigError(f"robot base {self._target()}: not connected")
        seq, reply = await self._request(client, msg)
        if isinstance(reply, Nack):
            raise RigError(f"robot base refused {type(msg).__name__} (seq {seq}): {reply.reason.name}")

    async def _request(self, client: BleakClient, msg: Message) -> tuple[int, Message]:
        """Send ``msg`` and return the base's answer to it (ACK, NACK or challenge); silence is a RigError."""
        seq = self._next_seq()
        future: asyncio.Future[Message] = asyncio.get_running_loop().create_future()
        self._pending[seq] = (type(msg), future)
        name = type(msg).__name__
        try:
            await client.write_gatt_char(NUS_RX_UUID, encode(msg, seq), response=False)
            async with asyncio.timeout(self.config.command_timeout_s):
                reply = await future
        except TimeoutError:
            raise RigError(f"robot base: no ACK for {name} (seq {seq}) within {self.config.command_timeout_s} s") from None
        except BleakError as exc:
            raise RigError(f"robot base: sending {name} (seq {seq}) failed: {exc}") from exc
        finally:
            self._pending.pop(seq, None)
        return seq, reply

    async def _motion(self, msg: Message) -> None:
        """A motion command: on any failure the base is told to stop."""
        try:
            await self._command(msg)
        except BaseException:
            await self._stop_quietly()
            raise

    async def _stop_quietly(self) -> None:
        try:
            await self._command(Stop())
        except (RigError, asyncio.CancelledError) as exc:
            log.error("robot base: STOP not acknowledged: %s", exc)

    def _fail_pending(self, why: str) -> None:
        for _, future in self._pending.values():
            if not future.done():
                future.set_exception(RigError(f"robot base: {why}"))
        self._pending.clear()

    def _latch_fault(self, reason: str) -> None:
        self.fault_reason = reason
        log.error("robot base: %s; stopping", reason)
        asyncio.get_running_loop().create_task(self._stop_quietly())

    def _check_speed_accel(self, what: str, speed_m_s: float, accel_m_s2: float) -> None:
        if not math.isfinite(speed_m_s) or abs(speed_m_s) > self.config.max_speed_m_s + 1e-12:
            raise RigError(f"robot base: {what} speed {speed_m_s} m/s exceeds max_speed_m_s={self.config.max_speed_m_s}")
        if not math.isfinite(accel_m_s2) or not 0 < accel_m_s2 <= self.config.max_accel_m_s2 + 1e-12:
            raise RigError(f"robot base: {what} acceleration {accel_m_s2} m/s² outside (0, max_accel_m_s2={self.config.max_accel_m_s2}]")

    def _position_from_start(self) -> float:
        if self.latest is None:
            raise RigError("robot base: no telemetry yet, position unknown")
        return self.latest.position_from_start_m

    def _check_travel(self, what: str, end_m: float) -> None:
        lo, hi = self.config.travel_limits_m
        if not lo - 1e-9 <= end_m <= hi + 1e-9:
            raise RigError(f"robot base: {what} would end at {end_m:+.3f} m from start, outside travel_limits_m={self.config.travel_limits_m}")

    async def set_velocity(self, velocity_m_s: float, accel_m_s2: float | None = None) -> None:
        """Track ``velocity_m_s`` (+ = toward the scene) until changed; the travel guard stops it at the limit."""
        accel = self.config.max_accel_m_s2 if accel_m_s2 is None else accel_m_s2
        self._check_speed_accel("set_velocity", velocity_m_s, accel)
        self._require_ready()
        if velocity_m_s != 0.0:
            self._check_travel(f"set_velocity({velocity_m_s:+.3f})", self._stopping_position(self._position_from_start(), velocity_m_s))
        self._guard_tripped = False
        await self._motion(SetVelocity(velocity_m_s, accel))

    async def move_by(self, distance_m: float, speed_m_s: float, accel_m_s2: float | None = None) -> None:
        """Travel ``distance_m`` at up to ``speed_m_s``; returns once the base accepted the move."""
        accel = self.config.max_accel_m_s2 if accel_m_s2 is None else accel_m_s2
        self._check_speed_accel("move_by", speed_m_s, accel)
        if speed_m_s <= 0:
            raise RigError(f"robot base: move_by speed must be > 0, got {speed_m_s}")
        self._require_ready()
        self._check_travel(f"move_by({distance_m:+.3f})", self._position_from_start() + distance_m)
        self._guard_tripped = False
        await self._motion(MoveBy(distance_m, speed_m_s, accel))

    async def stop(self) -> None:
        """Decelerate to rest (allowed even with a latched fault)."""
        await self._command(Stop())

    async def clear_faults(self) -> None:
        """Clear the host's latched fault and ask the base to clear its own."""
        self.fault_reason = None
        await self._command(ClearFaults())

    async def wait_until_idle(self, timeout_s: float) -> TelemetrySample:
        """Wait for telemetry, received after this call, reporting the base at rest (IDLE or FAULT)."""
        since_ns = time.monotonic_ns()
        try:
            async with asyncio.timeout(timeout_s):
                while True:
                    latest = self.latest
                    at_rest = latest is not None and latest.telemetry.state in (BaseState.IDLE, BaseState.FAULT)
                    if at_rest and latest.host_receive_ns > since_ns:
                        return latest
                    await asyncio.sleep(self.config.heartbeat_period_s / 4)
        except TimeoutError:
            raise RigError(f"robot base: still moving after {timeout_s} s") from None

    @property
    def base_faults(self) -> Fault:
        """Fault flags of the newest telemetry."""
        return self.latest.telemetry.faults if self.latest else Fault.NONE


def _why(reply: Message) -> str:
    return reply.reason.name if isinstance(reply, Nack) else f"unexpected {type(reply).__name__}"

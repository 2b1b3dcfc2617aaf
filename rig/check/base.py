"""``rig check base``: the robot base's PROTOCOL.md, clause by clause, against a base over BLE.

The check speaks the wire protocol itself (not through :class:`RobotBase`), so
that it can send what the driver never would: frames with a bad CRC, a bad
length or a base->host type, commands beyond the limits, commands before
pairing, a replayed pairing answer, and a heartbeat that simply stops while
the base moves. Every measured time is the base's own clock (telemetry
``device_time``, heartbeat ``base_rx``), so a busy host changes latencies but
not the verdicts; only the ACK deadline is measured on the host, against the
deadline the spec states for the host.

Safety: it moves the base only slowly (≤ 0.2 m/s) and a little, inside a
firmware travel window of ±0.15 m around where it stands (set with
SET_TRAVEL_LIMIT, restored to ±1 m at the end); an unexpected ACK of a motion
command that should have been refused is followed by STOP at once, and so is
every error. Keep 0.3 m clear in front of and behind the base.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import statistics
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path

from drivers.robot_base.driver import BleakBackendClasses
from drivers.robot_base.protocol import (
    NUS_RX_UUID,
    NUS_SERVICE_UUID,
    NUS_TX_UUID,
    PAIRING_KEY_BYTES,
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
    HOST_TO_BASE,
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
    crc16_ccitt,
    decode,
    encode,
)
from rig.check.results import ConformanceReport, print_report
from rig.clock.samples import ProbeSample, probe_offset_s, probe_round_trip_s
from rig.errors import RigError

SPACE = "moves ≤ 0.1 m either way of where the base stands, at ≤ 0.2 m/s: keep 0.3 m clear in front and behind"
KEY_ENV = "RIG_BASE_PAIRING_KEY"

# The clauses, by the short name each result row carries in ``what`` (tests select rows by these).
PAIRING_UNPAIRED = "pairing: an unpaired central is refused"
PAIRING_CHALLENGE = "pairing: challenge, wrong MAC, replay"
COMMANDS = "every command and its reply"
BAD_FRAMES = "NACK reasons for bad frames"
LIMITS = "limits and their NACK reasons"
PRECEDENCE = "refusal precedence"
ACK_DEADLINE = "ACK deadline"
TELEMETRY_RATE = "telemetry rate"
TELEMETRY_FIELDS = "telemetry fields"
CLOCK_MONOTONIC = "device clock monotonic"
CLOCK_RATE = "device clock rate"
WATCHDOG = "watchdog trip"
TRAVEL_LIMIT = "travel limit"
CLAUSES = (PAIRING_UNPAIRED, PAIRING_CHALLENGE, COMMANDS, BAD_FRAMES, LIMITS, TELEMETRY_FIELDS, WATCHDOG, PRECEDENCE,
           TRAVEL_LIMIT, ACK_DEADLINE, TELEMETRY_RATE, CLOCK_MONOTONIC, CLOCK_RATE)
"""In the order the report lists them (the order they run)."""

# What PROTOCOL.md promises, in the numbers the clauses compare against.
TELEMETRY_HZ, TELEMETRY_HZ_TOLERANCE = 20.0, 0.05
ACK_MEDIAN_S, ACK_MAX_S, PROCESSING_MAX_US = 0.100, 0.500, 20_000
WATCHDOG_S, CONTROL_TICK_S = 0.300, 0.010
MAX_DECEL_M_S2 = 1.0
CLOCK_RATE_TOLERANCE_PPM = 2000.0
OVERSHOOT_MAX_M, SHORT_MAX_M = 0.5e-3, 2e-3
VELOCITY_TOLERANCE = 0.03
CHECK_SPEED_M_S = 0.05
TRAVEL_SPEEDS_M_S = (0.05, 0.1, 0.2)
WINDOW_M = 0.15  # the firmware travel window around the start while the check runs
TRAVEL_RUN_M = 0.05  # distance to the bound in each travel-limit run
REPLY_TIMEOUT_S = 1.0  # generous: a late reply is the ACK-deadline clause's business, not a reason to give up


@dataclass
class _Reply:
    message: Message
    rtt_s: float


@dataclass
class _Link:
    """One BLE connection speaking raw frames: replies matched by (seq, type), telemetry and echoes collected."""

    client: object
    seq: int = 0
    telemetry: list[tuple[float, int, Telemetry]] = field(default_factory=list)  # (host receive s, seq, frame)
    echoes: list[ProbeSample] = field(default_factory=list)
    rtts: list[float] = field(default_factory=list)
    _waiting: dict[tuple[int, int], asyncio.Future[Message]] = field(default_factory=dict)
    _heartbeats: dict[int, float] = field(default_factory=dict)  # seq -> host send s
    _heartbeat_task: asyncio.Task[None] | None = None

    def next_seq(self) -> int:
        self.seq = self.seq % 255 + 1  # never 0: 0 is the seq of a NACK to a frame too short to carry one
        return self.seq

    def on_notify(self, _characteristic: object, data: bytearray) -> None:
        host_s = time.monotonic()
        try:
            frame = decode(data)
        except FrameError:
            return  # a bad frame from the base shows up as a missing reply in the clause that waited for it
        msg = frame.message
        if isinstance(msg, Telemetry):
            self.telemetry.append((host_s, frame.seq, msg))
            return
        if isinstance(msg, HeartbeatReply):
            sent = self._heartbeats.pop(frame.seq, None)
            if sent is not None and (int(sent * 1e6) & 0xFFFFFFFF) == msg.host_time_us_low32:
                self.echoes.append(ProbeSample(sent, msg.base_rx_us / 1e6, msg.base_tx_us / 1e6, host_s))
            key = (frame.seq, int(MsgType.HEARTBEAT))
        elif isinstance(msg, AuthChallenge):
            key = (frame.seq, int(MsgType.AUTH_BEGIN))
        elif isinstance(msg, (Ack, Nack)):
            key = (frame.seq, msg.acked_type)
        else:
            return
        future = self._waiting.get(key)
        if future is not None and not future.done():
            future.set_result(msg)

    async def send_raw(self, data: bytes, seq: int, acked_type: int) -> _Reply | None:
        """Write ``data`` and wait for the base's answer addressed (seq, type); None if none came."""
        future: asyncio.Future[Message] = asyncio.get_running_loop().create_future()
        self._waiting[(seq, acked_type)] = future
        t0 = time.monotonic()
        try:
            await self.client.write_gatt_char(NUS_RX_UUID, data, response=False)  # type: ignore[attr-defined]
            async with asyncio.timeout(REPLY_TIMEOUT_S):
                message = await future
        except TimeoutError:
            return None
        finally:
            self._waiting.pop((seq, acked_type), None)
        rtt = time.monotonic() - t0
        if isinstance(message, (Ack, Nack)):
            self.rtts.append(rtt)
        return _Reply(message, rtt)

    async def request(self, msg: Message) -> _Reply | None:
        seq = self.next_seq()
        if isinstance(msg, Heartbeat):
            self._heartbeats[seq] = msg.host_time_us / 1e6
        return await self.send_raw(encode(msg, seq), seq, int(msg.TYPE))

    async def heartbeat(self) -> _Reply | None:
        return await self.request(Heartbeat(int(time.monotonic() * 1e6)))

    def start_heartbeats(self) -> None:
        async def loop() -> None:
            while True:
                asyncio.get_running_loop().create_task(self.heartbeat())
                await asyncio.sleep(0.1)

        self._heartbeat_task = asyncio.get_running_loop().create_task(loop())

    async def stop_heartbeats(self) -> None:
        task, self._heartbeat_task = self._heartbeat_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for _ in range(50):  # let the last heartbeat's reply arrive: its base_rx is where the watchdog counts from
            if not self._heartbeats:
                break
            await asyncio.sleep(0.01)

    def frames_since(self, t: float) -> list[Telemetry]:
        return [m for host_s, _, m in self.telemetry if host_s >= t]

    async def wait_telemetry(self, condition: Callable[[Telemetry], bool], timeout_s: float, since: float) -> Telemetry | None:
        """The first telemetry received after ``since`` that meets ``condition``, or None."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for m in self.frames_since(since):
                if condition(m):
                    return m
            await asyncio.sleep(0.02)
        return None

    async def position(self) -> Telemetry:
        since = time.monotonic()
        m = await self.wait_telemetry(lambda _m: True, 1.0, since)
        if m is None:
            raise RigError("robot base: no telemetry for 1 s")
        return m


async def _find(backend: BleakBackendClasses | None, address: str | None, name: str | None, timeout_s: float) -> object:
    from bleak import BleakScanner

    wanted = address.upper() if address else None

    def matches(device: object, adv: object) -> bool:
        if wanted is not None:
            return device.address.upper() == wanted  # type: ignore[attr-defined]
        if name is not None:
            return name in (adv.local_name, device.name)  # type: ignore[attr-defined]
        return NUS_SERVICE_UUID in adv.service_uuids  # type: ignore[attr-defined]

    try:
        device = await BleakScanner.find_device_by_filter(
            matches, timeout=timeout_s, service_uuids=None if wanted else [NUS_SERVICE_UUID], backend=backend.scanner if backend else None
        )
    except Exception as exc:  # bleak's platform backends fail differently per missing layer (adapter, D-Bus, BlueZ)
        from rig.connect import why_no_bluetooth

        raise RigError(f"robot base: cannot scan for it over Bluetooth: {why_no_bluetooth(exc)}") from None
    if device is None:
        raise RigError(f"robot base {address or name or 'with the Nordic UART service'}: not found within {timeout_s:g} s of scanning")
    return device


@contextlib.asynccontextmanager
async def _connect(backend: BleakBackendClasses | None, address: str | None, name: str | None, timeout_s: float) -> AsyncIterator[_Link]:
    from bleak import BleakClient
    from bleak.exc import BleakError

    device = await _find(backend, address, name, timeout_s)
    client = BleakClient(device, timeout=timeout_s, backend=backend.client if backend else None)
    link = _Link(client)
    try:
        async with asyncio.timeout(2 * timeout_s):
            await client.connect()
            await client.start_notify(NUS_TX_UUID, link.on_notify)
    except (BleakError, TimeoutError, OSError) as exc:
        raise RigError(f"robot base {address or name}: connect failed: {exc or type(exc).__name__}") from None
    try:
        yield link
    finally:
        await link.stop_heartbeats()
        with contextlib.suppress(BleakError, TimeoutError, OSError):
            async with asyncio.timeout(timeout_s):
                await client.disconnect()


def _is(reply: _Reply | None, kind: type, reason: NackReason | None = None) -> bool:
    if reply is None or not isinstance(reply.message, kind):
        return False
    return reason is None or reply.message.reason is reason  # type: ignore[attr-defined]


def _said(reply: _Reply | None) -> str:
    if reply is None:
        return f"no reply within {REPLY_TIMEOUT_S:g} s"
    m = reply.message
    if isinstance(m, Nack):
        return f"NACK {m.reason.name}"
    return "ACK" if isinstance(m, Ack) else type(m).__name__


class _Run:
    """The check's state: the report, the key, the link in use, the start position."""

    def __init__(self, report: ConformanceReport, key: bytes) -> None:
        self.report = report
        self.key = key
        self.link: _Link | None = None
        self.start_m = 0.0
        self.idle_trip: str | None = None  # the watchdog tripped although the base stood still

    @property
    def l(self) -> _Link:
        assert self.link is not None
        return self.link

    async def motion(self, msg: Message, expect_reason: NackReason | None) -> _Reply | None:
        """Send a motion command; if it should have been refused but was ACKed, STOP at once."""
        reply = await self.l.request(msg)
        if expect_reason is not None and not _is(reply, Nack):
            await self.l.request(Stop())
        return reply

    async def wait_rest(self, timeout_s: float) -> Telemetry | None:
        since = time.monotonic()
        return await self.l.wait_telemetry(lambda m: m.state in (BaseState.IDLE, BaseState.FAULT) and m.velocity_m_s == 0.0, timeout_s, since)

    async def move_to(self, target_m: float) -> None:
        """Drive back to ``target_m`` of odometry at 0.1 m/s (used to tidy up between clauses)."""
        here = (await self.l.position()).position_m
        if abs(target_m - here) > 1e-4:
            await self.l.request(MoveBy(target_m - here, 0.1, 0.5))
            await self.wait_rest(abs(target_m - here) / 0.1 + 2.0)


async def _pairing_unpaired(run: _Run) -> None:
    """Before pairing, a central is told NOT_AUTHENTICATED for everything but the challenge, and hears no telemetry."""
    l = run.l
    since = time.monotonic()
    got = {
        "HEARTBEAT": await l.heartbeat(),
        "MOVE_BY 1 mm": await run.motion(MoveBy(0.001, CHECK_SPEED_M_S, 0.5), NackReason.NOT_AUTHENTICATED),
        "SET_VELOCITY 0": await l.request(SetVelocity(0.0, 0.5)),
        "STOP": await l.request(Stop()),
        "CLEAR_FAULTS": await l.request(ClearFaults()),
    }
    await asyncio.sleep(0.3)
    wrong = [f"{k}: {_said(r)}" for k, r in got.items() if not _is(r, Nack, NackReason.NOT_AUTHENTICATED)]
    heard = len(l.frames_since(since))
    ok = not wrong and heard == 0
    detail = "all NACK NOT_AUTHENTICATED, 0 telemetry frames" if ok else "; ".join(wrong + [f"{heard} telemetry frames heard"] * (heard > 0))
    run.report.add("§Pairing", PAIRING_UNPAIRED, ok, detail)


async def _pair(run: _Run) -> tuple[bytes, bytes]:
    """Pair the link; returns (nonce, MAC) of the accepted exchange. A refusal of the right answer is exit 2."""
    challenge = await run.l.request(AuthBegin())
    if challenge is None or not isinstance(challenge.message, AuthChallenge):
        raise RigError(f"robot base {run.report.target}: AUTH_BEGIN answered {_said(challenge)}, not a challenge")
    nonce = challenge.message.nonce
    mac = auth_mac(run.key, nonce)
    answer = await run.l.request(AuthResponse(mac))
    if not _is(answer, Ack):
        why = _said(answer)
        raise RigError(f"robot base {run.report.target}: pairing refused (wrong key?)" if "AUTH_FAILED" in why else f"robot base {run.report.target}: pairing answered {why}")
    return nonce, mac


async def _pairing_challenge(run: _Run, reconnect: Callable[[], contextlib.AbstractAsyncContextManager[_Link]], stack: contextlib.AsyncExitStack) -> None:
    """No answer without a challenge, a wrong MAC fails, a nonce is used once, and a new connection gets a new nonce."""
    l, problems = run.l, []
    if not _is(r := await l.request(AuthResponse(bytes(16))), Nack, NackReason.AUTH_FAILED):
        problems.append(f"answer without a challenge: {_said(r)}")
    c1 = await l.request(AuthBegin())
    if c1 is None or not isinstance(c1.message, AuthChallenge):
        problems.append(f"AUTH_BEGIN: {_said(c1)}")
        nonce1 = bytes(16)
    else:
        nonce1 = c1.message.nonce
    if not _is(r := await l.request(AuthResponse(auth_mac(bytes(PAIRING_KEY_BYTES), nonce1))), Nack, NackReason.AUTH_FAILED):
        problems.append(f"wrong MAC: {_said(r)}")
    if not _is(r := await l.request(AuthResponse(auth_mac(run.key, nonce1))), Nack, NackReason.AUTH_FAILED):
        problems.append(f"right MAC for a nonce already answered: {_said(r)}")
    nonce2, mac2 = await _pair(run)
    if nonce2 == nonce1:
        problems.append("the same nonce twice")
    await stack.aclose()  # disconnect; a recorded exchange must not work on the next connection
    run.link = await stack.enter_async_context(reconnect())
    c3 = await run.l.request(AuthBegin())
    if c3 is not None and isinstance(c3.message, AuthChallenge) and c3.message.nonce == nonce2:
        problems.append("the new connection got the old nonce")
    if not _is(r := await run.l.request(AuthResponse(mac2)), Nack, NackReason.AUTH_FAILED):
        problems.append(f"replayed answer on a new connection: {_said(r)}")
    await _pair(run)
    ok = not problems
    run.report.add("§Pairing", PAIRING_CHALLENGE, ok, "all refused AUTH_FAILED; 4 distinct nonces; paired" if ok else "; ".join(problems))


async def _commands(run: _Run, refusals: dict[str, _Reply | None]) -> None:
    """Each host->base command is answered: ACK, or HEARTBEAT_REPLY echoing its seq and host time."""
    l = run.l
    refusals["before the first heartbeat"] = await run.motion(SetVelocity(CHECK_SPEED_M_S, 0.5), NackReason.NO_HEARTBEAT)
    l.start_heartbeats()
    await asyncio.sleep(0.25)
    here = (await l.position()).position_m
    run.start_m = here
    got: dict[str, _Reply | None] = {
        "CLEAR_FAULTS": await l.request(ClearFaults()),
        "SET_TRAVEL_LIMIT ±0.15 m": await l.request(SetTravelLimit(here - WINDOW_M, here + WINDOW_M)),
        "SET_VELOCITY 0": await l.request(SetVelocity(0.0, 0.5)),
        "STOP": await l.request(Stop()),
    }
    wrong = [f"{k}: {_said(r)}" for k, r in got.items() if not _is(r, Ack)]
    if not _is(hb := await l.heartbeat(), HeartbeatReply):
        wrong.append(f"HEARTBEAT: {_said(hb)}")
    before = time.monotonic()
    moves = {"MOVE_BY 0 mm": await l.request(MoveBy(0.0, CHECK_SPEED_M_S, 0.5))}
    await asyncio.sleep(0.15)
    moved = [m for m in l.frames_since(before) if m.state != BaseState.IDLE]
    moves["MOVE_BY +5 mm, accel 0 (= maximum)"] = await l.request(MoveBy(0.005, CHECK_SPEED_M_S, 0.0))
    rest = await run.wait_rest(2.0)
    moves["MOVE_BY −5 mm"] = await l.request(MoveBy(-0.005, CHECK_SPEED_M_S, 0.5))
    back = await run.wait_rest(2.0)
    wrong += [f"{k}: {_said(r)}" for k, r in moves.items() if not _is(r, Ack)]
    if moved:
        wrong.append(f"MOVE_BY 0 left IDLE ({moved[0].state.name})")
    if rest is None or abs(rest.position_m - here - 0.005) > 1e-3:
        wrong.append(f"MOVE_BY +5 mm ended at {'?' if rest is None else f'{(rest.position_m - here) * 1e3:+.2f} mm'}")
    if back is None or abs(back.position_m - here) > 1e-3:
        wrong.append("MOVE_BY −5 mm did not return")
    run.report.add("§Host → base", COMMANDS, not wrong, "; ".join(wrong) or
                   f"{len(got) + len(moves)} commands ACKed, HEARTBEAT echoed; MOVE_BY 0 stays IDLE; ±5 mm moves land")


async def _bad_frames(run: _Run) -> None:
    """Every kind of bad frame gets the NACK reason (and the seq/type address) that the NACK order defines."""
    l = run.l
    s = l.next_seq()
    good = encode(SetVelocity(0.0, 0.5), s)
    cases: list[tuple[str, bytes, int, int, NackReason]] = [
        ("0 bytes", b"", 0, 0, NackReason.BAD_LENGTH),
        ("1 byte", bytes([int(MsgType.STOP)]), 0, int(MsgType.STOP), NackReason.BAD_LENGTH),
        ("3 bytes", bytes([int(MsgType.STOP), s, 0]), s, int(MsgType.STOP), NackReason.BAD_LENGTH),
        ("bad CRC", good[:-2] + bytes([good[-2] ^ 0xFF, good[-1]]), s, int(MsgType.SET_VELOCITY), NackReason.BAD_CRC),
    ]
    s2 = l.next_seq()
    cases.append(("STOP + 1 byte", encode(Stop(), s2) + b"\x00", s2, int(MsgType.STOP), NackReason.BAD_LENGTH))
    s3 = l.next_seq()
    body = bytes([0x42, s3])
    cases.append(("unknown type 0x42", body + crc16_ccitt(body).to_bytes(2, "little"), s3, 0x42, NackReason.UNKNOWN_TYPE))
    samples: dict[MsgType, Message] = {
        MsgType.ACK: Ack(int(MsgType.STOP)), MsgType.NACK: Nack(int(MsgType.STOP), NackReason.LIMIT),
        MsgType.HEARTBEAT_REPLY: HeartbeatReply(0, 0, 0), MsgType.AUTH_CHALLENGE: AuthChallenge(bytes(16)),
        MsgType.TELEMETRY: Telemetry(0, 0.0, 0.0, 50, Fault.NONE, BaseState.IDLE),
    }
    for t in sorted(set(MsgType) - HOST_TO_BASE):
        sq = l.next_seq()
        cases.append((f"base→host {t.name}", encode(samples[t], sq), sq, int(t), NackReason.UNKNOWN_TYPE))
    wrong = []
    for what, data, seq, acked, reason in cases:
        reply = await l.send_raw(data, seq, acked)
        if not _is(reply, Nack, reason):
            wrong.append(f"{what}: {_said(reply)}, expected {reason.name}")
    run.report.add("§Frames", BAD_FRAMES, not wrong, "; ".join(wrong) or f"{len(cases)} bad frames, each NACKed as specified")


async def _limits(run: _Run) -> None:
    """Beyond 0.5 m/s, 1.0 m/s², the travel window, or a MOVE_BY at speed 0: NACK LIMIT, and nothing moves."""
    here = run.start_m
    cases: list[tuple[str, Message]] = [
        ("SET_VELOCITY 0.51 m/s", SetVelocity(0.51, 0.5)),
        ("SET_VELOCITY accel 1.1 m/s²", SetVelocity(CHECK_SPEED_M_S, 1.1)),
        ("MOVE_BY 1 mm at 0.51 m/s", MoveBy(0.001, 0.51, 0.5)),
        ("MOVE_BY accel 1.1 m/s²", MoveBy(0.001, CHECK_SPEED_M_S, 1.1)),
        ("MOVE_BY speed 0", MoveBy(0.001, 0.0, 0.5)),
        ("MOVE_BY past the travel window", MoveBy(WINDOW_M + 0.01, CHECK_SPEED_M_S, 0.5)),
        ("SET_TRAVEL_LIMIT not containing the position", SetTravelLimit(here + 0.01, here + 0.02)),
        ("SET_TRAVEL_LIMIT beyond ±1 m", SetTravelLimit(-1.5, 1.5)),
    ]
    wrong = []
    for what, msg in cases:
        reply = await run.motion(msg, NackReason.LIMIT)
        if not _is(reply, Nack, NackReason.LIMIT):
            wrong.append(f"{what}: {_said(reply)}")
    if wrong:  # something was accepted and stopped at once: put the window back
        await run.wait_rest(2.0)
        await run.l.request(SetTravelLimit(here - WINDOW_M, here + WINDOW_M))
    run.report.add("§Watchdog and limits", LIMITS, not wrong, "; ".join(wrong) or f"{len(cases)} NACK LIMIT")


async def _velocity_and_watchdog(run: _Run, refusals: dict[str, _Reply | None]) -> None:
    """Cruise slowly, check what the velocity field reports, then stop heartbeating and time the watchdog on the base's clock."""
    l = run.l
    reply = await l.request(SetVelocity(CHECK_SPEED_M_S, 0.5))
    t_cmd = time.monotonic()
    await asyncio.sleep(0.7)
    cruise = [m for m in l.frames_since(t_cmd + 0.25) if m.state == BaseState.VELOCITY]
    await l.stop_heartbeats()
    last_rx_s = l.echoes[-1].device_receive_s if l.echoes else float("nan")
    flagged = await l.wait_telemetry(lambda m: bool(m.faults & Fault.WATCHDOG), 2.0, t_cmd)
    rest = await l.wait_telemetry(lambda m: bool(m.faults & Fault.WATCHDOG) and m.velocity_m_s == 0.0, 1.0, t_cmd)
    refusals["after a watchdog trip, heartbeats still stopped"] = await run.motion(SetVelocity(CHECK_SPEED_M_S, 0.5), NackReason.FAULTED)
    # -- telemetry velocity: the odometry velocity (d position / dt), which equals the set-point when cruising
    problems = []
    if not _is(reply, Ack):
        problems.append(f"SET_VELOCITY {CHECK_SPEED_M_S} m/s: {_said(reply)}")
    if len(cruise) >= 3:
        mean_v = statistics.fmean(m.velocity_m_s for m in cruise)
        dpos = (cruise[-1].position_m - cruise[0].position_m) / ((cruise[-1].device_time_us - cruise[0].device_time_us) / 1e6)
        for label, v in (("velocity field", mean_v), ("Δposition/Δtime", dpos)):
            if abs(v / CHECK_SPEED_M_S - 1) > VELOCITY_TOLERANCE:
                problems.append(f"{label} {v * 1e3:.2f} mm/s for a set-point of {CHECK_SPEED_M_S * 1e3:.0f}")
        velocity_detail = f"cruise: velocity {mean_v * 1e3:.2f} mm/s, Δpos/Δt {dpos * 1e3:.2f} mm/s (set-point {CHECK_SPEED_M_S * 1e3:.0f})"
    else:
        problems.append(f"{len(cruise)} cruise frames")
        velocity_detail = ""
    frames = [m for _, _, m in l.telemetry]
    seqs = [q for _, q, _ in l.telemetry]
    skips = sum((b - a) % 256 != 1 for a, b in zip(seqs, seqs[1:]))
    if skips:
        problems.append(f"seq not +1 per frame {skips}×")
    known = int(Fault.WATCHDOG | Fault.MOTOR_STALL | Fault.LOW_BATTERY | Fault.TRAVEL_LIMIT)
    if any(not 0 <= m.battery_pct <= 100 or int(m.faults) & ~known or abs(m.position_m) > 1.0 + 1e-3 for m in frames):
        problems.append("a battery, fault or position field out of range")
    run.report.add("§Base → host", TELEMETRY_FIELDS, not problems, "; ".join(problems) or f"{velocity_detail}; {len(frames)} frames, seq +1 each, fields in range")
    # -- watchdog: bracketed by the last telemetry without and the first with WATCHDOG, on the base's clock
    idle_trip = run.idle_trip
    if flagged is None:
        run.report.add("§Watchdog and limits", WATCHDOG, False, "no WATCHDOG fault within 2 s of the last heartbeat")
        await l.request(Stop())
        return
    stamps = [(m.device_time_us / 1e6, bool(m.faults & Fault.WATCHDOG)) for m in frames]
    first = next(i for i, (_, f) in enumerate(stamps) if f)
    t_after = stamps[first][0] - last_rx_s
    t_before = stamps[first - 1][0] - last_rx_s if first > 0 else float("nan")
    t_rest = (rest.device_time_us / 1e6 - last_rx_s) if rest is not None else float("nan")
    deadline = WATCHDOG_S + CONTROL_TICK_S
    # Rest is seen only in the next telemetry frame: allow 1.5 of the periods the base really sends at
    # (a wrong telemetry rate is the telemetry-rate clause's failure, not the watchdog's).
    gaps = [b - a for (a, _), (b, _) in zip(stamps, stamps[1:])]
    period_s = max(statistics.median(gaps) if gaps else 0.0, 1.0 / TELEMETRY_HZ)
    rest_deadline = deadline + CHECK_SPEED_M_S / MAX_DECEL_M_S2 + 1.5 * period_s
    ok = t_after >= WATCHDOG_S and t_before < deadline and t_rest <= rest_deadline and idle_trip is None
    detail = (f"tripped between {t_before * 1e3:.0f} and {t_after * 1e3:.0f} ms after the last heartbeat (spec {WATCHDOG_S * 1e3:.0f}–"
              f"{deadline * 1e3:.0f}); at rest in telemetry at {t_rest * 1e3:.0f} ms (≤ {rest_deadline * 1e3:.0f}); idle without heartbeats: "
              + (idle_trip or "no trip"))
    run.report.add("§Watchdog and limits", WATCHDOG, ok, detail)


async def _precedence(run: _Run, refusals: dict[str, _Reply | None]) -> None:
    want = {"before the first heartbeat": NackReason.NO_HEARTBEAT, "after a watchdog trip, heartbeats still stopped": NackReason.FAULTED}
    wrong = [f"{k}: {_said(refusals.get(k))}, expected {r.name}" for k, r in want.items() if not _is(refusals.get(k), Nack, r)]
    run.report.add("§Watchdog and limits", PRECEDENCE, not wrong, "; ".join(wrong) or "NO_HEARTBEAT before any heartbeat; FAULTED wins over NO_HEARTBEAT")


async def _travel_limit(run: _Run) -> None:
    """At each speed, run into a bound of the travel window: the base must come to rest at it, not past it."""
    l, results, problems = run.l, [], []
    for i, speed in enumerate(TRAVEL_SPEEDS_M_S):
        sign = 1.0 if i % 2 == 0 else -1.0
        here = (await l.position()).position_m
        bound = here + sign * TRAVEL_RUN_M
        window = (here - WINDOW_M, bound) if sign > 0 else (bound, here + WINDOW_M)
        if not _is(r := await l.request(SetTravelLimit(*window)), Ack):
            problems.append(f"SET_TRAVEL_LIMIT: {_said(r)}")
            break
        since = time.monotonic()
        if not _is(r := await l.request(SetVelocity(sign * speed, MAX_DECEL_M_S2)), Ack):
            problems.append(f"SET_VELOCITY {sign * speed:+.2f}: {_said(r)}")
            break
        rest = await l.wait_telemetry(lambda m: m.state == BaseState.FAULT and m.velocity_m_s == 0.0, TRAVEL_RUN_M / speed + 2.0, since)
        if rest is None:
            await l.request(Stop())
            problems.append(f"{speed:.2f} m/s: did not stop at the bound")
            break
        past = (rest.position_m - bound) * sign
        results.append(f"{speed:.2f} m/s: {past * 1e3:+.2f} mm")
        if not rest.faults & Fault.TRAVEL_LIMIT:
            problems.append(f"{speed:.2f} m/s: stopped with faults {int(rest.faults):#04x}, not TRAVEL_LIMIT")
        elif past > OVERSHOOT_MAX_M or past < -SHORT_MAX_M:
            problems.append(f"{speed:.2f} m/s: rests {past * 1e3:+.2f} mm from the bound (spec −{SHORT_MAX_M * 1e3:.0f} … +{OVERSHOOT_MAX_M * 1e3:.1f} mm)")
        await l.request(ClearFaults())
        await l.request(SetTravelLimit(run.start_m - WINDOW_M, run.start_m + WINDOW_M))
    run.report.add("§Watchdog and limits", TRAVEL_LIMIT, not problems, "; ".join(problems + results) if problems else
                   "rest vs bound: " + ", ".join(results))


def _timing(run: _Run) -> None:
    """ACK deadline, telemetry rate and the device clock, from everything the connection collected."""
    l, report = run.l, run.report
    # ACK deadline: host-observed, against the host-side deadline; processing from the heartbeat echoes' own stamps
    rtts = sorted(l.rtts)
    processing = max(((e.device_send_s - e.device_receive_s) * 1e6 for e in l.echoes), default=float("nan"))
    median = statistics.median(rtts) if rtts else float("nan")
    ok = bool(rtts) and median <= ACK_MEDIAN_S and rtts[-1] <= ACK_MAX_S and processing <= PROCESSING_MAX_US
    report.add("§ACK deadline", ACK_DEADLINE, ok, f"{len(rtts)} replies: median {median * 1e3:.1f} ms (≤ {ACK_MEDIAN_S * 1e3:.0f}), max "
               f"{(rtts[-1] if rtts else float('nan')) * 1e3:.1f} ms (≤ {ACK_MAX_S * 1e3:.0f}); base processing ≤ {processing / 1e3:.2f} ms "
               f"(≤ {PROCESSING_MAX_US / 1e3:.0f})")
    # telemetry rate on the base's clock
    stamps = [m.device_time_us / 1e6 for _, _, m in l.telemetry]
    span = stamps[-1] - stamps[0] if len(stamps) > 1 else 0.0
    rate = (len(stamps) - 1) / span if span > 0 else 0.0
    report.add("§Base → host", TELEMETRY_RATE, abs(rate / TELEMETRY_HZ - 1) <= TELEMETRY_HZ_TOLERANCE,
               f"{rate:.2f} Hz over {span:.1f} s of device time (spec {TELEMETRY_HZ:.0f} Hz ± {TELEMETRY_HZ_TOLERANCE:.0%})")
    # monotonic: telemetry in arrival order, heartbeat receive stamps in send order, transmit after receive
    steps = [b - a for a, b in zip(stamps, stamps[1:])]
    echoes = sorted(l.echoes, key=lambda e: e.host_send_s)
    rx_steps = [b.device_receive_s - a.device_receive_s for a, b in zip(echoes, echoes[1:])]
    back = [s for s in steps if s <= 0] + [s for s in rx_steps if s < 0]
    tx_before_rx = sum(e.device_send_s < e.device_receive_s for e in echoes)
    ok = not back and not tx_before_rx and len(steps) > 10 and len(rx_steps) > 10
    report.add("§Clock", CLOCK_MONOTONIC, ok, f"{len(steps)} telemetry and {len(rx_steps)} heartbeat steps: " + (
        "all forward" if ok else f"{len(back)} not forward (worst {min(back, default=0) * 1e3:+.1f} ms), {tx_before_rx} base_tx < base_rx"))
    # rate: base clock seconds per host second, between min-round-trip exchanges of successive chunks; median of the chunks
    rates = []
    chunks = [echoes[i:i + 10] for i in range(0, len(echoes) - 9, 10)]
    anchors = [min(c, key=probe_round_trip_s) for c in chunks]
    for a, b in zip(anchors, anchors[1:]):
        dt = ((b.host_send_s + b.host_receive_s) - (a.host_send_s + a.host_receive_s)) / 2
        rates.append(((probe_offset_s(b) - probe_offset_s(a)) / dt) * 1e6)
    if rates:
        ppm = statistics.median(rates)
        report.add("§Clock", CLOCK_RATE, abs(ppm) <= CLOCK_RATE_TOLERANCE_PPM,
                   f"{ppm:+.0f} ppm vs the host (median of {len(rates)} spans; spec ±{CLOCK_RATE_TOLERANCE_PPM:.0f} ppm)")
    else:
        report.add("§Clock", CLOCK_RATE, False, f"{len(echoes)} heartbeat echoes: too few to measure the rate")


async def check_robot_base(
    backend: BleakBackendClasses | None,
    *,
    address: str | None = None,
    name: str | None = "lidar-rig-base",
    key: bytes,
    scan_timeout_s: float = 5.0,
) -> ConformanceReport:
    """Run the whole PROTOCOL.md contract against the base at ``address`` (else the one advertising ``name``).

    ``backend``: bleak backend classes (None: the platform's, i.e. the lab).
    Raises :class:`RigError` when the base cannot be reached or refuses the
    correct pairing answer (exit 2); every clause outcome is in the report.
    """
    if len(key) != PAIRING_KEY_BYTES:
        raise RigError(f"robot base pairing key is {len(key)} bytes, expected {PAIRING_KEY_BYTES}")
    target = address or name or f"service {NUS_SERVICE_UUID}"
    report = ConformanceReport(device="robot base", target=target)
    run = _Run(report, key)
    t0 = time.monotonic()

    def reconnect() -> contextlib.AbstractAsyncContextManager[_Link]:
        return _connect(backend, address, name, scan_timeout_s)

    refusals: dict[str, _Reply | None] = {}
    async with contextlib.AsyncExitStack() as stack:
        run.link = await stack.enter_async_context(reconnect())
        try:
            await _pairing_unpaired(run)
            await _pairing_challenge(run, reconnect, stack)
            since = time.monotonic()
            await asyncio.sleep(WATCHDOG_S + 0.1)  # paired, idle, no heartbeat yet: the watchdog must not trip
            if any(m.faults & Fault.WATCHDOG for m in run.l.frames_since(since)):
                run.idle_trip = "tripped while idle"
                await run.l.request(ClearFaults())
            await _commands(run, refusals)
            await _bad_frames(run)
            await _limits(run)
            await _velocity_and_watchdog(run, refusals)
            await _precedence(run, refusals)
            run.l.start_heartbeats()
            await asyncio.sleep(0.15)
            await run.l.request(ClearFaults())
            await run.move_to(run.start_m)
            await _travel_limit(run)
            await run.move_to(run.start_m)
            await run.l.request(SetTravelLimit(-1.0, 1.0))
            _timing(run)
        except BaseException:
            with contextlib.suppress(Exception):
                await run.l.request(Stop())
            raise
        else:
            await run.l.request(Stop())
    report.elapsed_s = time.monotonic() - t0
    return report


# --- command line ---------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Run the robot base's PROTOCOL.md contract against a base and print one pass/fail row per clause. "
        f"It {SPACE}. Exit 0: all pass; 1: a clause failed; 2: unreachable, refused pairing, or bad usage."
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--name", default=None, help="advertised name of the base (default: the rig profile's)")
    where.add_argument("--address", help="BLE address of the base (instead of --name; default: the rig profile's)")
    parser.add_argument("--sim", action="store_true", help="run against the bumble simulator instead of a real base")
    parser.add_argument("--key-file", type=Path, help=f"this rig's 32-byte pairing key (raw, or 64 hex digits); "
                                                      f"default: ${KEY_ENV} (hex), else the rig profile's")
    parser.add_argument("--scan-timeout", type=float, default=5.0, help="seconds to scan for the base (default: %(default)s)")


def read_key(path: Path | None) -> bytes:
    """The pairing key from ``path`` or ``$RIG_BASE_PAIRING_KEY``, as 32 bytes, or one clear error."""
    if path is not None:
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise RigError(f"--key-file {path}: {exc.strerror or exc}") from None
        where = f"--key-file {path}"
    elif os.environ.get(KEY_ENV):
        raw, where = os.environ[KEY_ENV].encode(), f"${KEY_ENV}"
    else:
        raise RigError(f"robot base: no pairing key: give --key-file or set {KEY_ENV} (64 hex digits)")
    if len(raw) == PAIRING_KEY_BYTES:
        return raw
    try:
        key = bytes.fromhex(raw.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        raise RigError(f"{where}: neither {PAIRING_KEY_BYTES} raw bytes nor {2 * PAIRING_KEY_BYTES} hex digits") from None
    if len(key) != PAIRING_KEY_BYTES:
        raise RigError(f"{where}: {len(key)} bytes, expected {PAIRING_KEY_BYTES}")
    return key


async def _check_sim(scan_timeout_s: float) -> ConformanceReport:
    from drivers.robot_base.bumble_backend import VirtualAir
    from drivers.robot_base.simulator import SIM_PAIRING_KEY, RobotBaseSimulator

    air = VirtualAir()
    async with RobotBaseSimulator(air) as sim:
        report = await check_robot_base(air.bleak_backend(), name=sim.config.name, key=SIM_PAIRING_KEY, scan_timeout_s=scan_timeout_s)
    report.target = f"{sim.config.name} (bumble simulator)"
    return report


def check_base(args: argparse.Namespace) -> int:
    """``rig check base``: exit 0 all clauses pass, 1 one failed, 2 (RigError) unreachable or bad usage."""
    if args.scan_timeout <= 0:
        raise RigError(f"--scan-timeout {args.scan_timeout}: must be > 0")
    if args.sim:
        report = asyncio.run(_check_sim(args.scan_timeout))
    else:
        from rig.profile import find_profile

        profile = find_profile(getattr(args, "rig", None))
        b = profile.robot_base
        if args.key_file is None and not os.environ.get(KEY_ENV) and profile.pairing_key_bytes is not None:
            key = profile.pairing_key_bytes
        else:
            key = read_key(args.key_file)
        address = args.address or (None if args.name else b.address)
        name = None if address else (args.name or b.name)
        report = asyncio.run(check_robot_base(None, address=address, name=name, key=key,
                                              scan_timeout_s=args.scan_timeout))
    return print_report(report, args.json)


__all__ = ["CLAUSES", "SPACE", "add_arguments", "check_base", "check_robot_base", "read_key"]

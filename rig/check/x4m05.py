"""``rig check x4m05``: the whole of ``drivers/x4m05/PROTOCOL.md`` run against a device.

For the people who write the ESP32-S3 firmware: every command and its reply,
the error reply for every kind of bad command and their precedence, reply
deadlines, damaged and oversized commands, the framing of every byte the
device sends, the stream against the acknowledged rate, the frame counter and
the device clock. One row per clause; a failing row says what was sent, what
came back and what the spec wanted.

The check does not use the host driver: it writes raw bytes with pyserial (it
must send what the driver never would) and reads with the same
``framing.FrameParser`` and ``messages.decode_device_message``, in one thread,
so that it sees every frame, every reply and every damaged byte in order.
"""

from __future__ import annotations

import argparse
import math
import struct
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import serial

from drivers.x4m05 import framing
from drivers.x4m05 import messages as msg
from rig.check.results import ConformanceReport, print_report
from rig.clock.samples import ProbeSample, probe_round_trip_s
from rig.errors import RigError

DEADLINE_S = 0.1
"""§1: every reply within 100 ms of the command's end byte."""
HOST_TIMEOUT_S = 1.0
"""§1: the host gives up on a reply after 1 s."""
READY_WAIT_S = 5.0
"""§4.7: how long the host pings for PONG READY after opening the port."""
STREAM_FPS = 34
STREAM_AREA_M = (0.5, 3.0)
STREAM_RATE_TOLERANCE = 1e-3
"""§4.3: frame period on the device clock within 0.1 % of 1 / acknowledged rate."""
CLOCK_RATE_TOLERANCE = 2e-3
"""§6: the device µs clock runs within 0.2 % of the host clock (crystals are ±20 ppm; this catches wrong units)."""
PROBES_PER_BURST = 8
TIMER_HZ_SEARCH_MAX = 1_000_000
"""§4.3: the frame-timer clock F is a whole number of Hz up to 1 MHz."""
FLAG_SEQUENCE = int.from_bytes(bytes((0x7D, 0x7E, 0x7F, 0xAF)), "little")
"""A time-request sequence made of flag bytes whose command CRC is a flag too (0x7E): every escape rule at once."""
AREAS_M: tuple[tuple[float, float], ...] = ((0.4, 5.0), (0.5, 3.0), (5.1402, 6.0), (0.0, 9.664), (2.0, 2.01))
"""§4.4 areas the device must snap exactly: the default, the stream's, one where the rounded 0.0514 m bin
picks another first bin, the widest (188 bins) and a one-bin area."""

_DAMAGE = ("crc_errors", "truncated_frames", "oversized_frames", "bad_escapes")


@dataclass
class _Message:
    """One CRC-valid message from the device, in arrival order."""

    order: int
    message: msg.DeviceMessage
    host_s: float
    damaged_before: int
    """Damaged frames the parser had thrown away before this one (to explain counter gaps)."""


@dataclass
class _Probe:
    sample: ProbeSample
    sequence: int
    echoed: int

    @property
    def round_trip_s(self) -> float:
        return probe_round_trip_s(self.sample)


@dataclass
class _Link:
    """The check's raw view of the port: writes bytes, parses everything that comes back, keeps it all."""

    port: serial.Serial
    parser: framing.FrameParser = field(default_factory=framing.FrameParser)
    frames: list[_Message] = field(default_factory=list)
    statuses: list[_Message] = field(default_factory=list)
    replies: list[_Message] = field(default_factory=list)
    """Replies not yet taken by a request."""
    malformed: list[str] = field(default_factory=list)
    reply_times: list[tuple[str, float]] = field(default_factory=list)
    unsolicited: list[str] = field(default_factory=list)
    order: int = 0
    probes_sent: int = 0

    def damage(self) -> int:
        return sum(getattr(self.parser.stats, name) for name in _DAMAGE)

    def pump(self, seconds: float, until: Callable[[], bool] | None = None) -> None:
        """Read and dispatch for up to ``seconds``, returning early once ``until()`` holds."""
        deadline = time.monotonic() + seconds
        while not (until is not None and until()):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            try:
                self.port.timeout = min(remaining, 0.01)
                data = self.port.read(max(1, self.port.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise RigError(f"X4M05 at {self.port.port}: read failed: {exc}") from None
            if data:
                now = time.monotonic()
                for payload in self.parser.feed(data):
                    self._dispatch(payload, now)

    def _dispatch(self, payload: bytes, host_s: float) -> None:
        try:
            message = msg.decode_device_message(payload)
        except msg.MessageError as exc:
            self.malformed.append(str(exc))
            return
        self.order += 1
        item = _Message(self.order, message, host_s, self.damage())
        if isinstance(message, msg.BasebandFrame):
            self.frames.append(item)
        elif isinstance(message, msg.SystemStatus):
            self.statuses.append(item)
        else:
            self.replies.append(item)

    def write(self, data: bytes) -> None:
        try:
            self.port.write(data)
            self.port.flush()
        except (serial.SerialException, OSError) as exc:
            raise RigError(f"X4M05 at {self.port.port}: write failed: {exc}") from None

    def send(self, wire: bytes, what: str) -> _Message | None:
        """Write raw bytes and wait (≤ 1 s) for the one reply; None if none came. Records the reply time."""
        self.pump(0.0)
        for extra in self.replies:
            self.unsolicited.append(f"{_describe(extra.message)} before {what}")
        self.replies.clear()
        self.write(wire)
        sent = time.monotonic()
        self.pump(HOST_TIMEOUT_S, lambda: bool(self.replies))
        if not self.replies:
            return None
        reply = self.replies.pop(0)
        self.reply_times.append((what, reply.host_s - sent))
        return reply

    def request(self, payload: bytes, what: str) -> msg.DeviceMessage | None:
        reply = self.send(framing.encode(payload), what)
        return None if reply is None else reply.message

    def probe(self, sequence: int) -> _Probe | None:
        """One time request: t0 just before writing, t3 when the reply is parsed (§4.6)."""
        self.probes_sent += 1
        t0 = time.monotonic()
        reply = self.send(framing.encode(msg.encode_time_request(sequence)), f"TIME REQUEST #{sequence}")
        if reply is None or not isinstance(reply.message, msg.TimeReply):
            return None
        r = reply.message
        return _Probe(ProbeSample(t0, r.receive_us / 1e6, r.transmit_us / 1e6, reply.host_s), sequence, r.sequence)


def _describe(message: msg.DeviceMessage | None) -> str:
    if message is None:
        return f"no reply within {HOST_TIMEOUT_S:g} s"
    if isinstance(message, msg.ErrorReply):
        return f"ERROR {message.name}"
    if isinstance(message, msg.Ack):
        if message.parameter is None:
            return "ACK"
        values = ", ".join(f"{v:.7g}" for v in message.values)
        return f"ACK 0x{message.parameter:02X} ({values}{'' if message.bins is None else f', {message.bins} bins'})"
    if isinstance(message, msg.Pong):
        return f"PONG 0x{message.value:08X}"
    if isinstance(message, msg.StringReply):
        return f"REPLY {message.text!r}"
    if isinstance(message, msg.TimeReply):
        return f"TIME REPLY #{message.sequence}"
    return type(message).__name__


def _hex(payload: bytes) -> str:
    return payload.hex(" ") if len(payload) <= 16 else f"{payload[:8].hex(' ')} … ({len(payload)} bytes)"


def _fps(value: float) -> bytes:
    return msg.encode_set_fps(value)


def _x4(action: int, parameter: int, tail: bytes = b"") -> bytes:
    return struct.pack("<BBI", msg.Command.X4DRIVER, action, parameter) + tail


def _expect_errors(link: _Link, cases: Sequence[tuple[str, bytes, msg.ErrorCode]]) -> tuple[bool, str]:
    """Send each bad command; the first that is not answered with its error fails the clause."""
    for label, payload, code in cases:
        reply = link.request(payload, label)
        if not (isinstance(reply, msg.ErrorReply) and reply.code == code):
            return False, f"{label} [{_hex(payload)}]: {_describe(reply)}, expected ERROR {code.name}"
    names = sorted({code.name for _, _, code in cases})
    return True, f"{len(cases)} bad commands → {', '.join(names)}"


def _dropped_then_marker(link: _Link, label: str, wire: bytes) -> tuple[bool, str]:
    """Send damaged bytes, then a firmware-version request: its REPLY must be the first (and only) reply."""
    reply = link.send(wire + framing.encode(msg.encode_get_firmware_version()), f"{label} + version")
    first = None if reply is None else reply.message
    if isinstance(first, msg.StringReply):
        return True, ""
    return False, f"{label}: first reply {_describe(first)}, expected it dropped and the next command's REPLY"


# --- clauses -------------------------------------------------------------------------------


def _boot(link: _Link, report: ConformanceReport, ready_wait_s: float) -> None:
    """§4.7: opening the port flushes input, so readiness comes from PONG; a READY status seen is checked too."""
    ping = msg.encode_ping()
    first = link.request(ping, "PING")
    if first is None:
        raise RigError(f"X4M05 at {link.port.port}: no reply to PING within {HOST_TIMEOUT_S:g} s "
                       "(device unreachable: is the firmware running?)")
    not_ready_s, busy = 0.0, "not observed"
    started = time.monotonic()
    reply = first
    while isinstance(reply, msg.Pong) and reply.value == msg.PONG_NOT_READY:
        if busy == "not observed":
            stop = link.request(msg.encode_set_mode(msg.SensorMode.STOP), "SET MODE STOP while not ready")
            busy = "BUSY" if isinstance(stop, msg.ErrorReply) and stop.code == msg.ErrorCode.BUSY else _describe(stop)
        if time.monotonic() - started > ready_wait_s:
            break
        link.pump(0.1)
        reply = link.request(ping, "PING")
        not_ready_s = time.monotonic() - started
    ready = isinstance(reply, msg.Pong) and reply.value == msg.PONG_READY
    report.add("§4.1 ping", "PING → PONG READY (0xAAEEAEEA)", ready,
               f"{_describe(reply)}" + (f" after {not_ready_s:.2f} s NOT_READY" if not_ready_s else "")
               + ("" if ready else ", expected PONG 0xAAEEAEEA"))
    link.pump(0.05)
    codes = [s.message.code for s in link.statuses]  # type: ignore[union-attr]
    if not_ready_s and busy != "BUSY":
        ok, detail = False, f"while PONG said NOT_READY, SET MODE got {busy}, expected ERROR BUSY"
    elif not codes:
        ok, detail = True, ("not observed (sent before the port was opened, as usual on USB); "
                            "readiness taken from PONG" + ("; X4 commands BUSY while NOT_READY" if not_ready_s else ""))
    else:
        ok = codes[-1] == msg.SystemCode.READY and all(c in (msg.SystemCode.BOOTING, msg.SystemCode.READY) for c in codes)
        detail = "seen: " + ", ".join(f"0x{c:02X}" for c in codes) + ("" if ok else ", expected …, READY 0x11")
        if not_ready_s:
            detail += "; X4 commands BUSY while NOT_READY"
    report.add("§4.7 boot status", "SYSTEM STATUS READY once the X4 is up; BUSY before", ok, detail)


def _ping_errors(link: _Link, report: ConformanceReport) -> None:
    ok, detail = _expect_errors(link, [
        ("wrong ping value", struct.pack("<BI", msg.Command.PING, 0x12345678), msg.ErrorCode.INVALID_PARAMETER),
        ("ping of 4 bytes", msg.encode_ping()[:4], msg.ErrorCode.INVALID_LENGTH),
        ("ping of 6 bytes", msg.encode_ping() + b"\x00", msg.ErrorCode.INVALID_LENGTH),
    ])
    report.add("§4.1 ping errors", "wrong value / length", ok, detail)


def _firmware_version(link: _Link, report: ConformanceReport) -> None:
    reply = link.request(msg.encode_get_firmware_version(), "GET INFO VERSION")
    ok = isinstance(reply, msg.StringReply) and reply.info_code == msg.INFO_FIRMWARE_VERSION and bool(reply.text) \
        and reply.text.isascii() and reply.text.isprintable()
    report.add("§4.2 firmware version", "GET SYSTEM INFO VERSION → REPLY string", ok,
               _describe(reply) if ok else f"{_describe(reply)}, expected REPLY 0x13 with info 0x03 and printable ASCII")
    dir_cmd = msg.Command.DIR_COMMAND
    ok, detail = _expect_errors(link, [
        ("info code 0x07", bytes((dir_cmd, msg.DIR_GET_SYSTEM_INFO, 0x07)), msg.ErrorCode.NOT_RECOGNIZED),
        ("direct command 0x12", bytes((dir_cmd, 0x12, msg.INFO_FIRMWARE_VERSION)), msg.ErrorCode.NOT_RECOGNIZED),
        ("2-byte direct command", bytes((dir_cmd, msg.DIR_GET_SYSTEM_INFO)), msg.ErrorCode.INVALID_LENGTH),
        ("4-byte version request", msg.encode_get_firmware_version() + b"\x00", msg.ErrorCode.INVALID_LENGTH),
    ])
    report.add("§4.2 version errors", "unknown info / sub-command, wrong length", ok, detail)


def _unknown_codes(link: _Link, report: ConformanceReport) -> None:
    codes = (0x00, 0x02, 0x11, 0x30, 0x51, 0x7E, 0xD1, 0xFF)
    cases = [(f"code 0x{c:02X}", bytes((c,)), msg.ErrorCode.NOT_RECOGNIZED) for c in codes]
    cases.append(("code 0x02 with 100 bytes", bytes((0x02,)) + bytes(range(100)), msg.ErrorCode.NOT_RECOGNIZED))
    ok, detail = _expect_errors(link, cases)
    report.add("§4.8 unknown codes", "unknown message codes → NOT_RECOGNIZED", ok, detail)


def _host_framing(link: _Link, report: ConformanceReport) -> None:
    """§2 from the device's side: escapes undone, damaged commands dropped silently, the 4096-byte limit."""
    probe = link.probe(FLAG_SEQUENCE)
    ok = probe is not None and probe.echoed == FLAG_SEQUENCE
    detail = (f"sequence 0x{FLAG_SEQUENCE:08X} (bytes 7D 7E 7F AF, CRC 7E) echoed" if ok else
              f"time request with escaped bytes 7D 7E 7F and an escaped CRC: "
              f"{'no reply' if probe is None else f'echoed 0x{probe.echoed:08X}'}, expected 0x{FLAG_SEQUENCE:08X}")
    report.add("§2 escaped commands", "flag bytes in payload and CRC", ok, detail)

    ping = framing.encode(msg.encode_ping())
    bad_crc = ping[:-2] + bytes((ping[-2] ^ 0x01,)) + ping[-1:]
    bad_escape = ping[:2] + bytes((framing.ESC, 0x41)) + ping[2:]
    cases = [
        ("bytes outside frames", b"ESP-ROM:esp32s3-20210327\r\nrst:0x1\r\n"),
        ("ping with a wrong CRC", bad_crc),
        ("ping with ESC + 0x41", bad_escape),
        ("truncated ping (no end byte)", ping[: len(ping) // 2]),
        ("empty frame 7D 7E", bytes((framing.START, framing.END))),
        ("CRC-only frame", bytes((framing.START, framing.ESC, framing.START, framing.END))),
    ]
    for label, wire in cases:
        ok, detail = _dropped_then_marker(link, label, wire)
        if not ok:
            break
    else:
        detail = f"{len(cases)} kinds dropped silently, the next command answered"
    report.add("§2 damaged commands", "bad CRC, bad escape, truncated, empty, garbage", ok, detail)

    limit = framing.DEFAULT_MAX_PAYLOAD
    largest = bytes((msg.Command.PING,)) + bytes((framing.START,)) * (limit - 1)  # 8 kB once escaped
    reply = link.request(largest, f"{limit}-byte ping")
    ok = isinstance(reply, msg.ErrorReply) and reply.code == msg.ErrorCode.INVALID_LENGTH
    detail = f"{limit}-byte command (escaped to {len(framing.encode(largest))} bytes) → {_describe(reply)}"
    if not ok:
        detail += ", expected ERROR INVALID_LENGTH"
    else:
        ok, drop = _dropped_then_marker(link, f"{limit + 1}-byte ping", framing.encode(largest + b"\x00"))
        detail += f"; {limit + 1} bytes dropped" if ok else f"; {drop}"
    report.add("§2 payload limit", f"≤ {limit} bytes (CRC not counted) answered, more dropped", ok, detail)


def _fps_sweep(link: _Link, report: ConformanceReport) -> None:
    acks: dict[int, float] = {}
    failure = ""
    for fps in range(msg.FPS_MIN, msg.FPS_MAX + 1):
        reply = link.request(_fps(float(fps)), f"SET FPS {fps}")
        if not (isinstance(reply, msg.Ack) and reply.parameter == msg.X4Parameter.FPS):
            failure = f"fps {fps}: {_describe(reply)}, expected ACK 0x10 with the actual rate"
            break
        acks[fps] = reply.values[0]
        if not abs(acks[fps] - fps) <= msg.FPS_TOLERANCE * fps:
            failure = f"fps {fps}: acked {acks[fps]:.6g} Hz, more than {msg.FPS_TOLERANCE:.0%} off"
            break
    report.add("§4.3 fps ack", f"SET FPS 1…34 → ACK actual rate within {msg.FPS_TOLERANCE:.0%}", not failure,
               failure or f"34 rates acked, e.g. 17 → {acks[17]:.6g} Hz, 32 → {acks[32]:.6g} Hz")
    if failure:
        report.add("§4.3 fps rounding", "actual = F / round-half-up(F / fps)", False, "no complete fps sweep")
        return
    timer_hz = _fit_timer_hz(acks)
    if timer_hz is None:
        hint = f"fps 32 acked {acks[32]:.6g} Hz (1040 Hz timer: 33 ticks → {msg.actual_frame_rate(32, 1040):.6g})"
        report.add("§4.3 fps rounding", "actual = F / round-half-up(F / fps)", False,
                   f"no whole-Hz timer clock ≤ {TIMER_HZ_SEARCH_MAX} fits all 34 acks; {hint}")
    else:
        report.add("§4.3 fps rounding", "actual = F / round-half-up(F / fps)", True,
                   f"all 34 acks fit F = {timer_hz} Hz (32 fps → {msg.timer_ticks(32, timer_hz)} ticks)")


def _fit_timer_hz(acks: dict[int, float]) -> int | None:
    """The smallest whole-Hz timer clock F for which every ack is f32(F / ticks), ticks rounded half up."""
    candidates = np.arange(msg.FPS_MAX, TIMER_HZ_SEARCH_MAX + 1, dtype=np.int64)
    for fps in sorted(acks, reverse=True):
        ticks = (2 * candidates + fps) // (2 * fps)
        candidates = candidates[(candidates / ticks).astype(np.float32) == np.float32(acks[fps])]
        if candidates.size == 0:
            return None
    return int(candidates[0])


def _fps_errors(link: _Link, report: ConformanceReport) -> None:
    bad = msg.ErrorCode.INVALID_PARAMETER
    ok, detail = _expect_errors(link, [
        ("fps 0", _fps(0.0), bad), ("fps 35", _fps(35.0), bad), ("fps 17.5", _fps(17.5), bad),
        ("fps -1", _fps(-1.0), bad), ("fps NaN", _fps(math.nan), bad), ("fps inf", _fps(math.inf), bad),
        ("fps command of 9 bytes", _fps(17.0)[:9], msg.ErrorCode.INVALID_LENGTH),
        ("fps command of 11 bytes", _fps(17.0) + b"\x00", msg.ErrorCode.INVALID_LENGTH),
    ])
    report.add("§4.3 fps errors", "out of range / not whole / wrong length", ok, detail)


def _set_area(link: _Link, start: float, end: float) -> msg.DeviceMessage | None:
    return link.request(msg.encode_set_frame_area(start, end), f"SET AREA {start:g}–{end:g}")


def _expected_area(start: float, end: float) -> tuple[float, float, int]:
    """§4.4 from the f32 values the command carries."""
    return msg.quantise_frame_area(float(np.float32(start)), float(np.float32(end)))


def _frame_areas(link: _Link, report: ConformanceReport) -> None:
    failure = ""
    for start, end in AREAS_M:
        reply = _set_area(link, start, end)
        want = _expected_area(start, end)
        got = (reply.values[0], reply.values[1], reply.bins) if isinstance(reply, msg.Ack) \
            and reply.parameter == msg.X4Parameter.FRAME_AREA else None
        if got is None or got[2] != want[2] or abs(got[0] - want[0]) > 2e-6 or abs(got[1] - want[1]) > 2e-6:
            failure = (f"{start:g}–{end:g} m: {_describe(reply)}, expected ACK 0x14 "
                       f"({want[0]:.7g}, {want[1]:.7g}, {want[2]} bins)")
            break
    report.add("§4.4 frame area ack", "applied start/end/bins = exact bin formula", not failure,
               failure or f"{len(AREAS_M)} areas snapped exactly, incl. 0–9.664 m → {msg.MAX_BINS} bins")
    bad = msg.ErrorCode.INVALID_PARAMETER
    area = msg.encode_set_frame_area
    ok, detail = _expect_errors(link, [
        ("0–9.67 m (189 bins)", area(0.0, 9.67), bad), ("start -0.1 m", area(-0.1, 2.0), bad),
        ("end = start", area(2.0, 2.0), bad), ("end < start", area(3.0, 2.0), bad),
        ("start NaN", area(math.nan, 2.0), bad), ("end inf", area(0.5, math.inf), bad),
        ("area command of 13 bytes", area(0.5, 3.0)[:13], msg.ErrorCode.INVALID_LENGTH),
        ("area command of 15 bytes", area(0.5, 3.0) + b"\x00", msg.ErrorCode.INVALID_LENGTH),
    ])
    report.add("§4.4 frame area errors", "> 188 bins / negative / empty / not finite / wrong length", ok, detail)


def _mode_errors(link: _Link) -> tuple[bool, str]:
    mode = msg.Command.MOD_SETMODE
    return _expect_errors(link, [
        ("unknown mode 0x02", bytes((mode, 0x02)), msg.ErrorCode.INVALID_PARAMETER),
        ("1-byte set mode", bytes((mode,)), msg.ErrorCode.INVALID_LENGTH),
        ("3-byte set mode", bytes((mode, msg.SensorMode.RUN, 0x00)), msg.ErrorCode.INVALID_LENGTH),
    ])


def _streaming_errors(link: _Link) -> tuple[bool, str]:
    """§4.5 and §4.8 while streaming: NOT_RECOGNIZED, then INVALID_LENGTH, then NOT_STOPPED, then INVALID_PARAMETER."""
    fps_id, area_id, SET = msg.X4Parameter.FPS, msg.X4Parameter.FRAME_AREA, msg.X4DriverAction.SET
    return _expect_errors(link, [
        ("fps 17 while streaming", _fps(17.0), msg.ErrorCode.NOT_STOPPED),
        ("area 0.5–3 m while streaming", msg.encode_set_frame_area(0.5, 3.0), msg.ErrorCode.NOT_STOPPED),
        ("fps 99 while streaming", _fps(99.0), msg.ErrorCode.NOT_STOPPED),
        ("area -1–0 m while streaming", msg.encode_set_frame_area(-1.0, 0.0), msg.ErrorCode.NOT_STOPPED),
        ("11-byte fps while streaming", _fps(17.0) + b"\x00", msg.ErrorCode.INVALID_LENGTH),
        ("13-byte area while streaming", msg.encode_set_frame_area(0.5, 3.0)[:13], msg.ErrorCode.INVALID_LENGTH),
        ("3-byte X4 driver command", _x4(SET, fps_id)[:3], msg.ErrorCode.INVALID_LENGTH),
        ("X4 driver GET fps", _x4(msg.X4DriverAction.GET, fps_id, struct.pack("<f", 17.0)), msg.ErrorCode.NOT_RECOGNIZED),
        ("X4 parameter 0x99, 3 bytes of value", _x4(SET, 0x99, b"\x00\x00\x00"), msg.ErrorCode.NOT_RECOGNIZED),
        ("version request of 4 bytes, info 0x07", bytes((msg.Command.DIR_COMMAND, msg.DIR_GET_SYSTEM_INFO, 0x07, 0)),
         msg.ErrorCode.NOT_RECOGNIZED),
        ("area while streaming, 15 bytes", _x4(SET, area_id, struct.pack("<ff", 0.5, 3.0) + b"\x00"),
         msg.ErrorCode.INVALID_LENGTH),
    ])


def _probe_burst(link: _Link, probes: list[_Probe], sequence: int) -> int:
    for _ in range(PROBES_PER_BURST):
        sequence += 1
        probe = link.probe(sequence)
        if probe is not None:
            probes.append(probe)
    return sequence


@dataclass
class _Run:
    """One RUN … STOP period: the frames between the RUN command's write and the STOP's ACK."""

    after_order: int
    until_order: int = 1 << 62

    def frames(self, link: _Link) -> list[_Message]:
        return [f for f in link.frames if self.after_order < f.order < self.until_order]


def _stream(link: _Link, report: ConformanceReport, stream_s: float) -> None:
    """Configure, bounce bad values, stream, probe the clock, stop, restart; then judge frames and clock."""
    fps_ack = link.request(_fps(float(STREAM_FPS)), f"SET FPS {STREAM_FPS}")
    area_ack = _set_area(link, *STREAM_AREA_M)
    if not (isinstance(fps_ack, msg.Ack) and fps_ack.values and isinstance(area_ack, msg.Ack) and area_ack.bins):
        report.add("§5 stream", f"{STREAM_FPS} fps over {STREAM_AREA_M[0]}–{STREAM_AREA_M[1]} m", False,
                   f"not configured: fps {_describe(fps_ack)}, area {_describe(area_ack)}")
        return
    rate = fps_ack.values[0]
    applied_start, bins = area_ack.values[0], area_ack.bins
    rejected = [_describe(link.request(_fps(35.0), "SET FPS 35")), _describe(_set_area(link, 0.0, 9.67))]
    mode_ok, mode_detail = _mode_errors(link)
    idle_frames = len(link.frames)

    probes: list[_Probe] = []
    sequence = _probe_burst(link, probes, 1000)
    burst_a = list(probes)
    run_order = link.order
    run = link.request(msg.encode_set_mode(msg.SensorMode.RUN), "SET MODE RUN")
    runs = [_Run(run_order)]
    mode_replies = [("RUN", run)]
    started = time.monotonic()
    errors_ok, errors_detail = _streaming_errors(link)
    mode_replies.append(("RUN while running", link.request(msg.encode_set_mode(msg.SensorMode.RUN), "SET MODE RUN again")))
    while time.monotonic() - started < stream_s:
        link.pump(0.25)
        sequence += 1
        probe = link.probe(sequence)
        if probe is not None:
            probes.append(probe)
    burst_start = len(probes)
    sequence = _probe_burst(link, probes, sequence)
    burst_b = probes[burst_start:]
    stop = link.send(framing.encode(msg.encode_set_mode(msg.SensorMode.STOP)), "SET MODE STOP")
    mode_replies.append(("STOP", None if stop is None else stop.message))
    runs[0].until_order = stop.order if stop is not None else link.order + 1
    link.pump(max(3.0 / rate, 0.1))
    link.request(msg.encode_ping(), "PING after STOP")
    after_stop = len([f for f in link.frames if f.order > runs[0].until_order])

    second = _Run(link.order)
    mode_replies.append(("RUN again", link.request(msg.encode_set_mode(msg.SensorMode.RUN), "SET MODE RUN (2)")))
    link.pump(HOST_TIMEOUT_S, lambda: len(second.frames(link)) >= 3)
    idle = link.send(framing.encode(msg.encode_set_mode(msg.SensorMode.IDLE)), "SET MODE IDLE")
    mode_replies.append(("IDLE", None if idle is None else idle.message))
    second.until_order = idle.order if idle is not None else link.order + 1
    runs.append(second)
    link.pump(max(3.0 / rate, 0.1))
    mode_replies.append(("STOP while stopped", link.request(msg.encode_set_mode(msg.SensorMode.STOP), "SET MODE STOP (2)")))

    # §4.5 set mode
    bad = [f"{name}: {_describe(r)}" for name, r in mode_replies if not (isinstance(r, msg.Ack) and r.parameter is None)]
    stray = len(link.frames) - sum(len(r.frames(link)) for r in runs)
    if bad:
        ok, detail = False, f"{bad[0]}, expected bare ACK 0x10"
    elif not mode_ok:
        ok, detail = False, mode_detail
    elif idle_frames or stray:
        ok, detail = False, (f"{idle_frames + stray} frame(s) outside RUN…STOP"
                             + (f" ({after_stop} after the STOP's ACK)" if after_stop else ""))
    else:
        ok, detail = True, f"RUN/RUN/STOP/RUN/IDLE/STOP acked, no frame after STOP's ACK; {mode_detail}"
    report.add("§4.5 set mode", "RUN, STOP, IDLE → bare ACK; unknown mode → INVALID_PARAMETER", ok, detail)
    report.add("§4.8 error precedence", "while streaming: NOT_RECOGNIZED > INVALID_LENGTH > NOT_STOPPED > PARAMETER",
               errors_ok, errors_detail)
    _judge_frames(link, report, runs, rate, applied_start, bins, rejected)
    _judge_clock(link, report, probes, burst_a, burst_b)


def _judge_frames(link: _Link, report: ConformanceReport, runs: list[_Run], rate: float, applied_start: float,
                  bins: int, rejected: list[str]) -> None:
    first_run = runs[0].frames(link)
    frames = [f.message for f in link.frames]
    wrong = ""
    for f in frames:
        assert isinstance(f, msg.BasebandFrame)
        problems = []
        if f.iq.size != bins:
            problems.append(f"{f.iq.size} bins, not the acked {bins}")
        if abs(f.range_offset_m - applied_start) > 2e-6:
            problems.append(f"range offset {f.range_offset_m:.6g} m, not the applied start {applied_start:.6g}")
        if f.bin_length_m != np.float32(msg.BIN_LENGTH_M):
            problems.append(f"bin length {f.bin_length_m!r}, not f32({msg.BIN_LENGTH_M!r})")
        if f.sampling_hz != np.float32(msg.BASEBAND_HZ):
            problems.append(f"sampling {f.sampling_hz:.6g} Hz, not 2.916e9")
        if f.carrier_hz not in (np.float32(7.29e9), np.float32(8.748e9)):
            problems.append(f"carrier {f.carrier_hz:.6g} Hz, not 7.29e9 or 8.748e9")
        if problems:
            wrong = f"frame {f.frame_counter}: " + "; ".join(problems)
            if rejected:
                wrong += f" (after bad fps/area were answered {', '.join(rejected)})"
            break
    enough = len(first_run) >= 10
    report.add("§5 frame layout", "bins, offset, bin length, fs, carrier as acked", enough and not wrong,
               wrong or (f"{len(frames)} frames of {bins} bins from {applied_start:.4f} m; bad fps/area left them as set"
                         if enough else f"only {len(first_run)} frames in the first run"))

    counter_problem, skipped = "", 0
    for run in runs:
        items = run.frames(link)
        for a, b in zip(items, items[1:]):
            missing = (b.message.frame_counter - a.message.frame_counter - 1) & 0xFFFFFFFF  # type: ignore[union-attr]
            explained = b.damaged_before - a.damaged_before
            if missing > explained:
                skipped += missing - explained
                counter_problem = counter_problem or (
                    f"{a.message.frame_counter} → {b.message.frame_counter} "  # type: ignore[union-attr]
                    f"with {explained} damaged frame(s) between")
    second = runs[1].frames(link) if len(runs) > 1 else []
    if first_run and second:
        last, nxt = first_run[-1].message.frame_counter, second[0].message.frame_counter  # type: ignore[union-attr]
        if not 0 < (nxt - last) & 0xFFFFFFFF < 1 << 31:
            counter_problem = counter_problem or f"restart began at {nxt} after {last}: counter reset by RUN"
    elif not second:
        counter_problem = counter_problem or "no frame after the second RUN"
    report.add("§5 frame counter", "+1 per frame, not reset by RUN", not counter_problem and enough,
               (f"{skipped} value(s) skipped: first {counter_problem}" if skipped else counter_problem) or
               (f"{len(first_run)} + {len(second)} frames contiguous across STOP/RUN" if enough else "too few frames"))

    pairs = [(a.message, b.message) for a, b in zip(first_run, first_run[1:])
             if (b.message.frame_counter - a.message.frame_counter) & 0xFFFFFFFF == 1]  # type: ignore[union-attr]
    periods = np.array([(b.timestamp_us - a.timestamp_us) / 1e6 for a, b in pairs])  # type: ignore[union-attr]
    if periods.size < 10:
        report.add("§4.3 stream rate", "frame period on the device clock = 1 / acked rate", False,
                   f"only {periods.size} consecutive frame pairs")
    else:
        measured = 1.0 / float(periods.mean())
        error = measured / rate - 1.0
        ok = abs(error) <= STREAM_RATE_TOLERANCE
        report.add("§4.3 stream rate", "frame period on the device clock = 1 / acked rate", ok,
                   f"{measured:.5f} Hz over {periods.size} periods vs acked {rate:.5f} Hz ({error * 1e6:+.0f} ppm, "
                   f"limit ±{STREAM_RATE_TOLERANCE * 1e6:.0f})")


def _valid_probes(probes: list[_Probe]) -> tuple[list[_Probe], list[str]]:
    """Probes not involved in a monotonicity violation, and the violations (§4.6)."""
    bad: set[int] = set()
    problems: list[str] = []
    for i, p in enumerate(probes):
        s = p.sample
        if s.device_send_s < s.device_receive_s:
            bad.add(i)
            problems.append(f"#{p.sequence}: t2 {s.device_send_s:.6f} < t1 {s.device_receive_s:.6f}")
        if i and s.device_receive_s < probes[i - 1].sample.device_send_s:
            bad.update((i - 1, i))
            problems.append(f"#{p.sequence}: t1 {s.device_receive_s:.6f} s before the previous reply's t2 "
                            f"{probes[i - 1].sample.device_send_s:.6f} s")
    return [p for i, p in enumerate(probes) if i not in bad], problems


def _judge_clock(link: _Link, report: ConformanceReport, probes: list[_Probe], burst_a: list[_Probe],
                 burst_b: list[_Probe]) -> None:
    valid, problems = _valid_probes(probes)
    stamps = [f.message.timestamp_us for f in link.frames]  # type: ignore[union-attr]
    back = next((i for i in range(1, len(stamps)) if stamps[i] <= stamps[i - 1]), None)
    if back is not None:
        problems.append(f"frame timestamp {stamps[back]} µs after {stamps[back - 1]} µs")
    report.add("§4.6 clock monotonic", "t1 ≤ t2 ≤ next t1; frame stamps increase", not problems and len(probes) > 1,
               problems[0] + (f" (+{len(problems) - 1} more)" if len(problems) > 1 else "") if problems else
               f"{len(probes)} time replies and {len(stamps)} frame stamps in order")

    sent = link.probes_sent - 1  # the escaped-sequence probe is judged under §2
    echo = next((p for p in probes if p.echoed != p.sequence), None)
    slow = max((p.sample.device_send_s - p.sample.device_receive_s for p in valid), default=0.0)
    ok = echo is None and slow <= DEADLINE_S and len(probes) == sent
    report.add("§4.6 time request", "21-byte TIME REPLY, sequence echoed, t2 − t1 ≤ 100 ms", ok,
               f"#{echo.sequence} answered as #{echo.echoed}" if echo else
               f"{len(probes)} of {sent} requests answered, t2 − t1 ≤ {slow * 1e3:.2f} ms"
               + ("" if ok else f" (limit {DEADLINE_S * 1e3:.0f} ms, all answered)"))

    good = set(id(p) for p in valid)
    a = [p for p in burst_a if id(p) in good]
    b = [p for p in burst_b if id(p) in good]
    if not a or not b:
        report.add("§6 device clock rate", "µs clock vs host clock", False, "no valid time replies to compare")
        return
    pa, pb = min(a, key=lambda p: p.round_trip_s), min(b, key=lambda p: p.round_trip_s)

    def midpoints(p: _Probe) -> tuple[float, float]:
        s = p.sample
        return (s.host_send_s + s.host_receive_s) / 2, (s.device_receive_s + s.device_send_s) / 2

    (ha, da), (hb, db) = midpoints(pa), midpoints(pb)
    span = hb - ha
    rate = (db - da) / span
    uncertainty = (pa.round_trip_s + pb.round_trip_s) / 2 / span
    ok = abs(rate - 1.0) <= CLOCK_RATE_TOLERANCE + uncertainty
    report.add("§6 device clock rate", "µs clock vs host clock (NTP, best probes)", ok,
               f"{(rate - 1) * 1e6:+.0f} ± {uncertainty * 1e6:.0f} ppm over {span:.1f} s "
               f"(limit ±{CLOCK_RATE_TOLERANCE * 1e6:.0f} ppm)")


def _judge_link(link: _Link, report: ConformanceReport, garbage_at_boot: int) -> None:
    stats = link.parser.stats
    damage = {name: getattr(stats, name) for name in _DAMAGE if getattr(stats, name)}
    garbage = stats.garbage_bytes - garbage_at_boot
    if garbage:
        damage["garbage_bytes"] = garbage
    ok = not damage and not link.malformed
    detail = (f"{stats.frames} messages ({len(link.frames)} baseband frames), none damaged or malformed" if ok else
              ", ".join(f"{k} {v}" for k, v in damage.items()) +
              (f"; malformed: {link.malformed[0]}" if link.malformed else ""))
    report.add("§2 device framing", "CRC, escapes, lengths of every device frame", ok, detail.lstrip(", "))
    late = [(what, s) for what, s in link.reply_times if s > DEADLINE_S]
    worst = max(link.reply_times, key=lambda t: t[1], default=("", 0.0))
    extra = link.unsolicited
    ok = not late and not extra
    if late:
        detail = f"{len(late)} late, worst {worst[0]} after {worst[1] * 1e3:.0f} ms (deadline {DEADLINE_S * 1e3:.0f} ms)"
    elif extra:
        detail = f"{len(extra)} extra reply(ies): {extra[0]}"
    else:
        detail = f"{len(link.reply_times)} replies, slowest {worst[1] * 1e3:.1f} ms ({worst[0]})"
    report.add("§1 replies", "exactly one reply per command, within 100 ms", ok, detail)


# --- entry points ------------------------------------------------------------------------------


def check_port(port: str, *, stream_s: float = 3.0, ready_wait_s: float = READY_WAIT_S) -> ConformanceReport:
    """Run every clause of PROTOCOL.md against the device at ``port``; RigError if it cannot be reached."""
    report = ConformanceReport("X4M05 on ESP32-S3", port)
    started = time.monotonic()
    try:
        handle = serial.Serial(port, 921_600, timeout=0.01, write_timeout=2.0)
    except (serial.SerialException, OSError) as exc:
        raise RigError(f"X4M05: cannot open {port}: {exc}") from None
    with handle:
        link = _Link(handle)
        _boot(link, report, ready_wait_s)
        garbage_at_boot = link.parser.stats.garbage_bytes
        _ping_errors(link, report)
        _firmware_version(link, report)
        _unknown_codes(link, report)
        _host_framing(link, report)
        _fps_sweep(link, report)
        _fps_errors(link, report)
        _frame_areas(link, report)
        _stream(link, report, stream_s)
        _judge_link(link, report, garbage_at_boot)
    report.elapsed_s = time.monotonic() - started
    return report


@contextmanager
def simulated_device(defects: Sequence[str] = (), boot_s: float = 0.3) -> Iterator[str]:
    """The firmware emulator on a pty, fed by a one-person scene; yields the port to check.

    ``boot_s`` keeps the X4 'initialising' after the port opens, so the NOT_READY path and the
    READY status are exercised too.
    """
    from drivers.sim.scene import scene_for_trial
    from drivers.x4m05.emulator import X4M05Emulator

    scene = scene_for_trial(distance_m=2.0, speed_m_s=0.0, rate_bpm=15.0, seed=0)
    try:
        emulator = X4M05Emulator(scene, defects=defects, boot_s=boot_s)
    except ValueError as exc:
        raise RigError(str(exc)) from None
    with emulator:
        yield emulator.port


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from drivers.x4m05.emulator import DEFECTS

    where = parser.add_mutually_exclusive_group()
    where.add_argument("--port", help="serial device of the ESP32-S3 (default: the board the rig profile names)")
    where.add_argument("--usb-serial", metavar="SERIAL", help="pick the ESP32-S3 with this USB serial number")
    where.add_argument("--sim", action="store_true", help="check the firmware emulator on a simulated scene")
    parser.add_argument("--sim-defect", action="append", default=[], choices=sorted(DEFECTS), metavar="DEFECT",
                        help="with --sim: build the emulator with this firmware bug (repeatable): "
                        + "; ".join(f"{k}: {v}" for k, v in DEFECTS.items()).replace("%", "%%"))  # argparse formats help
    parser.add_argument("--stream-s", type=float, default=3.0, help="streaming time to judge, s (default 3)")


def _profile_port(args: argparse.Namespace) -> str:
    """The board the rig profile names (``--usb-serial`` overriding its serial), found as ``rig run`` finds it."""
    import dataclasses

    from rig.connect import find_x4m05_port
    from rig.device_set import lab_places
    from rig.profile import find_profile

    profile = find_profile(getattr(args, "rig", None))
    if args.usb_serial:
        profile = dataclasses.replace(profile, radar=dataclasses.replace(profile.radar, usb_serial=args.usb_serial,
                                                                           port=None))
    return find_x4m05_port(lab_places(), profile).device


def check_x4m05(args: argparse.Namespace) -> int:
    """``rig check x4m05``: 0 all clauses pass, 1 one failed; RigError (exit 2) when unreachable."""
    if args.sim_defect and not args.sim:
        raise RigError("--sim-defect needs --sim")
    if not (math.isfinite(args.stream_s) and 1.0 <= args.stream_s <= 600.0):
        raise RigError(f"--stream-s {args.stream_s:g}: must be 1–600 s (the rate needs ≥ 10 frame periods)")
    if args.sim:
        with simulated_device(args.sim_defect) as port:
            report = check_port(port, stream_s=args.stream_s)
        report.target = f"{port} (emulator{', defects ' + ', '.join(args.sim_defect) if args.sim_defect else ''})"
    else:
        report = check_port(args.port or _profile_port(args), stream_s=args.stream_s)
    return print_report(report, args.json)

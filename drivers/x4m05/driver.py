"""Host driver for the X4M05 radar behind an ESP32-S3 on USB serial (PROTOCOL.md).

One reader thread owns the port: it de-frames bytes (resynchronising after
garbage and damage, counting each kind), turns baseband frames into
:class:`X4Frame` dataclasses stamped with the host receive time, routes
replies to the one command waiting for them, watches for a stalled stream and
notices a vanished port. Commands are request/response with a timeout, so a
dead or silent device produces a one-line :class:`RigError`, never a hang.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import serial
import serial.tools.list_ports

from drivers.x4m05 import framing
from drivers.x4m05 import messages as msg
from rig.clock.samples import ProbeSample
from rig.errors import RigError

log = logging.getLogger(__name__)

ESP32S3_USB_VID = 0x303A
ESP32S3_USB_PID = 0x1001
"""Espressif's VID and the ESP32-S3 native USB-Serial/JTAG PID."""


def find_port(vid: int = ESP32S3_USB_VID, pid: int = ESP32S3_USB_PID, serial_number: str | None = None) -> str:
    """The device path of the first serial port with this USB VID:PID (and USB serial number, if given).

    The serial number tells several identical ESP32-S3 boards apart (the lab
    profile names its board by it); with none given the first match wins.
    """
    matches = [p for p in serial.tools.list_ports.comports() if p.vid == vid and p.pid == pid]
    if serial_number is None and matches:
        return matches[0].device
    for port in matches:
        if port.serial_number == serial_number:
            return port.device
    usb_id = f"{vid:04X}:{pid:04X}"
    if not matches:
        raise RigError(f"X4M05: no serial port with USB id {usb_id} (is the ESP32-S3 plugged in?)")
    seen = ", ".join(f"{p.device} (serial {p.serial_number or '?'})" for p in matches)
    raise RigError(f"X4M05: no {usb_id} port with USB serial number {serial_number!r}; found {seen}")


class DriverState(str, Enum):
    CLOSED = "closed"
    IDLE = "idle"
    """Connected, not streaming."""
    STREAMING = "streaming"
    STALLED = "stalled"
    """Streaming was requested but no frame arrived for ``stall_periods`` frame periods."""
    DISCONNECTED = "disconnected"
    """The port vanished or a read failed; the driver has stopped."""


@dataclass
class X4M05Config:
    """How to reach the device and how patient to be with it."""

    port: str | None = None
    """Device path; None finds the ESP32-S3 by ``usb_vid``/``usb_pid`` (and ``usb_serial``)."""
    usb_vid: int = ESP32S3_USB_VID
    usb_pid: int = ESP32S3_USB_PID
    usb_serial: str | None = None
    """USB serial number of the board to use when several ESP32-S3s are plugged in."""
    baudrate: int = 921_600
    """Ignored by USB CDC (and the pty); used if the ESP32 is behind a UART bridge."""
    command_timeout_s: float = 1.0
    stall_periods: float = 5.0
    """Frames missing for this many periods count as a stall."""
    frame_queue_size: int = 4096
    """Frames buffered for :meth:`X4M05.read_frame` (~4 min at 17 fps); the oldest go first."""
    read_poll_s: float = 0.02


@dataclass(frozen=True)
class X4Frame:
    """One baseband frame as delivered to the pipeline."""

    frame_counter: int
    device_time_s: float
    """ESP32 µs clock at the X4 data-ready interrupt, in seconds."""
    host_rx_ns: int
    """``time.monotonic_ns()`` when the frame's last byte was parsed."""
    range_m: np.ndarray
    baseband: np.ndarray
    """complex64, one value per range bin."""
    carrier_hz: float
    bin_length_m: float


@dataclass
class DriverStats:
    """Counters for everything the link did, good and bad."""

    parser: framing.ParserStats = field(default_factory=framing.ParserStats)
    frames_delivered: int = 0
    frames_missing: int = 0
    """Frames the device counted but the host never got (gaps in the frame counter)."""
    frames_dropped_queue_full: int = 0
    malformed_messages: int = 0
    """CRC-valid frames whose payload broke its layout (wrong length, unknown code)."""
    unsolicited_replies: int = 0
    stalls: int = 0

    def as_dict(self) -> dict[str, int]:
        out = {k: v for k, v in vars(self).items() if k != "parser"}
        out.update(self.parser.as_dict())
        return out


@dataclass(frozen=True)
class DriverEvent:
    kind: str
    """'stalled', 'resumed' or 'disconnected'."""
    host_ns: int
    detail: str = ""


class X4M05:
    """The radar: open, configure, stream, sync clocks, close."""

    def __init__(
        self,
        config: X4M05Config | None = None,
        *,
        on_frame: Callable[[X4Frame], None] | None = None,
        on_event: Callable[[DriverEvent], None] | None = None,
    ) -> None:
        self.config = config or X4M05Config()
        self.on_frame = on_frame
        self.on_event = on_event
        self.stats = DriverStats()
        self.events: list[DriverEvent] = []
        self.state = DriverState.CLOSED
        self.frame_rate_hz: float | None = None
        """The actual rate reported by the last set_fps ack."""
        self.port: str | None = None
        self._serial: serial.Serial | None = None
        self._parser = framing.FrameParser()
        self.stats.parser = self._parser.stats
        self._frames: queue.Queue[X4Frame] = queue.Queue(self.config.frame_queue_size)
        self._replies: queue.Queue[msg.DeviceMessage] = queue.Queue()
        self._command_lock = threading.Lock()
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._last_frame_ns = 0
        self._last_counter: int | None = None
        self._time_sequence = 0

    # --- lifecycle --------------------------------------------------------------------

    def open(self) -> X4M05:
        """Open the port and start the reader thread."""
        self.port = self.config.port or find_port(self.config.usb_vid, self.config.usb_pid, self.config.usb_serial)
        try:
            self._serial = serial.Serial(
                self.port, self.config.baudrate, timeout=self.config.read_poll_s, write_timeout=1.0
            )
        except (serial.SerialException, OSError) as exc:
            raise RigError(f"X4M05: cannot open {self.port}: {exc}") from None
        self._serial.reset_input_buffer()
        self.state = DriverState.IDLE
        self._stop.clear()
        self._reader = threading.Thread(target=self._read_loop, name=f"x4m05-reader {self.port}", daemon=True)
        self._reader.start()
        return self

    def close(self) -> None:
        """Stop streaming if possible, stop the reader and release the port."""
        if self.state in (DriverState.STREAMING, DriverState.STALLED):
            try:
                self.stop_streaming()
            except RigError as exc:
                log.warning("%s", exc)
        self._stop.set()
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=2.0)
        if self._serial is not None:
            self._serial.close()
        if self.state != DriverState.DISCONNECTED:
            self.state = DriverState.CLOSED

    def __enter__(self) -> X4M05:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- commands ---------------------------------------------------------------------

    def ping(self) -> bool:
        """MCP ping; True when the firmware answers XTS_DEF_PONGVAL_READY."""
        reply = self._request(msg.encode_ping(), msg.Pong, "ping")
        return reply.ready

    def wait_ready(self, timeout_s: float = 5.0, interval_s: float = 0.1) -> None:
        """PROTOCOL.md §4.7's host rule: ping until PONG says READY (the boot status frame is lost on open)."""
        deadline = time.monotonic() + timeout_s
        while not self.ping():
            if time.monotonic() >= deadline:
                raise RigError(f"X4M05 {self.port}: X4 still not initialised (PONG NOT_READY) after {timeout_s:g} s")
            time.sleep(interval_s)

    def firmware_version(self) -> str:
        return self._request(msg.encode_get_firmware_version(), msg.StringReply, "firmware_version").text

    def set_fps(self, fps: int) -> float:
        """Ask for an integer rate 1–34 Hz; return (and remember) the rate the X4 really runs at."""
        if int(fps) != fps or not msg.FPS_MIN <= fps <= msg.FPS_MAX:
            raise RigError(f"X4M05 set_fps: fps={fps} must be an integer {msg.FPS_MIN}–{msg.FPS_MAX}")
        ack = self._request(msg.encode_set_fps(float(fps)), msg.Ack, f"set_fps({fps})")
        if ack.parameter != msg.X4Parameter.FPS:
            raise RigError(f"X4M05 {self.port}: set_fps({fps}) acknowledged without the actual rate")
        self.frame_rate_hz = float(ack.values[0])
        return self.frame_rate_hz

    def set_frame_area(self, start_m: float, end_m: float) -> tuple[float, float, int]:
        """Set the range window; return the bin-aligned (start, end, bins) the X4 applied."""
        ack = self._request(
            msg.encode_set_frame_area(start_m, end_m), msg.Ack, f"set_frame_area({start_m}, {end_m})"
        )
        if ack.parameter != msg.X4Parameter.FRAME_AREA or ack.bins is None:
            raise RigError(f"X4M05 {self.port}: set_frame_area acknowledged without the applied area")
        return float(ack.values[0]), float(ack.values[1]), ack.bins

    def start_streaming(self) -> None:
        """Start the X4 frame timer (configuring the default 17 fps first if no rate is known yet)."""
        if self.frame_rate_hz is None:
            self.set_fps(17)
        self._request(msg.encode_set_mode(msg.SensorMode.RUN), msg.Ack, "start_streaming")
        self._last_frame_ns = time.monotonic_ns()
        self._last_counter = None
        self.state = DriverState.STREAMING

    def stop_streaming(self) -> None:
        self._request(msg.encode_set_mode(msg.SensorMode.STOP), msg.Ack, "stop_streaming")
        if self.state != DriverState.DISCONNECTED:
            self.state = DriverState.IDLE

    def time_probe(self) -> ProbeSample:
        """One clock-sync exchange in seconds: host send t0, device receive t1 and send t2, host receive t3.

        Returned as the clock module's own sample, so the NTP arithmetic
        (``probe_offset_s``, ``probe_round_trip_s``) lives in one place.
        """
        self._time_sequence = (self._time_sequence + 1) & 0xFFFFFFFF
        sequence = self._time_sequence
        t0_ns = time.monotonic_ns()
        reply = self._request(msg.encode_time_request(sequence), msg.TimeReply, "time_probe")
        t3_ns = time.monotonic_ns()
        if reply.sequence != sequence:
            raise RigError(f"X4M05 {self.port}: time reply #{reply.sequence} answers a different request (#{sequence})")
        return ProbeSample(t0_ns / 1e9, reply.receive_us / 1e6, reply.transmit_us / 1e6, t3_ns / 1e9)

    def _request(self, payload: bytes, expected: type, what: str):  # -> expected
        """Send one command and wait for its reply; errors and timeouts become RigError."""
        with self._command_lock:
            self._check_connected(what)
            self._drain_replies()
            try:
                assert self._serial is not None
                self._serial.write(framing.encode(payload))
            except (serial.SerialException, OSError) as exc:
                raise RigError(f"X4M05 {self.port}: {what}: write failed: {exc}") from None
            deadline = time.monotonic() + self.config.command_timeout_s
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self._check_connected(what)
                    raise RigError(
                        f"X4M05 {self.port}: no reply to {what} within {self.config.command_timeout_s:g} s"
                    )
                try:
                    reply = self._replies.get(timeout=min(remaining, 0.05))
                except queue.Empty:
                    self._check_connected(what)
                    continue
                if isinstance(reply, msg.ErrorReply):
                    raise RigError(f"X4M05 {self.port}: {what} rejected by device: {reply.name}")
                if isinstance(reply, expected):
                    return reply
                self.stats.unsolicited_replies += 1

    def _check_connected(self, what: str) -> None:
        if self.state == DriverState.DISCONNECTED:
            raise RigError(f"X4M05 {self.port}: {what}: device disconnected")
        if self.state == DriverState.CLOSED:
            raise RigError(f"X4M05: {what}: driver is not open")

    def _drain_replies(self) -> None:
        while True:
            try:
                self._replies.get_nowait()
                self.stats.unsolicited_replies += 1
            except queue.Empty:
                return

    # --- frames -----------------------------------------------------------------------

    def read_frame(self, timeout_s: float = 1.0) -> X4Frame:
        """The oldest undelivered frame; RigError after ``timeout_s`` or on disconnect."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self._frames.get(timeout=min(0.05, max(deadline - time.monotonic(), 0.0)))
            except queue.Empty:
                if self.state == DriverState.DISCONNECTED:
                    raise RigError(f"X4M05 {self.port}: device disconnected") from None
                if time.monotonic() >= deadline:
                    raise RigError(f"X4M05 {self.port}: no frame within {timeout_s:g} s (state {self.state.value})") from None

    def frames_available(self) -> int:
        return self._frames.qsize()

    # --- reader thread ----------------------------------------------------------------

    def _read_loop(self) -> None:
        """Read, de-frame, dispatch and watch for stalls until stopped or disconnected."""
        assert self._serial is not None
        while not self._stop.is_set():
            try:
                data = self._serial.read(max(1, self._serial.in_waiting))
            except (serial.SerialException, OSError, TypeError) as exc:
                # TypeError: pyserial's fd is gone after close() raced the read.
                if not self._stop.is_set():
                    self._on_disconnect(str(exc))
                return
            received_ns = time.monotonic_ns()
            for payload in self._parser.feed(data):
                self._dispatch(payload, received_ns)
            self._watch_for_stall()

    def _dispatch(self, payload: bytes, received_ns: int) -> None:
        try:
            message = msg.decode_device_message(payload)
        except msg.MessageError as exc:
            self.stats.malformed_messages += 1
            log.debug("X4M05 %s: dropped message: %s", self.port, exc)
            return
        if isinstance(message, msg.BasebandFrame):
            self._deliver(message, received_ns)
        elif isinstance(message, msg.SystemStatus):
            log.debug("X4M05 %s: system status 0x%02X", self.port, message.code)
        else:
            self._replies.put(message)

    def _deliver(self, frame: msg.BasebandFrame, received_ns: int) -> None:
        """Count gaps, convert, queue (dropping the oldest if full) and call back."""
        if self._last_counter is not None:
            self.stats.frames_missing += (frame.frame_counter - self._last_counter - 1) & 0xFFFFFFFF
        self._last_counter = frame.frame_counter
        self._last_frame_ns = received_ns
        if self.state == DriverState.STALLED:
            self.state = DriverState.STREAMING
            self._emit(DriverEvent("resumed", received_ns, f"frame {frame.frame_counter}"))
        delivered = X4Frame(
            frame_counter=frame.frame_counter,
            device_time_s=frame.timestamp_us / 1e6,
            host_rx_ns=received_ns,
            range_m=frame.range_m,
            baseband=frame.iq,
            carrier_hz=frame.carrier_hz,
            bin_length_m=frame.bin_length_m,
        )
        if self._frames.full():
            self._frames.get_nowait()
            self.stats.frames_dropped_queue_full += 1
        self._frames.put_nowait(delivered)
        self.stats.frames_delivered += 1
        if self.on_frame is not None:
            self._call_back(self.on_frame, delivered)

    def _watch_for_stall(self) -> None:
        if self.state != DriverState.STREAMING or not self.frame_rate_hz:
            return
        silent_s = (time.monotonic_ns() - self._last_frame_ns) / 1e9
        if silent_s > self.config.stall_periods / self.frame_rate_hz:
            self.state = DriverState.STALLED
            self.stats.stalls += 1
            self._emit(DriverEvent("stalled", time.monotonic_ns(), f"no frame for {silent_s:.2f} s"))

    def _on_disconnect(self, reason: str) -> None:
        self.state = DriverState.DISCONNECTED
        log.warning("X4M05 %s: disconnected: %s", self.port, reason)
        self._emit(DriverEvent("disconnected", time.monotonic_ns(), reason))

    def _emit(self, event: DriverEvent) -> None:
        self.events.append(event)
        if self.on_event is not None:
            self._call_back(self.on_event, event)

    def _call_back(self, callback: Callable, argument: object) -> None:
        """A failing user callback is logged, never allowed to kill the reader thread."""
        try:
            callback(argument)
        except Exception:  # noqa: BLE001 - the reader must survive user code
            log.exception("X4M05 %s: callback %r failed", self.port, callback)

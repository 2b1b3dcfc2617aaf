"""Fake ESP32-S3 + X4M05 firmware on a pseudo-terminal, speaking PROTOCOL.md.

The host driver opens the pty's slave path with pyserial exactly as it opens
``/dev/ttyACM0``, so everything between the bytes and the frames dataclass (the
framing, the parser's resynchronisation, timeouts, stalls, a vanishing port) is
exercised for real. Baseband frames are synthesised from the scene simulator:
each person's chest is a point reflector at |chest_point(t) − radar_position|,
its motion turning the carrier phase by 4π·ΔR/λ, smeared over a few bins by the
X4's ~1.5 GHz pulse, on top of static clutter and thermal noise. Frames are
timed by the emulated X4 frame timer on the device's own (drifting) clock.

``synthesize_frame`` is a pure function so the benchmark can generate minutes
of data without the pty.
"""

from __future__ import annotations

import logging
import os
import select
import struct
import threading
import time
import tty
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.x4m05 import framing
from drivers.x4m05 import messages as msg

log = logging.getLogger(__name__)

FIRMWARE_VERSION = "x4m05-esp32s3 1.0.0 (rig emulator)"
PULSE_SIGMA_M = 0.05
"""Range spread (Gaussian σ) of the X4 pulse envelope: ~1.5 GHz bandwidth ≈ 0.1 m resolution."""
TX_BUFFER_LIMIT = 64 * 1024
"""Bytes the emulated USB CDC TX buffer holds before frames are dropped (host not reading)."""
SLOW_REPLY_S = 0.15
"""Reply delay of the ``slow_area`` defect: past the 100 ms deadline, well inside the host's 1 s timeout."""

DEFECTS: dict[str, str] = {
    "frame_crc": "every 7th baseband frame goes out with a wrong CRC byte",
    "fps_off": "frames come 3 % faster than the rate the fps ACK reports",
    "unknown_silent": "no reply at all to an unknown message code",
    "clock_backwards": "every 4th time reply is stamped 1 s behind the clock (t1, t2 jump back)",
    "slow_area": f"the frame-area ACK leaves {SLOW_REPLY_S * 1e3:.0f} ms after the command (deadline 100 ms)",
    "area_error_code": "a bad frame area is answered COMMAND_FAILED instead of INVALID_PARAMETER",
    "counter_skip": "the frame counter skips a value every 10 frames",
    "rx_limit_256": "commands longer than 256 bytes are dropped unanswered (§2 allows 4096)",
    "fps_round_half_even": "F/fps ties round to even (32 fps → 32 ticks → 32.5 Hz) instead of up",
    "bin_rounded": "the frame area is snapped to 0.0514 m bins instead of c/(2·2.916 GHz)",
    "max_area_refused": "the widest area, 188 bins, is refused (only 187 accepted)",
    "frame_after_stop": "one more baseband frame follows the ACK of STOP",
}
"""Firmware bugs the emulator can be built with (``defects=``), each breaking one clause of PROTOCOL.md,
so that ``rig check x4m05`` can be shown to catch it."""


@dataclass(frozen=True)
class StaticReflector:
    """A fixed return (wall, furniture, antenna leakage) at a range with a complex amplitude."""

    range_m: float
    amplitude: complex


DEFAULT_CLUTTER: tuple[StaticReflector, ...] = (
    StaticReflector(0.45, 0.02 + 0.01j),  # direct TX→RX leakage at the start of the frame area
    StaticReflector(3.6, 0.004 - 0.002j),  # back wall
    StaticReflector(1.9, -0.002 + 0.003j),  # a desk
)


@dataclass(frozen=True)
class RadarTarget:
    """A moving point reflector seen by the radar at one instant."""

    range_m: float
    amplitude: float


@dataclass
class RadarSynthesisConfig:
    """How the emulated X4 turns a scene into baseband: carrier, clutter, noise, target strength."""

    carrier_hz: float = msg.CARRIER_HZ
    clutter: Sequence[StaticReflector] = DEFAULT_CLUTTER
    noise_std: float = 5e-5
    """Per-component std of complex thermal noise per bin: a chest at 1 m is ~46 dB above it,
    at 5 m ~18 dB (a modelled value, not a measured X4M05 figure)."""
    person_amplitude_1m: float = 0.01
    """Return amplitude of a chest at 1 m (falls off as 1/R², the radar equation's amplitude)."""
    seed: int = 0


def synthesize_frame(
    range_m: np.ndarray,
    targets: Sequence[RadarTarget],
    config: RadarSynthesisConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """One complex baseband frame (complex64) over the bins ``range_m``."""
    wavelength = msg.SPEED_OF_LIGHT_M_S / config.carrier_hz
    frame = np.zeros(range_m.shape, dtype=np.complex128)
    for reflector in config.clutter:
        frame += reflector.amplitude * _pulse(range_m, reflector.range_m)
    for target in targets:
        phase = -4.0 * np.pi * target.range_m / wavelength
        frame += target.amplitude * np.exp(1j * phase) * _pulse(range_m, target.range_m)
    noise = rng.standard_normal((2, range_m.size)) * config.noise_std
    frame += noise[0] + 1j * noise[1]
    return frame.astype(np.complex64)


def synthesize_frames(
    range_m: np.ndarray,
    target_ranges_m: np.ndarray,
    target_amplitudes: np.ndarray,
    config: RadarSynthesisConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """Vectorised :func:`synthesize_frame` for many frames: ranges (T, P) → (T, bins) complex64."""
    wavelength = msg.SPEED_OF_LIGHT_M_S / config.carrier_hz
    frames = np.zeros((target_ranges_m.shape[0], range_m.size), dtype=np.complex128)
    static = np.zeros(range_m.size, dtype=np.complex128)
    for reflector in config.clutter:
        static += reflector.amplitude * _pulse(range_m, reflector.range_m)
    frames += static
    for p in range(target_ranges_m.shape[1]):
        r = target_ranges_m[:, p : p + 1]
        phase = -4.0 * np.pi * r / wavelength
        frames += target_amplitudes[:, p : p + 1] * np.exp(1j * phase) * _pulse(range_m[None, :], r)
    noise = rng.standard_normal((2, *frames.shape)) * config.noise_std
    frames += noise[0] + 1j * noise[1]
    return frames.astype(np.complex64)


def _pulse(range_m: np.ndarray, target_range_m: float | np.ndarray) -> np.ndarray:
    """Gaussian envelope of the X4 pulse after downconversion, peak 1 at the target range."""
    return np.exp(-0.5 * ((range_m - target_range_m) / PULSE_SIGMA_M) ** 2)


def person_targets(people: Sequence[Any], t: float, radar_position: np.ndarray, config: RadarSynthesisConfig) -> list[RadarTarget]:
    """Each person's chest as a radar target at true time ``t`` (amplitude ∝ aspect / R²)."""
    targets = []
    for person in people:
        chest = np.asarray(person.chest_point(t), dtype=float)
        line_of_sight = chest - radar_position
        distance = float(np.linalg.norm(line_of_sight))
        facing = abs(float(np.dot(np.asarray(person.forward, dtype=float), line_of_sight / distance)))
        amplitude = config.person_amplitude_1m * max(facing, 0.2) / max(distance, 0.1) ** 2
        targets.append(RadarTarget(distance, amplitude))
    return targets


@dataclass(frozen=True)
class FrameTruth:
    """What the emulator knows about a frame it produced."""

    frame_counter: int
    true_t: float
    device_t: float
    sent: bool
    """False when a fault (stall, full TX buffer) kept it off the wire."""


@dataclass
class _Faults:
    bit_flip_frames: int = 0
    drop_byte_frames: int = 0
    drop_byte_count: int = 1
    stall_until_true_t: float = -1.0


@dataclass
class _FirmwareState:
    fps_requested: int = 17
    fps_actual: float = msg.actual_frame_rate(17)
    area: tuple[float, float, int] = field(default_factory=lambda: msg.quantise_frame_area(0.4, 5.0))
    running: bool = False
    frame_counter: int = 0
    run_start_device_t: float = 0.0
    frames_since_start: int = 0


class X4M05Emulator:
    """The ESP32-S3 firmware of PROTOCOL.md on a pty, driven by a scene.

    ``scene`` needs ``.people`` (each with ``chest_point(t)`` and ``forward``)
    and, unless ``radar_position`` is given, ``.radar_position`` (world, m). With
    no scene the room is empty (clutter and noise only). ``clock`` is a
    ``drivers.sim.clock.DeviceClock``, ``delay`` a ``TransportDelay`` applied
    to every baseband frame. True time is seconds since :meth:`start` unless
    ``true_time`` (a callable returning it) is given.
    """

    def __init__(
        self,
        scene: Any = None,
        *,
        radar_position: np.ndarray | None = None,
        clock: Any = None,
        delay: Any = None,
        synthesis: RadarSynthesisConfig | None = None,
        true_time: Callable[[], float] | None = None,
        defects: Iterable[str] = (),
        boot_s: float = 0.0,
    ) -> None:
        from drivers.sim.clock import DeviceClock, TransportDelay

        self.defects = frozenset(defects)
        unknown = sorted(self.defects - DEFECTS.keys())
        if unknown:
            raise ValueError(f"X4M05 emulator: unknown defect(s) {', '.join(unknown)}; known: {', '.join(DEFECTS)}")
        self.boot_s = float(boot_s)
        """Seconds from :meth:`start` until the X4 is initialised: PONG says NOT_READY and X4
        commands get BUSY until then (PROTOCOL.md §4.7)."""

        self.scene = scene
        if radar_position is None:
            radar_position = scene.radar_position if scene is not None else np.zeros(3)
        self.radar_position = np.asarray(radar_position, dtype=float)
        self.clock = clock if clock is not None else DeviceClock(offset_s=12.5, drift_ppm=20.0)
        self.delay = delay if delay is not None else TransportDelay(mean_s=0.002, jitter_s=0.001)
        self.synthesis = synthesis or RadarSynthesisConfig()
        self._rng = np.random.default_rng(self.synthesis.seed)
        self._true_time = true_time
        self._t_origin = time.monotonic()
        self.truth: list[FrameTruth] = []
        self.on_truth: Callable[[FrameTruth], None] | None = None
        self.state = _FirmwareState()
        self._faults = _Faults()
        self._parser = framing.FrameParser(max_payload=256 if "rx_limit_256" in self.defects else framing.DEFAULT_MAX_PAYLOAD)
        self._lock = threading.Lock()
        self._tx_pending = bytearray()
        self._raw_queue: list[bytes] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        tty.setraw(self._master_fd)
        os.set_blocking(self._master_fd, False)
        self.port = os.ttyname(self._slave_fd)
        """The path the host opens, like /dev/ttyACM0."""
        self.frames_dropped_tx_full = 0
        self._ready = False
        self._time_replies = 0

    # --- lifecycle --------------------------------------------------------------------

    def start(self) -> X4M05Emulator:
        """Boot the firmware thread; it announces XTS_SPRS_READY like the XEP does once the X4 is up."""
        self._t_origin = time.monotonic()
        self._check_ready()
        self._thread = threading.Thread(target=self._run, name="x4m05-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the firmware thread and release the pty (the host then sees a disconnect)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._close_fds()

    def __enter__(self) -> X4M05Emulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def true_time(self) -> float:
        """True scene time now (seconds)."""
        if self._true_time is not None:
            return float(self._true_time())
        return time.monotonic() - self._t_origin

    def device_us(self, true_t: float) -> int:
        """The ESP32's esp_timer µs value at true time ``true_t``."""
        return int(round(float(self.clock.device_time(true_t)) * 1e6))

    # --- fault injection --------------------------------------------------------------

    def flip_bits(self, frames: int = 1) -> None:
        """Flip one data bit in each of the next ``frames`` baseband frames on the wire (→ CRC error)."""
        with self._lock:
            self._faults.bit_flip_frames += frames

    def drop_bytes(self, frames: int = 1, count: int = 1) -> None:
        """Lose ``count`` non-zero data bytes from each of the next ``frames`` frames (→ CRC error)."""
        with self._lock:
            self._faults.drop_byte_frames += frames
            self._faults.drop_byte_count = count

    def send_garbage(self, data: bytes) -> None:
        """Write raw bytes between frames (boot-loader chatter, a noisy line)."""
        with self._lock:
            self._raw_queue.append(bytes(data))

    def send_truncated_frame(self) -> None:
        """Write the first half of a valid frame with no end byte (a reset mid-transmission)."""
        wire = framing.encode(msg.encode_pong())
        self.send_garbage(wire[: len(wire) // 2])

    def send_oversized_frame(self, payload_bytes: int = 8192) -> None:
        """Write a frame longer than any message (a runaway transmitter)."""
        self.send_garbage(bytes((framing.START,)) + bytes(payload_bytes) + bytes((framing.END,)))

    def stall(self, seconds: float) -> None:
        """Hang the USB link for ``seconds``: the X4 keeps counting frames, none reach the host."""
        with self._lock:
            self._faults.stall_until_true_t = self.true_time() + seconds

    def disconnect(self) -> None:
        """Pull the cable: close the pty so the host's next read fails."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._close_fds()

    # --- firmware loop ----------------------------------------------------------------

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._service_once()
        except OSError as exc:  # pty closed under us
            log.debug("emulator stopped: %s", exc)

    def _check_ready(self) -> None:
        """Finish the (emulated) X4 initialisation once ``boot_s`` has passed: send READY once."""
        if not self._ready and self.true_time() >= self.boot_s:
            self._ready = True
            self._queue_message(msg.encode_system_status(msg.SystemCode.READY))

    def _service_once(self) -> None:
        """Wait for a command or the next frame time, then handle whichever came."""
        self._check_ready()
        timeout = self._seconds_to_next_frame()
        want_write = [self._master_fd] if self._tx_pending or self._raw_queue else []
        readable, writable, _ = select.select([self._master_fd], want_write, [], min(max(timeout, 0.0), 0.05))
        if readable:
            self._handle_input(os.read(self._master_fd, 4096))
        self._flush_raw_queue()
        if self._tx_pending:
            self._flush()
        if self.state.running and self._seconds_to_next_frame() <= 0:
            self._emit_frame(self._next_frame_true_t())

    def _handle_input(self, data: bytes) -> None:
        if not data:
            raise OSError("pty closed")
        for payload in self._parser.feed(data):
            self._handle_command(payload)

    def _handle_command(self, payload: bytes) -> None:
        """Dispatch one host command; every command gets exactly one reply (PROTOCOL.md §4.8 order)."""
        receive_t = self.true_time()
        code = payload[0]
        was_running = self.state.running
        if code == msg.Command.PING:
            reply = self._on_ping(payload)
        elif code == msg.Command.DIR_COMMAND:
            reply = self._on_dir_command(payload)
        elif code == msg.Command.TIME_REQUEST:
            reply = self._on_time_request(payload, receive_t)
        elif code in (msg.Command.X4DRIVER, msg.Command.MOD_SETMODE) and not self._ready:
            reply = msg.encode_error(msg.ErrorCode.BUSY)  # the X4 is still being initialised (§4.8 step 2)
        elif code == msg.Command.X4DRIVER:
            reply = self._on_x4driver(payload)
        elif code == msg.Command.MOD_SETMODE:
            reply = self._on_set_mode(payload)
        elif "unknown_silent" in self.defects:
            return
        else:
            reply = msg.encode_error(msg.ErrorCode.NOT_RECOGNIZED)
        self._queue_message(reply)
        if was_running and not self.state.running and "frame_after_stop" in self.defects:
            self._emit_frame(self.true_time())  # one frame too many after the STOP's ACK

    def _on_ping(self, payload: bytes) -> bytes:
        if len(payload) != 5:
            return msg.encode_error(msg.ErrorCode.INVALID_LENGTH)
        (value,) = struct.unpack_from("<I", payload, 1)
        if value != msg.PING_VALUE:
            return msg.encode_error(msg.ErrorCode.INVALID_PARAMETER)
        return msg.encode_pong(msg.PONG_READY if self._ready else msg.PONG_NOT_READY)

    def _on_dir_command(self, payload: bytes) -> bytes:
        if len(payload) < 3:
            return msg.encode_error(msg.ErrorCode.INVALID_LENGTH)
        if payload[1] != msg.DIR_GET_SYSTEM_INFO or payload[2] != msg.INFO_FIRMWARE_VERSION:
            return msg.encode_error(msg.ErrorCode.NOT_RECOGNIZED)
        if len(payload) != 3:
            return msg.encode_error(msg.ErrorCode.INVALID_LENGTH)
        return msg.encode_string_reply(msg.INFO_FIRMWARE_VERSION, FIRMWARE_VERSION)

    def _on_x4driver(self, payload: bytes) -> bytes:
        """NOT_RECOGNIZED, then INVALID_LENGTH, then NOT_STOPPED, then INVALID_PARAMETER (§4.8)."""
        if len(payload) < 6:
            return msg.encode_error(msg.ErrorCode.INVALID_LENGTH)
        action, (parameter,) = payload[1], struct.unpack_from("<I", payload, 2)
        if action != msg.X4DriverAction.SET or parameter not in (msg.X4Parameter.FPS, msg.X4Parameter.FRAME_AREA):
            return msg.encode_error(msg.ErrorCode.NOT_RECOGNIZED)
        if len(payload) != (10 if parameter == msg.X4Parameter.FPS else 14):
            return msg.encode_error(msg.ErrorCode.INVALID_LENGTH)
        if self.state.running:
            return msg.encode_error(msg.ErrorCode.NOT_STOPPED)
        if parameter == msg.X4Parameter.FPS:
            return self._set_fps(payload)
        return self._set_frame_area(payload)

    def _set_fps(self, payload: bytes) -> bytes:
        (fps,) = struct.unpack_from("<f", payload, 6)
        if not np.isfinite(fps) or fps != int(fps) or not msg.FPS_MIN <= fps <= msg.FPS_MAX:
            return msg.encode_error(msg.ErrorCode.INVALID_PARAMETER)
        self.state.fps_requested = int(fps)
        if "fps_round_half_even" in self.defects:
            self.state.fps_actual = msg.FRAME_TIMER_HZ / round(msg.FRAME_TIMER_HZ / int(fps))
        else:
            self.state.fps_actual = msg.actual_frame_rate(int(fps))
        return msg.encode_ack(msg.X4Parameter.FPS, (self.state.fps_actual,))

    def _set_frame_area(self, payload: bytes) -> bytes:
        start, end = struct.unpack_from("<ff", payload, 6)
        bad = msg.ErrorCode.COMMAND_FAILED if "area_error_code" in self.defects else msg.ErrorCode.INVALID_PARAMETER
        if not (np.isfinite(start) and np.isfinite(end)) or start < 0 or end <= start:
            return msg.encode_error(bad)
        area = msg.quantise_frame_area(start, end, 0.0514 if "bin_rounded" in self.defects else msg.BIN_LENGTH_M)
        if area[2] > (msg.MAX_BINS - 1 if "max_area_refused" in self.defects else msg.MAX_BINS):
            return msg.encode_error(bad)
        self.state.area = area
        if "slow_area" in self.defects:
            time.sleep(SLOW_REPLY_S)
        return msg.encode_ack(msg.X4Parameter.FRAME_AREA, area[:2], area[2])

    def _on_set_mode(self, payload: bytes) -> bytes:
        if len(payload) != 2:
            return msg.encode_error(msg.ErrorCode.INVALID_LENGTH)
        mode = payload[1]
        if mode == msg.SensorMode.RUN:
            if not self.state.running:
                self.state.running = True
                self.state.run_start_device_t = float(self.clock.device_time(self.true_time()))
                self.state.frames_since_start = 0
        elif mode in (msg.SensorMode.STOP, msg.SensorMode.IDLE):
            self.state.running = False
        else:
            return msg.encode_error(msg.ErrorCode.INVALID_PARAMETER)
        return msg.encode_ack()

    def _on_time_request(self, payload: bytes, receive_t: float) -> bytes:
        if len(payload) != 5:
            return msg.encode_error(msg.ErrorCode.INVALID_LENGTH)
        (sequence,) = struct.unpack_from("<I", payload, 1)
        self._time_replies += 1
        back_us = 1_000_000 if "clock_backwards" in self.defects and self._time_replies % 4 == 0 else 0
        # t2 is stamped as late as possible: right before the reply is handed to USB.
        return msg.encode_time_reply(
            sequence, self.device_us(receive_t) - back_us, self.device_us(self.true_time()) - back_us
        )

    # --- frames -----------------------------------------------------------------------

    def _next_frame_true_t(self) -> float:
        """True time of the next frame: frame periods tick on the device clock."""
        s = self.state
        rate = s.fps_actual * (1.03 if "fps_off" in self.defects else 1.0)
        device_t = s.run_start_device_t + (s.frames_since_start + 1) / rate
        return float(self.clock.true_time(device_t, after_true_s=max(self.true_time() - 1.0, 0.0)))

    def _seconds_to_next_frame(self) -> float:
        if not self.state.running:
            return 0.05
        return self._next_frame_true_t() - self.true_time()

    def _emit_frame(self, true_t: float) -> None:
        """Synthesise the frame due at ``true_t``, stamp it on the device clock and send it."""
        s = self.state
        device_t = float(self.clock.device_time(true_t))
        s.frames_since_start += 1
        skip = 1 if "counter_skip" in self.defects and s.frames_since_start % 10 == 0 else 0
        s.frame_counter = (s.frame_counter + 1 + skip) & 0xFFFFFFFF
        start_m, _, bins = s.area
        range_m = start_m + msg.BIN_LENGTH_M * np.arange(bins)
        targets = person_targets(self.scene.people, true_t, self.radar_position, self.synthesis) if self.scene else []
        frame = msg.BasebandFrame(
            frame_counter=s.frame_counter,
            bin_length_m=msg.BIN_LENGTH_M,
            sampling_hz=msg.BASEBAND_HZ,
            carrier_hz=self.synthesis.carrier_hz,
            range_offset_m=start_m,
            iq=synthesize_frame(range_m, targets, self.synthesis, self._rng),
            timestamp_us=int(round(device_t * 1e6)),
        )
        payload = msg.encode_baseband_frame(frame)
        if "frame_crc" in self.defects and s.frames_since_start % 7 == 0:
            wire = bytes((framing.START,)) + framing._escape(payload + bytes((framing.checksum(payload) ^ 0x01,)))
            wire += bytes((framing.END,))
        else:
            wire = framing.encode(payload)
        sent = self._send_frame(wire, true_t)
        record = FrameTruth(s.frame_counter, true_t, device_t, sent)
        self.truth.append(record)
        if self.on_truth is not None:
            self.on_truth(record)

    def _send_frame(self, wire: bytes, true_t: float) -> bool:
        """Apply faults and the transport delay, then queue the frame's bytes."""
        with self._lock:
            if true_t < self._faults.stall_until_true_t:
                return False
            if self._faults.bit_flip_frames > 0:
                self._faults.bit_flip_frames -= 1
                wire = _flip_one_bit(wire, self._rng)
            if self._faults.drop_byte_frames > 0:
                self._faults.drop_byte_frames -= 1
                wire = _drop_bytes(wire, self._faults.drop_byte_count, self._rng)
        if len(self._tx_pending) + len(wire) > TX_BUFFER_LIMIT:
            self.frames_dropped_tx_full += 1
            return False
        wait = true_t + self.delay.sample() - self.true_time()
        if wait > 0:
            time.sleep(wait)
        self._tx_pending += wire
        self._flush()
        return True

    # --- byte output ------------------------------------------------------------------

    def _queue_message(self, payload: bytes) -> None:
        self._tx_pending += framing.encode(payload)
        self._flush()

    def _flush_raw_queue(self) -> None:
        with self._lock:
            raw, self._raw_queue = self._raw_queue, []
        for chunk in raw:
            self._tx_pending += chunk
        if raw:
            self._flush()

    def _flush(self) -> None:
        """Write what the pty accepts now; keep the rest for the next loop."""
        if self._master_fd < 0:
            return
        try:
            written = os.write(self._master_fd, bytes(self._tx_pending))
        except BlockingIOError:
            return
        del self._tx_pending[:written]

    def _close_fds(self) -> None:
        for name in ("_master_fd", "_slave_fd"):
            fd = getattr(self, name)
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
                setattr(self, name, -1)


def _data_positions(wire: bytes) -> list[int]:
    """Indices of wire bytes inside the payload that are plain data (not flags, not escaped)."""
    positions = []
    escaped = False
    for index in range(1, len(wire) - 2):
        byte = wire[index]
        if escaped:
            escaped = False
            continue
        if byte == framing.ESC:
            escaped = True
            continue
        positions.append(index)
    return positions


def _flip_one_bit(wire: bytes, rng: np.random.Generator) -> bytes:
    """Flip a bit of one data byte such that the result is still a data byte (a pure CRC error)."""
    out = bytearray(wire)
    candidates = _data_positions(wire)
    while True:
        index = int(rng.choice(candidates))
        flipped = out[index] ^ (1 << int(rng.integers(8)))
        if flipped not in framing.FLAGS:
            out[index] = flipped
            return bytes(out)


def _drop_bytes(wire: bytes, count: int, rng: np.random.Generator) -> bytes:
    """Remove ``count`` non-zero data bytes (a zero byte would leave the XOR CRC intact)."""
    candidates = [i for i in _data_positions(wire) if wire[i] != 0]
    drop = set(int(i) for i in rng.choice(candidates, size=min(count, len(candidates)), replace=False))
    return bytes(b for i, b in enumerate(wire) if i not in drop)

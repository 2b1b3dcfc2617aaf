"""Intel RealSense L515 depth driver over pyrealsense2 2.54.2 (the last release with L515 support).

One code path for the lab camera, the simulator and ``.bag`` playback: all three
stream through ``rs.pipeline(ctx)``; they differ only in the context (``None`` =
the real USB devices) or in ``enable_device_from_file``. Frames arrive on a
reader thread that never blocks for longer than the frame timeout, so a camera
pulled from its cable is reported as lost within a second instead of hanging.
"""

from __future__ import annotations

import enum
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyrealsense2 as rs

from rig.errors import RigError

log = logging.getLogger(__name__)

DEPTH_UNIT_M = 0.00025
"""The L515's depth unit is fixed at 0.25 mm; the device reports it, we check it."""
SUPPORTED_RESOLUTIONS: tuple[tuple[int, int], ...] = ((320, 240), (640, 480), (1024, 768))
SUPPORTED_FPS = 30
VISUAL_PRESETS: dict[str, rs.l500_visual_preset] = {
    "default": rs.l500_visual_preset.default,
    "no_ambient_light": rs.l500_visual_preset.no_ambient_light,
    "low_ambient_light": rs.l500_visual_preset.low_ambient_light,
    "max_range": rs.l500_visual_preset.max_range,
    "short_range": rs.l500_visual_preset.short_range,
}
ALL_METADATA: tuple[rs.frame_metadata_value, ...] = tuple(
    v for k, v in vars(rs.frame_metadata_value).items() if isinstance(v, rs.frame_metadata_value)
)


class StreamState(enum.Enum):
    """Where a stream is in its life; LOST and ENDED are terminal, like STOPPED."""

    IDLE = "idle"
    STREAMING = "streaming"
    LOST = "lost"  # no frame within the frame timeout, or the device was removed
    ENDED = "ended"  # a .bag file played to its end
    STOPPED = "stopped"


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics as librealsense reports them (pixels; coeffs per ``model``)."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: str
    coeffs: tuple[float, ...]

    @classmethod
    def from_rs(cls, intr: rs.intrinsics) -> "Intrinsics":
        return cls(intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy,
                   str(intr.model).split(".")[-1], tuple(float(c) for c in intr.coeffs))

    def to_rs(self) -> rs.intrinsics:
        out = rs.intrinsics()
        out.width, out.height, out.fx, out.fy, out.ppx, out.ppy = (
            self.width, self.height, self.fx, self.fy, self.ppx, self.ppy)
        out.model = getattr(rs.distortion, self.model)
        out.coeffs = list(self.coeffs)
        return out

    @property
    def matrix(self) -> np.ndarray:
        """3×3 K, the form the pipeline and the recording use."""
        return np.array([[self.fx, 0.0, self.ppx], [0.0, self.fy, self.ppy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class DeviceInfo:
    name: str
    serial: str
    firmware: str
    product_line: str


@dataclass
class L515DepthFrame:
    """One depth frame as the device delivered it, with the times needed to sync it later."""

    depth: np.ndarray
    """uint16 (H, W) raw z16; metres = depth × depth_unit_m, 0 = no return."""
    depth_unit_m: float
    intrinsics: Intrinsics
    device_timestamp_s: float
    """The frame's timestamp in ``timestamp_domain`` (the device clock for hardware_clock)."""
    host_receive_ns: int
    """``time.monotonic_ns()`` when the driver got the frame from librealsense."""
    frame_number: int
    timestamp_domain: str
    metadata: dict[str, int]
    """Every ``rs.frame_metadata_value`` the frame supports, by name."""
    dropped_before: int = 0
    """Frames missing between the previous frame and this one (frame-number gap)."""
    color: np.ndarray | None = None
    """uint8 (H, W, 3) RGB aligned to depth, only when colour was asked for."""
    color_frame_number: int | None = None
    """The colour frame librealsense's syncer paired with this depth frame."""

    @property
    def depth_m(self) -> np.ndarray:
        return self.depth.astype(np.float32) * np.float32(self.depth_unit_m)

    @property
    def readout_timestamp_s(self) -> float:
        """Device time at which readout and transmission of the frame began (librealsense's
        ``frame_timestamp``): the stamp closest to the frame's arrival, so the one a host clock
        fit uses. ``device_timestamp_s`` when the frame does not carry both stamps."""
        return self.device_timestamp_s + self._readout_lag_s()[1]

    @property
    def capture_timestamp_s(self) -> float:
        """Device time of the capture, the middle of the exposure (``sensor_timestamp``), whichever
        of the two stamps librealsense made ``get_timestamp()``; ``device_timestamp_s`` without them."""
        return self.device_timestamp_s - self._readout_lag_s()[0]

    def _readout_lag_s(self) -> tuple[float, float]:
        """(readout − capture already in ``device_timestamp_s``, still to add for readout), seconds.

        The metadata are µs on the device clock, possibly 32-bit: only their difference is used,
        modulo 2^32, and only when it is a plausible latency (0–1 s).
        """
        sensor, readout = self.metadata.get("sensor_timestamp"), self.metadata.get("frame_timestamp")
        if sensor is None or readout is None:
            return 0.0, 0.0
        lag_us = (readout - sensor) % (1 << 32)
        if lag_us >= 1_000_000:
            return 0.0, 0.0
        own_us = int(round(self.device_timestamp_s * 1e6))
        if abs((own_us - readout + (1 << 31)) % (1 << 32) - (1 << 31)) < abs(
                (own_us - sensor + (1 << 31)) % (1 << 32) - (1 << 31)):
            return lag_us * 1e-6, 0.0  # get_timestamp() is the readout stamp
        return 0.0, lag_us * 1e-6


@dataclass
class L515Config:
    """What to stream and how; the options are applied only when set."""

    serial: str | None = None
    """None: the single attached L515 (an error if there are several)."""
    width: int = 320
    height: int = 240
    fps: int = SUPPORTED_FPS
    visual_preset: str | None = None
    laser_power: float | None = None
    receiver_gain: float | None = None
    color: bool = False
    color_width: int = 1280
    color_height: int = 720
    frame_timeout_s: float = 0.5
    """No frame for this long = the device is lost (well inside the 1 s budget)."""
    first_frame_timeout_s: float = 5.0
    """A camera takes a while to deliver its first frame after start; silence before that is not a loss."""
    queue_size: int = 64
    record_to: Path | None = None
    """Also record the stream to a RealSense .bag (as realsense-viewer does)."""


@dataclass
class StreamStats:
    frames: int = 0
    dropped: int = 0
    """Frames missing according to frame-number gaps."""
    gaps: int = 0
    """Number of gaps (one gap may lose several frames)."""
    queue_overflows: int = 0
    """Frames discarded because the consumer did not keep up."""
    color_unpaired: int = 0
    """Depth frames delivered without colour because no colour frame of the same capture came."""


# -- discovery and options ---------------------------------------------------------------------
def _info(dev: rs.device, key: rs.camera_info) -> str:
    return dev.get_info(key) if dev.supports(key) else ""


def device_info(dev: rs.device) -> DeviceInfo:
    return DeviceInfo(_info(dev, rs.camera_info.name), _info(dev, rs.camera_info.serial_number),
                      _info(dev, rs.camera_info.firmware_version), _info(dev, rs.camera_info.product_line))


def find_device(context: rs.context, serial: str | None) -> rs.device:
    """The attached device with ``serial``; the error lists what *was* found."""
    devices = list(context.query_devices())
    infos = [device_info(d) for d in devices]
    found = ", ".join(f"{i.name or '?'} #{i.serial or '?'}" for i in infos) or "none"
    if serial is None:
        if len(devices) != 1:
            raise RigError(f"L515: give a serial number; found {len(devices)} RealSense devices ({found})")
        return devices[0]
    for dev, info in zip(devices, infos):
        if info.serial == serial:
            return dev
    raise RigError(f"L515: no RealSense device with serial {serial!r}; found: {found}")


def set_validated_option(sensor: rs.sensor, option: rs.option, value: float, label: str) -> None:
    """Set an option after checking the device has it and ``value`` is in its range."""
    if not sensor.supports(option):
        raise RigError(f"L515: option {label} is not supported by {sensor.get_info(rs.camera_info.name)}")
    if sensor.is_option_read_only(option):
        raise RigError(f"L515: option {label} is read-only on this device")
    rng = sensor.get_option_range(option)
    if not (rng.min <= value <= rng.max):
        raise RigError(f"L515: option {label}={value:g} is outside the device's range {rng.min:g}..{rng.max:g}")
    sensor.set_option(option, float(value))


def read_depth_unit(sensor: rs.depth_sensor) -> float:
    """The depth unit in metres: the DEPTH_UNITS option where present, else the depth scale."""
    unit = (sensor.get_option(rs.option.depth_units) if sensor.supports(rs.option.depth_units)
            else sensor.get_depth_scale())
    if not unit > 0:
        raise RigError(f"L515: device reports depth unit {unit!r} m")
    if abs(unit - DEPTH_UNIT_M) > 1e-7:
        log.warning("depth unit %.6g m differs from the L515's fixed 0.25 mm", unit)
    return float(unit)


def frame_metadata(frame: rs.frame) -> dict[str, int]:
    return {str(m).split(".")[-1]: int(frame.get_frame_metadata(m))
            for m in ALL_METADATA if frame.supports_frame_metadata(m)}


# -- the driver --------------------------------------------------------------------------------
class L515:
    """A RealSense L515 (or its simulator, or a .bag) as a stream of :class:`L515DepthFrame`.

    ``context=None`` means the real USB devices; the simulator registers a
    software device into a context and passes that. ``bag`` plays a file
    instead (as fast as the consumer reads it).
    """

    def __init__(self, config: L515Config | None = None, context: rs.context | None = None,
                 bag: str | Path | None = None,
                 on_loss: Callable[[str], None] | None = None) -> None:
        self.config = config or L515Config()
        self.context = context if context is not None else rs.context()
        self.bag = Path(bag) if bag is not None else None
        self.on_loss = on_loss
        self.state = StreamState.IDLE
        self.stats = StreamStats()
        self.lost = threading.Event()
        self.loss_reason = ""
        self.info: DeviceInfo | None = None
        self.depth_unit_m = DEPTH_UNIT_M
        self.intrinsics: Intrinsics | None = None
        self._pipeline: rs.pipeline | None = None
        self._align: rs.align | None = None
        self._queue: queue.Queue[L515DepthFrame] = queue.Queue(self.config.queue_size)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._last_frame_number: int | None = None
        self._device: rs.device | None = None
        _validate_config(self.config)

    @classmethod
    def from_bag(cls, path: str | Path, config: L515Config | None = None) -> "L515":
        return cls(config or L515Config(), bag=path)

    # -- setup ---------------------------------------------------------------------------------
    def _apply_options(self, dev: rs.device) -> None:
        sensor = dev.first_depth_sensor()
        cfg = self.config
        if cfg.visual_preset is not None:
            set_validated_option(sensor, rs.option.visual_preset, float(int(VISUAL_PRESETS[cfg.visual_preset])),
                                 f"visual_preset ({cfg.visual_preset})")
        if cfg.laser_power is not None:
            set_validated_option(sensor, rs.option.laser_power, cfg.laser_power, "laser_power")
        if cfg.receiver_gain is not None:
            set_validated_option(sensor, rs.option.receiver_gain, cfg.receiver_gain, "receiver_gain")
        self.depth_unit_m = read_depth_unit(sensor)

    def _check_profile(self, dev: rs.device) -> None:
        """Fail early, naming what the device offers, instead of librealsense's 'couldn't resolve'."""
        cfg = self.config
        offered = {(p.as_video_stream_profile().width(), p.as_video_stream_profile().height(), p.fps())
                   for s in dev.query_sensors() for p in s.get_stream_profiles()
                   if p.stream_type() == rs.stream.depth and p.format() == rs.format.z16}
        if (cfg.width, cfg.height, cfg.fps) not in offered:
            listed = ", ".join(f"{w}x{h}@{f}" for w, h, f in sorted(offered)) or "none"
            raise RigError(f"L515: depth {cfg.width}x{cfg.height}@{cfg.fps} z16 not offered by the device "
                           f"(offers {listed})")
        if cfg.color and not any(p.stream_type() == rs.stream.color for s in dev.query_sensors()
                                 for p in s.get_stream_profiles()):
            serial = _info(dev, rs.camera_info.serial_number)
            raise RigError(f"L515: colour asked for but device #{serial} has no colour stream")

    def _rs_config(self, dev: rs.device | None) -> rs.config:
        cfg = self.config
        rc = rs.config()
        if self.bag is not None:
            rc.enable_device_from_file(str(self.bag), repeat_playback=False)
        elif dev is not None and dev.supports(rs.camera_info.physical_port):
            # A USB device. Software devices (the simulator) have no port, and 2.54.2's
            # device hub cannot select them by serial: there we verify the serial after start.
            rc.enable_device(cfg.serial or _info(dev, rs.camera_info.serial_number))
        rc.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        if cfg.color:
            rc.enable_stream(rs.stream.color, cfg.color_width, cfg.color_height, rs.format.rgb8, cfg.fps)
        if cfg.record_to is not None:
            rc.enable_record_to_file(str(cfg.record_to))
        return rc

    def open(self) -> DeviceInfo:
        """Find the device (by serial), check the stream it should give and apply the options."""
        if self.bag is not None:
            return self._open_bag()
        dev = find_device(self.context, self.config.serial)
        self._check_profile(dev)
        self._apply_options(dev)
        self.info = device_info(dev)
        self._device = dev
        return self.info

    def _open_bag(self) -> DeviceInfo:
        """Load the file into the context (the pipeline then plays that same playback device)."""
        assert self.bag is not None
        if not self.bag.is_file():
            raise RigError(f"{self.bag}: no such RealSense .bag file")
        try:
            self._device = self.context.load_device(str(self.bag))
            # Before the pipeline starts: in real time, a frame played while the reader thread is not yet
            # waiting (a busy machine) would be dropped from the import.
            self._device.as_playback().set_real_time(False)
        except RuntimeError as exc:
            raise RigError(f"{self.bag}: not a readable RealSense .bag ({exc})") from exc
        self.info = device_info(self._device)
        return self.info

    # -- streaming -----------------------------------------------------------------------------
    def start(self) -> None:
        """Start the pipeline and the reader thread (opening the device first if needed)."""
        if self.state is StreamState.STREAMING:
            return
        if self.info is None:
            self.open()
        self._pipeline = rs.pipeline(self.context)
        try:
            profile = self._pipeline.start(self._rs_config(self._device))
        except RuntimeError as exc:
            self._pipeline = None
            where = f"{self.bag}" if self.bag is not None else f"L515 #{self.config.serial}"
            raise RigError(f"{where}: cannot start streaming ({exc})") from exc
        self._after_start(profile)
        self._align = rs.align(rs.stream.depth) if self.config.color else None
        self._stop.clear()
        self.lost.clear()
        self._last_frame_number = None
        self.state = StreamState.STREAMING
        self._thread = threading.Thread(target=self._read_loop, name="l515-reader", daemon=True)
        self._thread.start()

    def _after_start(self, profile: rs.pipeline_profile) -> None:
        dev = profile.get_device()
        if self.bag is not None:
            dev.as_playback().set_real_time(False)  # never drop bag frames: wait for the consumer
            self.info = device_info(dev)
            self.depth_unit_m = read_depth_unit(dev.first_depth_sensor())
        elif self.config.serial and _info(dev, rs.camera_info.serial_number) != self.config.serial:
            got = _info(dev, rs.camera_info.serial_number)
            self._pipeline.stop()
            raise RigError(f"L515: pipeline resolved device #{got}, not the requested #{self.config.serial}")
        depth_profile = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        self.intrinsics = Intrinsics.from_rs(depth_profile.get_intrinsics())

    def _read_loop(self) -> None:
        """Reader thread: wait for each frame at most ``frame_timeout_s``, then decide what silence means."""
        assert self._pipeline is not None
        timeout_ms = max(int(self.config.first_frame_timeout_s * 1000), 1)
        while not self._stop.is_set():
            pipeline = self._pipeline
            if pipeline is None:  # stopped from another thread (or after a loss) between two waits
                return
            try:
                ok, frames = pipeline.try_wait_for_frames(timeout_ms)
            except RuntimeError as exc:  # librealsense raises when the device is gone mid-wait
                self._finish(StreamState.LOST, f"librealsense: {exc}")
                return
            if self._stop.is_set():
                return
            if not ok:
                if self.bag is not None and self._playback_stopped():
                    self._finish(StreamState.ENDED, "end of file")
                elif self.bag is None:
                    self._finish(StreamState.LOST, f"no frame for {timeout_ms / 1000:.2f} s (unplugged?)")
                continue
            timeout_ms = max(int(self.config.frame_timeout_s * 1000), 1)
            frame = self._convert(frames, time.monotonic_ns())
            if frame is not None:
                self._deliver(frame)

    def _playback_stopped(self) -> bool:
        assert self._pipeline is not None
        try:
            playback = self._pipeline.get_active_profile().get_device().as_playback()
            return playback.current_status() == rs.playback_status.stopped
        except RuntimeError:
            return True

    def _convert(self, frames: rs.composite_frame, host_ns: int) -> L515DepthFrame | None:
        """librealsense frameset → message (copying the pixels out of librealsense's pool)."""
        raw_frames = frames
        aligned_by_rs = self._align is not None and _has_depth_units(frames)
        if aligned_by_rs:
            frames = self._align.process(frames)
        depth = frames.get_depth_frame()
        if not depth:
            return None
        number = int(depth.get_frame_number())
        color_frame = raw_frames.get_color_frame() if self._align is not None else None
        if color_frame and not self._same_capture(depth, color_frame):
            color_frame = None
        color = self._aligned_color(frames, depth, aligned_by_rs) if color_frame else None
        assert self.intrinsics is not None
        return L515DepthFrame(
            depth=np.asanyarray(depth.get_data()).copy(),
            depth_unit_m=self.depth_unit_m,
            intrinsics=self.intrinsics,
            device_timestamp_s=depth.get_timestamp() / 1000.0,
            host_receive_ns=host_ns,
            frame_number=number,
            timestamp_domain=str(depth.get_frame_timestamp_domain()).split(".")[-1],
            metadata=frame_metadata(depth),
            dropped_before=self._count_gap(number),
            color=color,
            color_frame_number=int(color_frame.get_frame_number()) if color_frame else None,
        )

    def _same_capture(self, depth: rs.frame, color: rs.frame) -> bool:
        """The pipeline refills a frameset's missing stream with its last frame; a colour
        frame from another capture is not this depth frame's colour, so it is dropped."""
        if abs(depth.get_timestamp() - color.get_timestamp()) <= 500.0 / self.config.fps:
            return True
        self.stats.color_unpaired += 1
        return False

    def _aligned_color(self, frames: rs.composite_frame, depth: rs.depth_frame,
                       aligned_by_rs: bool) -> np.ndarray | None:
        """Colour on the depth pixel grid: rs.align's result, or the same reprojection done here
        when librealsense cannot (software-device depth frames on 2.54.2 carry no depth units)."""
        color = frames.get_color_frame()
        if not color:
            return None
        if aligned_by_rs:
            return np.asanyarray(color.get_data()).copy()
        extr = depth.profile.get_extrinsics_to(color.profile)
        depth_intr = Intrinsics.from_rs(depth.profile.as_video_stream_profile().get_intrinsics())
        color_intr = Intrinsics.from_rs(color.profile.as_video_stream_profile().get_intrinsics())
        rotation = np.asarray(extr.rotation, float).reshape(3, 3).T  # librealsense stores it column-major
        return align_color_to_depth(np.asanyarray(depth.get_data()), self.depth_unit_m, depth_intr,
                                    np.asanyarray(color.get_data()), color_intr, rotation,
                                    np.asarray(extr.translation, float))

    def _count_gap(self, number: int) -> int:
        """Frames missing before ``number``; a backwards jump is a device-side counter reset, not a drop."""
        last, self._last_frame_number = self._last_frame_number, number
        if last is None or number <= last:
            return 0
        missing = number - last - 1
        if missing:
            self.stats.dropped += missing
            self.stats.gaps += 1
        return missing

    def _deliver(self, frame: L515DepthFrame) -> None:
        self.stats.frames += 1
        while True:
            try:
                self._queue.put_nowait(frame)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.stats.queue_overflows += 1
                except queue.Empty:
                    pass

    def _finish(self, state: StreamState, reason: str) -> None:
        """End the stream from the reader thread: record why, tell the owner, release the pipeline."""
        self.state = state
        self.loss_reason = reason
        if state is StreamState.LOST:
            log.warning("L515 #%s lost: %s", self.config.serial, reason)
            self.lost.set()
            if self.on_loss is not None:
                try:
                    self.on_loss(reason)
                except Exception:  # a broken callback must not kill the reader silently
                    log.exception("on_loss callback failed")
        self._stop_pipeline()

    def _stop_pipeline(self) -> None:
        pipe, self._pipeline = self._pipeline, None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError as exc:
                log.debug("pipeline stop: %s", exc)

    # -- consuming -----------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self.state is StreamState.STREAMING

    def read(self, timeout_s: float = 1.0) -> L515DepthFrame | None:
        """The next frame, or None when none came within ``timeout_s`` or the stream has ended."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self._queue.get(timeout=min(0.05, max(deadline - time.monotonic(), 0.0)))
            except queue.Empty:
                if not self.running or time.monotonic() >= deadline:
                    return self._drain_one()

    def _drain_one(self) -> L515DepthFrame | None:
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    def frames(self, limit: int | None = None) -> Iterator[L515DepthFrame]:
        """Frames until the stream stops, is lost or ends (or ``limit`` frames)."""
        n = 0
        while limit is None or n < limit:
            frame = self.read(timeout_s=self.config.frame_timeout_s * 2)
            if frame is None:
                if not self.running:
                    return
                continue
            n += 1
            yield frame

    def stop(self) -> None:
        """Stop streaming; safe to call twice, after a loss, or from another thread."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=self.config.frame_timeout_s + 2.0)
        self._thread = None
        self._stop_pipeline()
        if self.state is StreamState.STREAMING:
            self.state = StreamState.STOPPED

    def __enter__(self) -> "L515":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _has_depth_units(frames: rs.composite_frame) -> bool:
    depth = frames.get_depth_frame()
    return bool(depth) and depth.get_units() > 0


def align_color_to_depth(depth_raw: np.ndarray, depth_unit_m: float, depth_intr: Intrinsics, color: np.ndarray,
                         color_intr: Intrinsics, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """For each depth pixel, the colour pixel that sees the same 3-D point (0 where none does).

    Nearest-pixel reprojection of each depth pixel's centre, for distortion-free
    intrinsics. rs.align samples a pixel's footprint slightly differently; on the
    simulator's frames the two give the identical colour on ~98 % of pixels and
    differ only along depth edges. ``rotation``/``translation`` map depth-camera
    points to colour-camera points.
    """
    if depth_intr.model != "none" or color_intr.model != "none":
        raise RigError("L515: in-driver colour alignment supports undistorted intrinsics only")
    h, w = depth_raw.shape
    z = (depth_raw.astype(np.float32) * np.float32(depth_unit_m)).ravel()
    v, u = (a.ravel().astype(np.float32) for a in np.mgrid[0:h, 0:w])
    points = np.stack([(u - depth_intr.ppx) / depth_intr.fx * z, (v - depth_intr.ppy) / depth_intr.fy * z, z], -1)
    pc = points @ rotation.T.astype(np.float32) + translation.astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        cu = np.round(pc[:, 0] / pc[:, 2] * color_intr.fx + color_intr.ppx)
        cv = np.round(pc[:, 1] / pc[:, 2] * color_intr.fy + color_intr.ppy)
    ok = (z > 0) & (pc[:, 2] > 0) & (cu >= 0) & (cv >= 0) & (cu < color_intr.width) & (cv < color_intr.height)
    out = np.zeros((h * w,) + color.shape[2:], color.dtype)
    out[ok] = color[cv[ok].astype(int), cu[ok].astype(int)]
    return out.reshape((h, w) + color.shape[2:])


def _validate_config(cfg: L515Config) -> None:
    if (cfg.width, cfg.height) not in SUPPORTED_RESOLUTIONS:
        listed = ", ".join(f"{w}x{h}" for w, h in SUPPORTED_RESOLUTIONS)
        raise RigError(f"L515 config: resolution {cfg.width}x{cfg.height} not supported (use {listed})")
    if cfg.fps != SUPPORTED_FPS:
        raise RigError(f"L515 config: fps {cfg.fps} not supported (the depth stream runs at {SUPPORTED_FPS})")
    if cfg.visual_preset is not None and cfg.visual_preset not in VISUAL_PRESETS:
        raise RigError(f"L515 config: visual_preset {cfg.visual_preset!r} unknown (use {', '.join(VISUAL_PRESETS)})")
    if not 0 < cfg.frame_timeout_s <= 5:
        raise RigError(f"L515 config: frame_timeout_s {cfg.frame_timeout_s} must be in (0, 5]")
    if not 0 < cfg.first_frame_timeout_s <= 30:
        raise RigError(f"L515 config: first_frame_timeout_s {cfg.first_frame_timeout_s} must be in (0, 30]")
    if cfg.queue_size < 1:
        raise RigError(f"L515 config: queue_size {cfg.queue_size} must be >= 1")


__all__ = [
    "L515", "L515Config", "L515DepthFrame", "Intrinsics", "DeviceInfo", "StreamState", "StreamStats",
    "find_device", "align_color_to_depth", "VISUAL_PRESETS", "DEPTH_UNIT_M", "SUPPORTED_RESOLUTIONS",
]

"""An L515 on librealsense's software device, fed by the scene renderer.

The simulator registers an ``rs.software_device`` that looks like an L515
(name, serial, firmware, product line, the three z16 depth modes with their
intrinsics, depth units / visual preset / laser power / receiver gain options)
into an ``rs.context``; the driver then streams from that context through the
same ``rs.pipeline`` it uses for the real camera.

A feeder thread renders the scene at the nominal 30 Hz capture times and stamps
each frame with the simulated device clock at that capture time, never at the
(later) time it was rendered, so timestamps stay honest when rendering is slow;
such frames are counted as late, and when the feeder falls further behind it
skips frame numbers, as an overloaded USB link drops frames. The time it took
to render is the simulated camera's processing latency, and the frame says so
as an L515 does: ``frame_timestamp`` (readout and transmission start, the
device clock when the image is ready) next to ``sensor_timestamp`` (the
capture); the host fits its clock on the former, whose delay to the host is the
USB transfer only. Every delivered frame is recorded with its true time,
device time and scene truth.

Rendering runs in a worker process by default (``drivers.l515.render_worker``):
in the process of the other simulators it would hold the GIL and a core. The
feeder thread reads the device pose at each capture time (the robot-base
simulator drives it live) and sends it with the capture; all stamping, fault
injection and accounting stay here. ``render_process=False`` renders in the
feeder thread from the scene object itself.

Optionally an RGB camera is added (rgb8, co-located with the depth camera); its
image encodes depth and people so that alignment can be checked per pixel.
Limits of 2.54.2's software device: it cannot be removed from its context (an
unplug stops the frames; the device stays listed), the pipeline cannot pick it
by serial (the driver verifies the serial after start instead), and its depth
frames carry no depth units (``get_units() == 0``, so rs.align cannot use them).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import pyrealsense2 as rs

from drivers.l515.driver import DEPTH_UNIT_M, SUPPORTED_FPS, SUPPORTED_RESOLUTIONS, VISUAL_PRESETS
from drivers.l515.render_worker import Capture, InProcessRenderer, RenderJob, RenderWorker, WorkerDied
from drivers.sim import sensors
from drivers.sim.clock import DeviceClock, TransportDelay
from drivers.sim.motion import DeviceMotion
from drivers.sim.sensors import SensorModel

log = logging.getLogger(__name__)

SENSOR_NAME = "L500 Depth Sensor"
COLOR_SENSOR_NAME = "RGB Camera"
COLOR_RESOLUTIONS: tuple[tuple[int, int], ...] = ((640, 480), (1280, 720))
COLOR_HFOV_DEG = 70.0
COLOR_METRES_PER_LEVEL = 0.05
"""The simulated colour image encodes the colour camera's own depth in red (5 cm per level)
and people in green, so that alignment to depth can be checked pixel by pixel."""


class Renderer(Protocol):
    """What the simulator needs from the scene (``drivers.sim.scene.Scene`` is one)."""

    motion: DeviceMotion

    def render(self, sensor: SensorModel, t: float, ideal: bool = False, pose: np.ndarray | None = None) -> Any: ...


@dataclass
class L515SimConfig:
    serial: str = "f0000001"
    firmware: str = "01.05.08.01"
    clock: DeviceClock = field(default_factory=DeviceClock)
    delay: TransportDelay = field(default_factory=lambda: TransportDelay(mean_s=0.002, jitter_s=0.001))
    ideal: bool = False
    """Render without sensor noise/dropouts (calibration targets in tests)."""
    max_lag_s: float = 0.25
    """Fall further behind the capture schedule than this and frames are skipped (dropped)."""
    laser_power_default: float = 100.0
    receiver_gain_default: float = 18.0
    record_limit: int = 100_000
    color: bool = False
    """Also offer the RGB camera (rgb8, co-located with the depth camera: zero extrinsics)."""
    render_process: bool = True
    """Render in a worker process with its own copy of the scene (built from ``scene.config``), so
    rendering holds neither this process's GIL nor its core. False renders in the feeder thread from
    the scene object itself: for tests that mutate the scene in place. Renderers that are not a
    ``Scene`` always render in the feeder thread (there is no config to rebuild them from)."""


@dataclass
class SimFrameRecord:
    """What the simulator knows about one delivered frame: enough to measure sync against truth."""

    frame_number: int
    true_time_s: float
    """Scene time of capture (s since the simulator started)."""
    device_time_s: float
    """The stamp the device put on it (its clock at the capture time)."""
    delivered_host_ns: int
    """``time.monotonic_ns()`` when it was handed to librealsense."""
    render_s: float
    late: bool
    world_from_device: np.ndarray
    truth: list[dict[str, Any]]


@dataclass(frozen=True)
class _Pending:
    """A capture submitted for rendering, with what only the parent knows about it."""

    profile: rs.video_stream_profile
    color_profile: rs.video_stream_profile | None
    number: int
    t_capture: float
    world_from_device: np.ndarray


@dataclass
class SimStats:
    delivered: int = 0
    late: int = 0
    skipped_behind: int = 0
    dropped_injected: int = 0
    stalled: int = 0


def _option_range(lo: float, hi: float, step: float, default: float) -> rs.option_range:
    r = rs.option_range()
    r.min, r.max, r.step, r.default = lo, hi, step, default
    return r


def color_model(width: int, height: int) -> SensorModel:
    """The colour camera as a pinhole with square pixels and a 70° horizontal field of view."""
    f = (width / 2) / np.tan(np.deg2rad(COLOR_HFOV_DEG / 2))
    return replace(sensors.L515, name="l515-rgb", width=width, height=height, fx=f, fy=f,
                   cx=(width - 1) / 2, cy=(height - 1) / 2)


def color_image(depth_m: np.ndarray, instances: np.ndarray) -> np.ndarray:
    """rgb8 image encoding depth (red, 5 cm levels) and people (green)."""
    rgb = np.zeros(depth_m.shape + (3,), np.uint8)
    rgb[..., 0] = np.clip(np.round(depth_m / COLOR_METRES_PER_LEVEL), 0, 255).astype(np.uint8)
    rgb[..., 1] = np.where(instances > 0, 255, 0).astype(np.uint8)
    return rgb


def make_video_stream(model: SensorModel, uid: int, stream: rs.stream = rs.stream.depth,
                  fmt: rs.format = rs.format.z16, bpp: int = 2) -> rs.video_stream:
    intr = rs.intrinsics()
    intr.width, intr.height = model.width, model.height
    intr.fx, intr.fy, intr.ppx, intr.ppy = model.fx, model.fy, model.cx, model.cy
    intr.model = rs.distortion.none
    intr.coeffs = [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid = stream, 0, uid
    vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = model.width, model.height, SUPPORTED_FPS, bpp, fmt
    vs.intrinsics = intr
    return vs


class L515Simulator:
    """A simulated L515 inside ``context``; start() begins the 30 Hz capture schedule."""

    def __init__(self, scene: Renderer, config: L515SimConfig | None = None,
                 context: rs.context | None = None) -> None:
        self.scene = scene
        self.config = config or L515SimConfig()
        self.context = context if context is not None else rs.context()
        self.stats = SimStats()
        self.records: deque[SimFrameRecord] = deque(maxlen=self.config.record_limit)
        self._models: dict[int, SensorModel] = {}
        self._color_sensor: rs.software_sensor | None = None
        self._device, self._sensor = self._build_device()
        self._device.add_to(self.context)
        self._thread: threading.Thread | None = None
        self._renderer: InProcessRenderer | RenderWorker | None = None
        self._quit = threading.Event()
        self._lock = threading.Lock()
        self._unplugged = False
        self._drop_next = 0
        self._stall_until_true_s = -1.0
        self._host_t0_ns = 0
        self.on_record: Callable[[SimFrameRecord], None] | None = None
        """Called (feeder thread; keep it short) with each delivered frame's record: the truth channel."""

    # -- the software device --------------------------------------------------------------------
    def _build_device(self) -> tuple[rs.software_device, rs.software_sensor]:
        dev = rs.software_device()
        dev.update_info(rs.camera_info.name, "Intel RealSense L515")
        dev.register_info(rs.camera_info.serial_number, self.config.serial)
        dev.register_info(rs.camera_info.firmware_version, self.config.firmware)
        dev.register_info(rs.camera_info.product_line, "L500")
        dev.register_info(rs.camera_info.product_id, "0B64")
        sensor = dev.add_sensor(SENSOR_NAME)
        depth_profiles = []
        for uid, (w, h) in enumerate(SUPPORTED_RESOLUTIONS, start=1):
            model = sensors.L515.at_resolution(w, h)
            profile = sensor.add_video_stream(make_video_stream(model, uid), is_default=(w, h) == (320, 240))
            self._models[profile.unique_id()] = model
            depth_profiles.append(profile)
        if self.config.color:
            self._color_sensor = self._add_color_sensor(dev, depth_profiles)
        sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNIT_M)
        presets = [int(p) for p in VISUAL_PRESETS.values()]
        sensor.add_option(rs.option.visual_preset,
                          _option_range(0, int(rs.l500_visual_preset.automatic), 1, min(presets)), True)
        sensor.add_option(rs.option.laser_power, _option_range(0, 100, 1, self.config.laser_power_default), True)
        sensor.add_option(rs.option.receiver_gain, _option_range(8, 18, 1, self.config.receiver_gain_default), True)
        sensor.set_option(rs.option.laser_power, self.config.laser_power_default)
        sensor.set_option(rs.option.receiver_gain, self.config.receiver_gain_default)
        return dev, sensor

    def _add_color_sensor(self, dev: rs.software_device, depth_profiles: list[rs.stream_profile]) -> rs.software_sensor:
        """The RGB camera; zero extrinsics to depth because the scene renders from one device pose."""
        sensor = dev.add_sensor(COLOR_SENSOR_NAME)
        identity = rs.extrinsics()
        identity.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        identity.translation = [0.0, 0.0, 0.0]
        for uid, (w, h) in enumerate(COLOR_RESOLUTIONS, start=len(SUPPORTED_RESOLUTIONS) + 1):
            model = color_model(w, h)
            profile = sensor.add_video_stream(make_video_stream(model, uid, rs.stream.color, rs.format.rgb8, 3),
                                              is_default=(w, h) == (1280, 720))
            self._models[profile.unique_id()] = model
            for depth_profile in depth_profiles:
                depth_profile.register_extrinsics_to(profile, identity)
        return sensor

    @property
    def serial(self) -> str:
        return self.config.serial

    # -- time ------------------------------------------------------------------------------------
    def true_time(self, host_ns: int | None = None) -> float:
        """Scene time (s) of a host ``time.monotonic_ns()`` reading (default: now)."""
        ns = time.monotonic_ns() if host_ns is None else host_ns
        return (ns - self._host_t0_ns) / 1e9

    def host_ns_of(self, true_s: float) -> int:
        """The host ``time.monotonic_ns()`` at scene time ``true_s`` (the inverse of :meth:`true_time`)."""
        return self._host_t0_ns + int(round(true_s * 1e9))

    def record_for(self, frame_number: int) -> SimFrameRecord | None:
        """The record of the latest delivered frame with this number."""
        for rec in reversed(self.records):
            if rec.frame_number == frame_number:
                return rec
        return None

    # -- faults ----------------------------------------------------------------------------------
    def unplug(self) -> None:
        """The cable is pulled: no frame is delivered any more (2.54.2 cannot remove a software
        device from its context, so it stays listed, as a hung USB device does)."""
        self._unplugged = True

    def drop_frames(self, n: int) -> None:
        """Lose the next ``n`` captures: their frame numbers are skipped."""
        with self._lock:
            self._drop_next += int(n)

    def stall(self, seconds: float) -> None:
        """The device stops delivering for ``seconds``; the frames captured meanwhile are lost."""
        with self._lock:
            self._stall_until_true_s = self.true_time() + float(seconds)

    # -- feeding ---------------------------------------------------------------------------------
    @property
    def render_pid(self) -> int | None:
        """The render worker's process id while it runs (None: rendering in the feeder thread)."""
        return self._renderer.pid if self._renderer is not None else None

    def _make_renderer(self) -> InProcessRenderer | RenderWorker:
        from drivers.sim.scene import Scene

        if self.config.render_process and isinstance(self.scene, Scene):
            return RenderWorker(self.scene.config)
        return InProcessRenderer(self.scene)

    def start(self) -> "L515Simulator":
        """Start the renderer, then the scene clock (t = 0 now: once the worker is ready, so that
        its start-up is not mistaken for slow frames) and the feeder thread."""
        if self._thread is None:
            if self._renderer is None:
                self._renderer = self._make_renderer()
            self._host_t0_ns = time.monotonic_ns()
            self._quit.clear()
            self._thread = threading.Thread(target=self._feed_loop, name="l515-sim", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the feeder, then the render worker (which also unlinks its shared memory)."""
        self._quit.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        self._thread = None
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None

    def __enter__(self) -> "L515Simulator":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _active_profile(self) -> rs.video_stream_profile | None:
        active = self._sensor.get_active_streams()
        return active[0].as_video_stream_profile() if active else None

    def _feed_loop(self) -> None:
        """Follow the capture schedule of whichever depth mode the host started, until closed."""
        try:
            while not self._quit.is_set():
                profile = self._active_profile()
                if profile is None or self._unplugged:
                    self._quit.wait(0.01)
                    continue
                self._stream(profile)
        except WorkerDied as exc:  # no more frames: the driver sees what it would see of a dead camera
            log.error("L515 simulator #%s: %s", self.config.serial, exc)

    def _stream(self, profile: rs.video_stream_profile) -> None:
        """One streaming session: frame numbers start at 0 when the host starts the stream.

        Each capture is submitted for rendering when its time comes (never earlier: the pose is
        read then) and delivered when rendered; with a render worker, the next capture renders
        while this thread injects the previous one.
        """
        assert self._renderer is not None
        renderer = self._renderer
        period = 1.0 / SUPPORTED_FPS
        t_start = self.true_time()
        number = 0
        pending: deque[_Pending] = deque()
        try:
            while not self._quit.is_set():
                active = self._active_profile()
                if active is None or active.unique_id() != profile.unique_id() or self._unplugged:
                    return
                t_capture = t_start + number * period
                now = self.true_time()
                if len(pending) < renderer.capacity and now >= t_capture:
                    if not self._should_skip(t_capture):
                        pending.append(self._submit(profile, number, t_capture))
                    number += 1
                    continue
                wait = 0.05 if len(pending) >= renderer.capacity else min(t_capture - now, 0.05)
                if not pending:
                    self._quit.wait(wait)
                    continue
                capture = renderer.result(wait)
                if capture is not None:
                    try:
                        number = self._deliver(pending.popleft(), capture, number, period, t_start)
                    finally:
                        capture.release()
        finally:
            while pending:  # collect what is still rendering, so the next session starts with free slots
                pending.popleft()
                capture = renderer.result(10.0)
                if capture is not None:
                    capture.release()

    def _should_skip(self, t_capture: float) -> bool:
        """Injected drops and stalls lose the capture at ``t_capture``."""
        with self._lock:
            if self._drop_next > 0:
                self._drop_next -= 1
                self.stats.dropped_injected += 1
                return True
            if t_capture < self._stall_until_true_s:
                self.stats.stalled += 1
                return True
        return False

    def _submit(self, profile: rs.video_stream_profile, number: int, t_capture: float) -> "_Pending":
        """Read the device pose at the capture time and hand the capture to the renderer."""
        assert self._renderer is not None
        color = self._active_color_profile()
        pose = np.asarray(self.scene.motion.pose(t_capture), float)
        job = RenderJob(t_capture, pose, self._models[profile.unique_id()], self.config.ideal,
                        self._models[color.unique_id()] if color is not None else None)
        self._renderer.submit(job)
        return _Pending(profile, color, number, t_capture, pose)

    def _deliver(self, job: "_Pending", capture: Capture, next_number: int, period: float, t_start: float) -> int:
        """Stamp and inject one rendered capture; returns the next frame number to capture."""
        # Readout and transmission start now, when the image is ready (the device clock's frame_timestamp);
        # the stamp of the capture itself is the middle of its exposure (sensor_timestamp, get_timestamp()).
        readout_device_t = float(self.config.clock.device_time(self.true_time()))
        time.sleep(self.config.delay.sample())  # USB transfer before the host sees it
        device_t = float(self.config.clock.device_time(job.t_capture))
        late = self.true_time() > job.t_capture + period
        if self._unplugged:  # pulled while this frame was on its way: it never arrives
            return next_number
        with self._lock:
            stalled = self.true_time() < self._stall_until_true_s
            self.stats.stalled += int(stalled)
        if stalled:  # captured before the stall, still on its way when it began: a stalled device sends nothing
            return next_number
        # Both images of a capture go in back to back, as the camera sends them, so that
        # librealsense's syncer pairs them instead of giving up on a colour frame still rendering.
        self._inject(job.profile, capture.raw, job.number, device_t, readout_device_t)
        if job.color_profile is not None and capture.rgb is not None:
            self._inject_color(job.color_profile, capture.rgb, job.number, device_t)
        self.stats.delivered += 1
        self.stats.late += int(late)
        record = SimFrameRecord(job.number, job.t_capture, device_t, time.monotonic_ns(), capture.render_s, late,
                                job.world_from_device, capture.truth)
        self.records.append(record)
        if self.on_record is not None:
            self.on_record(record)
        behind = self.true_time() - (t_start + next_number * period)
        if behind > self.config.max_lag_s:  # the link drops what it cannot carry
            caught_up = int(np.floor((self.true_time() - t_start) / period))
            self.stats.skipped_behind += caught_up - next_number
            next_number = caught_up
        return next_number

    def _active_color_profile(self) -> rs.video_stream_profile | None:
        """The colour mode the host streams, if any."""
        if self._color_sensor is None:
            return None
        active = self._color_sensor.get_active_streams()
        return active[0].as_video_stream_profile() if active else None

    def _inject_color(self, profile: rs.video_stream_profile, rgb: np.ndarray, number: int, device_t: float) -> None:
        """The colour frame of the same capture (same number and stamp, so the syncer pairs them)."""
        assert self._color_sensor is not None
        frame = rs.software_video_frame()
        frame.pixels = rgb
        frame.bpp = 3
        frame.stride = 3 * rgb.shape[1]
        frame.timestamp = device_t * 1000.0
        frame.domain = rs.timestamp_domain.hardware_clock
        frame.frame_number = number
        frame.profile = profile
        self._color_sensor.on_video_frame(frame)

    def _inject(self, profile: rs.video_stream_profile, raw: np.ndarray, number: int, device_t: float,
                readout_device_t: float) -> None:
        """Hand one z16 image to librealsense with hardware-clock stamp and metadata.

        As librealsense defines them: ``sensor_timestamp`` (and the frame's own timestamp) is the
        middle of the exposure, ``device_t``; ``frame_timestamp`` is when readout and transmission
        began, ``readout_device_t``, after the rendering (the simulated camera's processing latency).
        The host's clock model fits its receive times against the latter, which only the USB
        transfer separates from the arrival.

        A fresh ``software_video_frame`` per frame: the binding copies the pixels into a
        buffer librealsense frees itself, and re-setting ``pixels`` on a reused object would
        free a buffer librealsense may still hold.
        """
        stamp_us = int(round(device_t * 1e6))
        md = rs.frame_metadata_value
        sensor = self._sensor
        sensor.set_metadata(md.frame_counter, number)
        sensor.set_metadata(md.frame_timestamp, int(round(readout_device_t * 1e6)))
        sensor.set_metadata(md.sensor_timestamp, stamp_us)
        sensor.set_metadata(md.time_of_arrival, time.time_ns() // 1_000_000)
        sensor.set_metadata(md.actual_fps, SUPPORTED_FPS * 1000)
        sensor.set_metadata(md.frame_laser_power, int(sensor.get_option(rs.option.laser_power)))
        sensor.set_metadata(md.frame_laser_power_mode, 1)
        sensor.set_metadata(md.gain_level, int(sensor.get_option(rs.option.receiver_gain)))
        sensor.set_metadata(md.preset, int(sensor.get_option(rs.option.visual_preset)))
        frame = rs.software_video_frame()
        pixels = np.ascontiguousarray(raw, dtype=np.uint16)
        frame.pixels = pixels
        frame.bpp = 2
        frame.stride = 2 * pixels.shape[1]
        frame.timestamp = device_t * 1000.0
        frame.domain = rs.timestamp_domain.hardware_clock
        frame.frame_number = number
        frame.profile = profile
        sensor.on_video_frame(frame)


__all__ = ["L515Simulator", "L515SimConfig", "SimFrameRecord", "SimStats", "SENSOR_NAME", "color_model",
           "color_image", "make_video_stream", "COLOR_METRES_PER_LEVEL"]

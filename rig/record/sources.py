"""One reader per device: take what the driver delivers, stamp it, queue it, never block.

Each source owns its device's :class:`~rig.clock.ClockSync`: it feeds the raw
clock evidence (L515 hardware stamps, X4M05 time-request bursts, robot-base
heartbeat echoes) in arrival order, records every sample on ``/clock/<device>``
(so ``resync`` can refit later), and stamps each data message with
``log_time`` = the capture time mapped onto the host timeline and
``publish_time`` = the device's own clock. Until a clock has its first fit a
sample falls back to its host receive time and is counted as ``unsynced``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from rig import messages, recording
from rig.clock import ClockConfig, ClockSync, ProbeSample, StampSample
from rig.clock.samples import sample_to_dict
from rig.errors import RigError
from rig.record.recorder import Recorder, Stream

log = logging.getLogger(__name__)

TOPIC_COLOR = "/lidar/color"
TOPIC_UWB_BASEBAND = "/uwb/baseband"
TOPIC_UWB_RESPIRATION = "/uwb/respiration"
TOPIC_ROBOT_COMMAND = "/robot/command"
TOPIC_ROBOT_TELEMETRY = "/robot/telemetry"
TOPIC_CLOCK_PREFIX = "/clock/"

CALIBRATION_PERIOD_S = 1.0

_CLOCK_SCHEMA = {"title": "lidar_rig.ClockSample", "type": "object",
                 "properties": {"kind": {"type": "string", "enum": ["probe", "stamp"]},
                                "host_send_s": {"type": "number"}, "device_receive_s": {"type": "number"},
                                "device_send_s": {"type": "number"}, "host_receive_s": {"type": "number"},
                                "device_s": {"type": "number"}}}
_TELEMETRY_SCHEMA = {"title": "lidar_rig.RobotTelemetry", "type": "object",
                     "properties": {"device_time_us": {"type": "integer"}, "position_m": {"type": "number"},
                                    "position_from_start_m": {"type": "number"}, "velocity_m_s": {"type": "number"},
                                    "battery_pct": {"type": "integer"}, "faults": {"type": "integer"},
                                    "state": {"type": "string"}, "host_receive_ns": {"type": "integer"}}}
_COMMAND_SCHEMA = {"title": "lidar_rig.RobotCommand", "type": "object",
                   "properties": {"command": {"type": "string"}, "args": {"type": "object"},
                                  "ok": {"type": "boolean"}, "error": {"type": "string"}}}


@dataclass
class SourceStats:
    messages: int = 0
    unsynced: int = 0
    """Samples stamped with their receive time because the clock had no fit yet."""
    errors: int = 0


class ClockedStream:
    """A device's clock model and its /clock/<device> channel, shared by its threads."""

    def __init__(self, recorder: Recorder, stream: Stream, config: ClockConfig) -> None:
        self.recorder = recorder
        self.stream = stream
        self.sync = ClockSync(config)
        self.topic = TOPIC_CLOCK_PREFIX + config.device
        self.stats = SourceStats()
        self._lock = threading.Lock()
        self._config_json = {"config": config.to_dict()}

    def add(self, sample: ProbeSample | StampSample) -> None:
        """Feed the model and record the raw sample (log_time: its host arrival)."""
        with self._lock:
            self.sync.add(sample)
        payload = sample_to_dict(sample)
        stamp = self.recorder.host_ns_from_s(sample.host_receive_s)
        device_s = sample.device_s if isinstance(sample, StampSample) else sample.device_send_s
        topic, schema, meta = self.topic, _CLOCK_SCHEMA, self._config_json

        def write(w: recording.RecordingWriter) -> None:
            w.write_json(topic, payload, stamp, int(round(device_s * 1e9)), schema=schema,
                         metadata={"config": _json(meta["config"])})

        self.stream.put(topic, stamp, write)

    def flush(self) -> None:
        with self._lock:
            self.sync.flush()

    def to_host_ns(self, device_s: float, arrival_monotonic_s: float) -> int:
        """Capture time on the host timeline; the arrival time while the clock is not yet fitted."""
        with self._lock:
            mapped = float(self.sync.to_host(device_s, arrival_monotonic_s))
        if not math.isfinite(mapped):
            self.stats.unsynced += 1
            mapped = arrival_monotonic_s
        return self.recorder.host_ns_from_s(mapped)


def _json(value: Any) -> str:
    import json

    return json.dumps(value, separators=(",", ":"))


def _timestamp(msg: Any, stamp_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(stamp_ns, 1_000_000_000)


class _ThreadedSource:
    """A source with one or more daemon threads and a stop event."""

    name = "device"

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        thread = threading.Thread(target=self._guard(target), name=name, daemon=True)
        self._threads.append(thread)
        thread.start()

    def _guard(self, target: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                target()
            except Exception as exc:  # a reader dying must be visible in the file, not silent
                log.exception("%s reader failed", self.name)
                self.on_error(f"{self.name}: reader failed: {exc}")

        return run

    def on_error(self, reason: str) -> None:
        """Overridden by sources that record device loss."""

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=3.0)


# -- L515 -------------------------------------------------------------------------------------
class L515Source(_ThreadedSource):
    """Depth (+ colour) frames from the :class:`drivers.l515.L515` driver, stamps into its clock model."""

    name = "l515"

    def __init__(self, recorder: Recorder, driver: Any, clock: ClockConfig | None = None) -> None:
        super().__init__()
        self.recorder = recorder
        self.driver = driver
        self.stream = recorder.stream("l515")
        self.clock = ClockedStream(recorder, self.stream, clock or ClockConfig(device="l515", source="stamps"))
        self._last_calibration_s = -math.inf
        self.lost_reported = False

    def start(self) -> None:
        self._spawn(self._run, "record-l515")

    def _run(self) -> None:
        while not self._stop.is_set():
            frame = self.driver.read(timeout_s=0.2)
            if frame is None:
                if not self.driver.running:
                    self._report_loss()
                    return
                continue
            self._handle(frame)

    def _report_loss(self) -> None:
        if not self.lost_reported and not self._stop.is_set():
            self.lost_reported = True
            reason = getattr(self.driver, "loss_reason", "") or self.driver.state.value
            self.recorder.event(f"l515 lost: {reason}", level="error", name="l515")

    def _handle(self, frame: Any) -> None:
        arrival_s = frame.host_receive_ns / 1e9
        self.clock.add(StampSample(device_s=frame.device_timestamp_s, host_receive_s=arrival_s))
        stamp = self.clock.to_host_ns(frame.device_timestamp_s, arrival_s)
        device_ns = int(round(frame.device_timestamp_s * 1e9))
        self.clock.stats.messages += 1
        if arrival_s - self._last_calibration_s >= CALIBRATION_PERIOD_S:
            self._last_calibration_s = arrival_s
            intr = frame.intrinsics

            def write_calibration(w: recording.RecordingWriter) -> None:
                w.write_calibration(intr.matrix, intr.width, intr.height, stamp,
                                    distortion_model="plumb_bob" if intr.model == "none" else intr.model,
                                    distortion=list(intr.coeffs))

            self.stream.put(recording.TOPIC_CALIBRATION, stamp, write_calibration)
        depth, unit, serial = frame.depth, frame.depth_unit_m, self.driver.config.serial or ""
        self.stream.put(recording.TOPIC_DEPTH, stamp,
                        lambda w: w.write_depth(depth, unit, stamp, device_ns, sensor=f"l515 #{serial}"))
        if frame.color is not None:
            color = frame.color
            h, w_ = color.shape[:2]
            msg = RawImage(frame_id=recording.FRAME_LIDAR, width=w_, height=h, encoding="rgb8", step=3 * w_,
                           data=np.ascontiguousarray(color, np.uint8).tobytes())
            _timestamp(msg, stamp)
            self.stream.put(TOPIC_COLOR, stamp, lambda w: w.write_proto(TOPIC_COLOR, msg, stamp, device_ns))

    def stats(self) -> dict[str, Any]:
        s = self.driver.stats
        return {"frames": s.frames, "driver_dropped": s.dropped, "driver_queue_overflows": s.queue_overflows,
                "unsynced": self.clock.stats.unsynced, "state": self.driver.state.value}


# -- X4M05 ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class UwbRecordConfig:
    probe_period_s: float = 2.0
    """An LSL-style burst of time requests this often …"""
    probes_per_burst: int = 8
    probe_spacing_s: float = 0.064
    respiration_window_s: float = 30.0
    respiration_step_s: float = 5.0
    respiration_min_s: float = 20.0
    """The UWB pipeline needs two periods of its lowest band edge (0.1 Hz)."""


class X4M05Source(_ThreadedSource):
    """Baseband frames from :class:`drivers.x4m05.X4M05`, time-request bursts, online respiration."""

    name = "x4m05"

    def __init__(self, recorder: Recorder, driver: Any, config: UwbRecordConfig | None = None,
                 sampling_hz: float | None = None) -> None:
        from drivers.x4m05 import messages as x4

        super().__init__()
        self.recorder = recorder
        self.driver = driver
        self.config = config or UwbRecordConfig()
        self.sampling_hz = x4.BASEBAND_HZ if sampling_hz is None else sampling_hz
        self.stream = recorder.stream("x4m05")
        self.clock = ClockedStream(recorder, self.stream, ClockConfig(device="x4m05", source="probes"))
        self._window: deque[tuple[float, int, Any]] = deque()  # (device s, host stamp ns, frame)
        self._window_lock = threading.Lock()
        self.respirations = 0
        self.lost_reported = False

    def sync_now(self) -> None:
        """One burst of time requests, before streaming starts, so the first frame is already mapped."""
        self._burst()
        self.clock.flush()

    def start(self) -> None:
        self._spawn(self._run_frames, "record-x4m05")
        self._spawn(self._run_probes, "record-x4m05-sync")
        self._spawn(self._run_respiration, "record-x4m05-resp")

    def _burst(self) -> None:
        for _ in range(self.config.probes_per_burst):
            if self._stop.is_set():
                return
            probe = self.driver.time_probe()
            self.clock.add(ProbeSample(probe.t0, probe.t1, probe.t2, probe.t3))
            self._stop.wait(self.config.probe_spacing_s)

    def _run_probes(self) -> None:
        while not self._stop.wait(self.config.probe_period_s):
            try:
                self._burst()
            except RigError as exc:
                self.clock.stats.errors += 1
                if self._device_gone():
                    return
                log.warning("%s", exc)

    def _device_gone(self) -> bool:
        from drivers.x4m05.driver import DriverState

        if self.driver.state == DriverState.DISCONNECTED:
            if not self.lost_reported and not self._stop.is_set():
                self.lost_reported = True
                self.recorder.event(f"x4m05 lost: port {self.driver.port} disconnected", level="error", name="x4m05")
            return True
        return False

    def _run_frames(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.driver.read_frame(timeout_s=0.25)
            except RigError:
                if self._device_gone():
                    return
                continue
            self._handle(frame)

    def _handle(self, frame: Any) -> None:
        stamp = self.clock.to_host_ns(frame.device_time_s, frame.host_rx_ns / 1e9)
        device_us = int(round(frame.device_time_s * 1e6))
        self.clock.stats.messages += 1
        msg = messages.UwbBasebandFrame(
            frame_counter=frame.frame_counter, range_offset_m=float(frame.range_m[0]),
            bin_length_m=frame.bin_length_m, carrier_hz=frame.carrier_hz, sampling_hz=self.sampling_hz,
            i=frame.baseband.real.astype(np.float32).tolist(), q=frame.baseband.imag.astype(np.float32).tolist(),
            device_time_us=device_us,
        )
        _timestamp(msg, stamp)
        self.stream.put(TOPIC_UWB_BASEBAND, stamp,
                        lambda w: w.write_proto(TOPIC_UWB_BASEBAND, msg, stamp, device_us * 1000))
        with self._window_lock:
            self._window.append((frame.device_time_s, stamp, frame))
            while self._window and frame.device_time_s - self._window[0][0] > self.config.respiration_window_s:
                self._window.popleft()

    def _run_respiration(self) -> None:
        """Every step, the reference rate over the last window (its own thread: the FFTs never delay frames)."""
        while not self._stop.wait(self.config.respiration_step_s):
            with self._window_lock:
                window = list(self._window)
            if len(window) < 2 or window[-1][0] - window[0][0] < self.config.respiration_min_s:
                continue
            self._respiration(window)

    def _respiration(self, window: list[tuple[float, int, Any]]) -> None:
        from pipeline.uwb import respiration_from_frames

        frames = [f for _, _, f in window]
        try:
            results = respiration_from_frames(frames)
        except RigError as exc:
            log.debug("uwb respiration: %s", exc)
            return
        stamp = window[-1][1]
        for person, r in enumerate(results):
            msg = messages.UwbRespiration(
                rate_bpm=r.rate_bpm, breath_count_bpm=r.breath_count_bpm,
                window_s=float(window[-1][0] - window[0][0]), frame_rate_hz=r.frame_rate_hz,
                selected_bin=r.selected_bin, selected_range_m=r.selected_range_m,
                displacement_mm=(np.asarray(r.displacement_m) * 1e3).astype(np.float32).tolist(), person=person)
            _timestamp(msg, stamp)
            device_ns = int(round(window[-1][0] * 1e9))
            self.stream.put(TOPIC_UWB_RESPIRATION, stamp,
                            lambda w, m=msg: w.write_proto(TOPIC_UWB_RESPIRATION, m, stamp, device_ns))
            self.respirations += 1

    def stats(self) -> dict[str, Any]:
        s = self.driver.stats
        return {"frames": s.frames_delivered, "device_missing": s.frames_missing,
                "driver_queue_full": s.frames_dropped_queue_full, "crc_errors": s.parser.as_dict().get("crc_errors", 0),
                "unsynced": self.clock.stats.unsynced, "probe_errors": self.clock.stats.errors,
                "state": self.driver.state.value}


# -- robot base ---------------------------------------------------------------------------------
class RobotBaseSource:
    """The async robot-base driver on its own event loop thread: telemetry, heartbeat clock, commands.

    Commands from other threads go through :meth:`command`, which records them on
    /robot/command with their outcome. ``make_base`` builds and connects the
    driver (and, in simulation, the simulator) inside the loop.
    """

    name = "robot_base"

    def __init__(self, recorder: Recorder,
                 make_base: Callable[[], Coroutine[Any, Any, Any]],
                 close_base: Callable[[Any], Coroutine[Any, Any, None]]) -> None:
        self.recorder = recorder
        self.stream = recorder.stream("robot_base")
        self.clock = ClockedStream(recorder, self.stream, ClockConfig(device="robot_base", source="probes"))
        self._make_base = make_base
        self._close_base = close_base
        self.base: Any = None
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="record-robot-base", daemon=True)
        self._tasks: list[asyncio.Task[None]] = []
        self._last_probe_s = -math.inf
        self.telemetry = 0

    def start(self, timeout_s: float = 15.0) -> Any:
        """Start the loop, connect the base, start the telemetry and clock tasks; returns the driver."""
        self._thread.start()
        self.base = self.run(self._start(), timeout_s, "connect")
        return self.base

    async def _start(self) -> Any:
        base = await self._make_base()
        self.base = base
        self._tasks = [asyncio.create_task(self._telemetry_loop(base), name="record-robot-telemetry"),
                       asyncio.create_task(self._clock_loop(base), name="record-robot-clock")]
        return base

    def run(self, coroutine: Coroutine[Any, Any, Any], timeout_s: float, what: str) -> Any:
        """Run a coroutine on the base's loop from another thread, bounded by ``timeout_s``."""
        future = asyncio.run_coroutine_threadsafe(coroutine, self.loop)
        try:
            return future.result(timeout=timeout_s)
        except TimeoutError:
            future.cancel()
            raise RigError(f"robot base: {what} did not finish within {timeout_s:g} s") from None

    def command(self, name: str, timeout_s: float = 5.0, **kwargs: float) -> bool:
        """Send one driver command (``set_velocity``, ``move_by``, ``stop``) and record it with its outcome."""
        stamp = self.recorder.now_ns()
        ok, error = True, ""
        try:
            self.run(getattr(self.base, name)(**kwargs), timeout_s, name)
        except RigError as exc:
            ok, error = False, str(exc)
        payload = {"command": name, "args": kwargs, "ok": ok, "error": error}
        self.stream.put(TOPIC_ROBOT_COMMAND, stamp,
                        lambda w: w.write_json(TOPIC_ROBOT_COMMAND, payload, stamp, schema=_COMMAND_SCHEMA))
        if not ok:
            self.recorder.event(f"robot base {name} failed: {error}", level="error", name="robot_base")
        return ok

    async def _telemetry_loop(self, base: Any) -> None:
        while True:
            sample = await base.telemetry.get()
            self._handle(sample)

    def _handle(self, sample: Any) -> None:
        t = sample.telemetry
        arrival_s = sample.host_receive_ns / 1e9
        stamp = self.clock.to_host_ns(t.device_time_us / 1e6, arrival_s)
        payload = {"device_time_us": t.device_time_us, "position_m": t.position_m,
                   "position_from_start_m": sample.position_from_start_m, "velocity_m_s": t.velocity_m_s,
                   "battery_pct": t.battery_pct, "faults": int(t.faults), "state": t.state.name,
                   "host_receive_ns": sample.host_receive_ns}
        pose = np.eye(4)
        pose[2, 3] = sample.position_from_start_m  # the base moves along the optical axis (z)
        device_ns = t.device_time_us * 1000
        self.telemetry += 1

        def write(w: recording.RecordingWriter) -> None:
            w.write_json(TOPIC_ROBOT_TELEMETRY, payload, stamp, device_ns, schema=_TELEMETRY_SCHEMA)
            w.write_pose(pose, stamp)

        self.stream.put(TOPIC_ROBOT_TELEMETRY, stamp, write)

    async def _clock_loop(self, base: Any) -> None:
        """The driver keeps each heartbeat exchange as a raw :class:`ProbeSample`; add the new ones as they are."""
        while True:
            await asyncio.sleep(base.config.heartbeat_period_s / 2)
            for sample in list(base.clock_samples):
                if sample.host_receive_s <= self._last_probe_s:
                    continue
                self._last_probe_s = sample.host_receive_s
                self.clock.add(sample)

    def stats(self) -> dict[str, Any]:
        base = self.base
        return {"telemetry": self.telemetry, "unsynced": self.clock.stats.unsynced,
                "reconnects": getattr(base, "reconnect_count", 0), "bad_frames": getattr(base, "bad_frames", 0),
                "fault": getattr(base, "fault_reason", None)}

    def stop(self, timeout_s: float = 10.0) -> None:
        """Cancel the recording tasks and close the base (the driver sends STOP on close)."""
        if not self._thread.is_alive():
            return

        async def shutdown() -> None:
            for task in self._tasks:
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            if self.base is not None:
                await self._close_base(self.base)

        try:
            self.run(shutdown(), timeout_s, "close")
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(timeout=2.0)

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
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any

import numpy as np
from rig import recording
from rig.clock import ClockConfig, ClockSync, ProbeSample, StampSample
from rig.clock.samples import sample_to_dict
from rig.errors import RigError
from rig.format import FRAME_LIDAR, META_CLOCK_CONFIG, schemas, topics
from rig.format.messages import RawImage, UwbBasebandFrame
from rig.loop_thread import LoopThread
from rig.record.recorder import Recorder, Stream

log = logging.getLogger(__name__)

CALIBRATION_PERIOD_S = 1.0
L515_SETTLE_STAMPS = 15
"""Frames held at the start of an L515 clock segment (0.5 s): then the envelope has seen a fast transfer."""
MAX_HELD_TELEMETRY = 100
"""Telemetry held back while the base's clock has no fit yet (5 s at 20 Hz; beyond, stamped by arrival)."""


@dataclass(frozen=True)
class TappedDepth:
    """One depth frame as the L515 reader wrote it, handed to a tap (the live analysis): no copy, no decoding."""

    stamp_ns: int
    """Its log_time: the capture time on the recording's host timeline."""
    frame_number: int
    depth_raw: np.ndarray
    """uint16 (H, W), as recorded; read-only by convention (the recorder holds the same array)."""
    depth_unit_m: float
    intrinsics: np.ndarray
    """3×3 pinhole matrix K."""


@dataclass(frozen=True)
class TappedUwb:
    """One radar baseband frame as the X4M05 reader wrote it, handed to a tap."""

    stamp_ns: int
    baseband: np.ndarray
    """complex (bins,)."""
    range_offset_m: float
    bin_length_m: float
    carrier_hz: float


Tap = Callable[[Any], None]
"""Called on the reader's thread with each frame it writes; must return at once (a mailbox, a ring buffer)."""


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
        self.topic = topics.clock(config.device)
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
        topic, schema, meta = self.topic, schemas.CLOCK_SAMPLE, self._config_json

        def write(w: recording.RecordingWriter) -> None:
            w.write_json(topic, payload, stamp, int(round(device_s * 1e9)), schema=schema,
                         metadata={META_CLOCK_CONFIG: _json(meta["config"])})

        self.stream.put(topic, stamp, write)

    def flush(self) -> None:
        with self._lock:
            self.sync.flush()

    def settled(self, min_points: int) -> bool:
        """The current clock segment has a fit from at least ``min_points`` points (stamps or bursts)."""
        with self._lock:
            segments = self.sync.segments if self.sync.synchronised else []
        return bool(segments) and segments[-1].n_points >= min_points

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
        self.tap: Tap | None = None
        """Handed every frame this reader writes (the live analysis); set before :meth:`start`."""
        self.tap_errors = 0

    def _to_tap(self, item: Any) -> None:
        """A failing tap is counted and logged once (as the recorder's taps are), never allowed to stop the reader:
        a tap failing on every frame would otherwise log a traceback 30 times a second from the reader thread."""
        try:
            self.tap(item)  # type: ignore[misc]
        except Exception:  # noqa: BLE001 - the recording goes on whatever the live analysis does
            self.tap_errors += 1
            if self.tap_errors == 1:
                log.exception("%s: live tap failed (counted; further failures not logged)", self.name)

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
        self._held: list[Any] = []
        self.lost_reported = False
        self.loss_reason = ""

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
            self.loss_reason = getattr(self.driver, "loss_reason", "") or self.driver.state.value
            self.lost_reported = True
            self.recorder.event(f"l515 lost: {self.loss_reason}", level="error", name="l515")

    def _handle(self, frame: Any) -> None:
        """Feed the clock; hold the first frames of a clock segment until its envelope has
        ``L515_SETTLE_STAMPS`` stamps (a young envelope is as late as its few first delays)."""
        # The clock is fitted on the readout stamp (only the USB transfer lies between it and the
        # arrival); the frame is placed at its capture stamp, mapped through that clock. Fitting the
        # capture stamp would take the camera's processing latency for transport delay.
        self.clock.add(StampSample(device_s=frame.readout_timestamp_s, host_receive_s=frame.host_receive_ns / 1e9))
        self.clock.stats.messages += 1
        if not self.clock.settled(L515_SETTLE_STAMPS) and len(self._held) < L515_SETTLE_STAMPS:
            self._held.append(frame)
            return
        self._release_held()
        self._write(frame)

    def _release_held(self) -> None:
        held, self._held = self._held, []
        for frame in held:
            self._write(frame)

    def stop(self) -> None:
        super().stop()
        self._release_held()  # a stream shorter than the settling: written with what the clock has

    def _write(self, frame: Any) -> None:
        arrival_s = frame.host_receive_ns / 1e9
        capture_s = frame.capture_timestamp_s
        # Read the capture stamp as if it had been sent at once: the camera's own processing time
        # (readout − capture, 0.6 s behind on a loaded machine) is not a transport delay that the
        # clock's plausibility bound (max_delay_s) should judge.
        stamp = self.clock.to_host_ns(capture_s, arrival_s - (frame.readout_timestamp_s - capture_s))
        device_ns = int(round(capture_s * 1e9))
        if arrival_s - self._last_calibration_s >= CALIBRATION_PERIOD_S:
            self._last_calibration_s = arrival_s
            intr = frame.intrinsics

            def write_calibration(w: recording.RecordingWriter) -> None:
                w.write_calibration(intr.matrix, intr.width, intr.height, stamp,
                                    distortion_model="plumb_bob" if intr.model == "none" else intr.model,
                                    distortion=list(intr.coeffs))

            self.stream.put(topics.CALIBRATION, stamp, write_calibration)
        depth, unit, serial = frame.depth, frame.depth_unit_m, self.driver.config.serial or ""
        self.stream.put(topics.DEPTH, stamp,
                        lambda w: w.write_depth(depth, unit, stamp, device_ns, sensor=f"l515 #{serial}"))
        if self.tap is not None:
            self._to_tap(TappedDepth(stamp, int(getattr(frame, "frame_number", 0)), depth, unit,
                                     np.asarray(frame.intrinsics.matrix, float)))
        if frame.color is not None:
            color = frame.color
            h, w_ = color.shape[:2]
            msg = RawImage(frame_id=FRAME_LIDAR, width=w_, height=h, encoding="rgb8", step=3 * w_,
                           data=np.ascontiguousarray(color, np.uint8).tobytes())
            _timestamp(msg, stamp)
            self.stream.put(topics.COLOR, stamp, lambda w: w.write_proto(topics.COLOR, msg, stamp, device_ns))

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


class X4M05Source(_ThreadedSource):
    """Baseband frames from :class:`drivers.x4m05.X4M05` and time-request bursts."""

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
        self.lost_reported = False
        self.loss_reason = ""

    def sync_now(self) -> None:
        """One burst of time requests, before streaming starts, so the first frame is already mapped."""
        self._burst()
        self.clock.flush()

    def start(self) -> None:
        self._spawn(self._run_frames, "record-x4m05")
        self._spawn(self._run_probes, "record-x4m05-sync")

    def _burst(self) -> None:
        for _ in range(self.config.probes_per_burst):
            if self._stop.is_set():
                return
            self.clock.add(self.driver.time_probe())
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
                self.loss_reason = f"port {self.driver.port} disconnected"
                self.lost_reported = True
                self.recorder.event(f"x4m05 lost: {self.loss_reason}", level="error", name="x4m05")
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
        msg = UwbBasebandFrame(
            frame_counter=frame.frame_counter, range_offset_m=float(frame.range_m[0]),
            bin_length_m=frame.bin_length_m, carrier_hz=frame.carrier_hz, sampling_hz=self.sampling_hz,
            i=frame.baseband.real.astype(np.float32).tolist(), q=frame.baseband.imag.astype(np.float32).tolist(),
            device_time_us=device_us,
        )
        _timestamp(msg, stamp)
        self.stream.put(topics.UWB_BASEBAND, stamp,
                        lambda w: w.write_proto(topics.UWB_BASEBAND, msg, stamp, device_us * 1000))
        if self.tap is not None:
            self._to_tap(TappedUwb(stamp, np.asarray(frame.baseband), float(frame.range_m[0]),
                                   float(frame.bin_length_m), float(frame.carrier_hz)))

    def stats(self) -> dict[str, Any]:
        s = self.driver.stats
        return {"frames": s.frames_delivered, "device_missing": s.frames_missing,
                "driver_queue_full": s.frames_dropped_queue_full, "crc_errors": s.parser.as_dict().get("crc_errors", 0),
                "unsynced": self.clock.stats.unsynced, "probe_errors": self.clock.stats.errors,
                "state": self.driver.state.value}


# -- robot base ---------------------------------------------------------------------------------
class RobotBaseSource:
    """The async robot-base driver on the session's event loop thread: telemetry, heartbeat clock, commands.

    Commands from other threads go through :meth:`command`, which records them on
    /robot/command with their outcome. ``make_base`` finds and connects the driver
    inside the loop (where, in simulation, the simulated base lives too).
    """

    name = "robot_base"

    def __init__(self, recorder: Recorder, loop: LoopThread,
                 make_base: Callable[[], Coroutine[Any, Any, Any]]) -> None:
        self.recorder = recorder
        self.stream = recorder.stream("robot_base")
        self.clock = ClockedStream(recorder, self.stream, ClockConfig(device="robot_base", source="probes"))
        self._make_base = make_base
        self.base: Any = None
        self.loop = loop
        self._tasks: list[asyncio.Task[None]] = []
        self._last_probe_s = -math.inf
        self._fault_noted: str | None = None
        self.telemetry = 0
        self._held: list[Any] = []

    def start(self, timeout_s: float = 15.0) -> Any:
        """Connect the base, start the telemetry and clock tasks; returns the driver."""
        self.base = self.run(self._start(), timeout_s, "connect")
        return self.base

    def failure(self) -> str | None:
        """The driver gave up on the base (link lost beyond its reconnect budget, base rebooted): the trial cannot go on.

        A latched fault (a missed heartbeat reply, a travel guard) has already stopped the base and is
        recorded as an event; it ends a trial only through its motion (the next move is refused), so a
        trial with the base standing still keeps its data.
        """
        base = self.base
        return getattr(base, "loss_reason", None) if base is not None else None

    def _note_fault(self) -> None:
        reason = self.base.fault_reason if self.base is not None else None
        if reason is not None and reason != self._fault_noted:
            self.recorder.event(f"robot base fault: {reason}; the base was stopped", level="error", name="robot_base")
        self._fault_noted = reason

    async def _start(self) -> Any:
        base = await self._make_base()
        self.base = base
        self._tasks = [asyncio.create_task(self._telemetry_loop(base), name="record-robot-telemetry"),
                       asyncio.create_task(self._clock_loop(base), name="record-robot-clock")]
        return base

    def run(self, coroutine: Coroutine[Any, Any, Any], timeout_s: float, what: str) -> Any:
        """Run a coroutine on the base's loop from another thread, bounded by ``timeout_s``."""
        return self.loop.run(coroutine, timeout_s, f"robot base: {what}")

    def command(self, name: str, timeout_s: float = 5.0, **kwargs: float) -> bool:
        """Send one driver command (``set_velocity``, ``move_by``, ``stop``) and record it with its outcome."""
        stamp = self.recorder.now_ns()
        ok, error = True, ""
        try:
            self.run(getattr(self.base, name)(**kwargs), timeout_s, name)
        except RigError as exc:
            ok, error = False, str(exc)
        payload = {"command": name, "args": kwargs, "ok": ok, "error": error}
        self.stream.put(topics.ROBOT_COMMAND, stamp,
                        lambda w: w.write_json(topics.ROBOT_COMMAND, payload, stamp, schema=schemas.ROBOT_COMMAND))
        if not ok:
            self.recorder.event(f"robot base {name} failed: {error}", level="error", name="robot_base")
        return ok

    async def _telemetry_loop(self, base: Any) -> None:
        while True:
            sample = await base.telemetry.get()
            self._handle(sample)

    def _handle(self, sample: Any) -> None:
        """Hold telemetry until the heartbeat clock has settled (two bursts, ~1.6 s after connecting:
        one min-RTT heartbeat alone is off by its asymmetry, ~1 ms),
        then write it mapped: stamped by its arrival instead, the first second of every trial was off
        by the BLE delay (~4 ms), more than the 1 ms the rig keeps."""
        if not self.clock.settled(2) and len(self._held) < MAX_HELD_TELEMETRY:
            self._held.append(sample)
            return
        self._release_held()
        self._write_telemetry(sample)

    def _release_held(self) -> None:
        held, self._held = self._held, []
        for sample in held:
            self._write_telemetry(sample)

    def _write_telemetry(self, sample: Any) -> None:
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
        self._note_fault()

        def write(w: recording.RecordingWriter) -> None:
            w.write_json(topics.ROBOT_TELEMETRY, payload, stamp, device_ns, schema=schemas.ROBOT_TELEMETRY)
            w.write_pose(pose, stamp)

        self.stream.put(topics.ROBOT_TELEMETRY, stamp, write)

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
        if not self.loop.running:
            return

        async def shutdown() -> None:
            for task in self._tasks:
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            self._release_held()  # a trial shorter than the first clock burst: stamped by arrival
            if self.base is not None:
                await self.base.close()

        self.run(shutdown(), timeout_s, "close")

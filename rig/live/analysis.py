"""The LiDAR's live analysis: the whole pipeline on the newest depth frame, per person live outputs.

A :class:`LiveLidar` takes frames from a one-slot :class:`~rig.live.mailbox.Mailbox` the L515 reader
offers into (it skips what it cannot keep up with, and counts it), runs
:class:`pipeline.analyze.Analyzer` on each (``segment`` then ``process``: the same stages as offline), and
writes per person, on the analysed frame's ``log_time``:

* ``/live/target<N>/translation``: ICP and MICP translations (z is eq. 4's input);
* ``/live/target<N>/respiration``: y(t) band-passed over the last ``window_s``, its newest sample, mm;
* ``/live/target<N>/rate``: breaths per minute over that window, once ``min_rate_s`` of signal exists;
* ``/live/target<N>/roi``: the RoI's box in this frame and how many of this frame's points fall in it;
* ``/live/target<N>/points``: a decimated ``foxglove.PointCloud`` of the person, field ``roi`` = 1 on RoI points.

``N`` counts people in the order the live analysis first registered them. The band-pass is zero-phase
over the window, so its newest sample is an edge value: right for a live view, not for scoring (the
offline analysis after the trial is the one scored).
"""

from __future__ import annotations

import bisect
import logging
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline import respiration
from rig.format import FRAME_LIDAR, schemas, topics
from rig.live.config import LiveConfig
from rig.live.mailbox import Mailbox
from rig.live.priority import lower_this_thread
from rig.live.sink import LiveSink

log = logging.getLogger(__name__)

MAX_LATENCIES = 200_000
"""Latencies kept for the benchmark (well over 10 minutes at 30 Hz)."""


@dataclass
class TargetLive:
    """What the live view keeps about one person (a pipeline track)."""

    index: int
    """``N`` of its ``/live/target<N>/…`` topics."""
    track_id: int
    last_stamp_ns: int = 0
    """log_time of the last frame in which the person was registered."""
    rate_bpm: float | None = None
    signal_mm: float | None = None
    roi_points: int = 0
    roi_points_now: int = 0
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Reference centroid in the camera frame (for pairing with the radar's reflectors)."""
    rates: list[tuple[int, float]] = field(default_factory=list)
    """(log_time, bpm) of every live rate (the benchmark compares them with the offline rate)."""
    _last_points_ns: int = -(1 << 62)
    _last_rate_t_s: float = -1e9


class LiveLidar:
    """The live LiDAR pipeline in its own thread (see the module docstring)."""

    def __init__(self, sink: LiveSink, config: LiveConfig = LiveConfig(), pipeline: Any = None,
                 segmenter: Any = None) -> None:
        from pipeline.analyze import PipelineConfig

        self.sink = sink
        self.config = config
        self.pipeline = pipeline or PipelineConfig(baselines=False)
        self._segmenter = segmenter
        self.mailbox: Mailbox[Any] = Mailbox()
        self.analyzer: Any = None
        self.targets: dict[int, TargetLive] = {}
        self.frames = 0
        """Frames analysed."""
        self.last_stamp_ns: int | None = None
        """log_time of the last analysed frame."""
        self.errors = 0
        self.error: str | None = None
        self.latencies_ms: deque[float] = deque(maxlen=MAX_LATENCIES)
        """Capture (log_time) to the live respiration sample, per sample."""
        self.waits_ms: deque[float] = deque(maxlen=MAX_LATENCIES)
        """Capture to the start of the frame's analysis (device, transport, reader, mailbox), per frame."""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()

    # -- the tap and the thread --------------------------------------------------------------------
    def offer(self, tapped: Any) -> None:
        """The L515 reader's tap: never blocks (the newest frame replaces a waiting one)."""
        self.mailbox.offer(tapped)

    def start(self) -> "LiveLidar":
        self._thread = threading.Thread(target=self._run, name="live-lidar", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        self.mailbox.close()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        lower_this_thread(self.config.nice)
        try:
            self._prepare()  # onnxruntime's threads start here, so they inherit the niceness
        except Exception as exc:  # noqa: BLE001 - no model: the recording goes on without live LiDAR
            self.error = f"live LiDAR analysis not started: {exc}"
            log.warning("%s", self.error)
            return
        while not self._stop.is_set():
            tapped = self.mailbox.take(timeout_s=0.2)
            if tapped is None:
                continue
            try:
                self.analyse(tapped)
            except Exception:  # noqa: BLE001 - one bad frame must not end the live view
                self.errors += 1
                log.exception("live LiDAR analysis failed on frame %s", getattr(tapped, "frame_number", "?"))

    def _prepare(self) -> None:
        from pipeline.analyze import Analyzer

        if self.analyzer is None:
            self.analyzer = Analyzer(self.pipeline, self._segmenter)

    # -- one frame ----------------------------------------------------------------------------------
    def analyse(self, tapped: Any) -> None:
        """Run the pipeline on one tapped frame and write what it gives (callable without the thread)."""
        from rig.recording import DepthFrame

        self._prepare()
        self.waits_ms.append((self.sink.now_ns() - int(tapped.stamp_ns)) / 1e6)
        depth_m = tapped.depth_raw.astype(np.float32) * np.float32(tapped.depth_unit_m)
        frame = DepthFrame(index=self.frames, stamp_ns=int(tapped.stamp_ns), depth_m=depth_m,
                           intrinsics=np.asarray(tapped.intrinsics, float))
        analyzer = self.analyzer
        parts = analyzer.segment(frame)
        analyzer.process(frame, parts)
        with self._lock:
            self.frames += 1
            self.last_stamp_ns = frame.stamp_ns
        t_now = (frame.stamp_ns - analyzer.first_stamp) * 1e-9
        updated = [track for track in analyzer.tracks.values() if track.t_s and abs(track.t_s[-1] - t_now) < 1e-9]
        clouds = _part_clouds(parts, frame, self.config.max_points)
        for track in updated:
            self._publish(track, frame, t_now, clouds)
        for track in analyzer.tracks.values():  # not registered in this frame: what of its RoI is in view?
            live = self.targets.get(track.track_id)
            if live is not None and track not in updated:
                live.roi_points_now = int(self._person_points(track, clouds)[1].sum())

    def _target(self, track: Any) -> TargetLive:
        live = self.targets.get(track.track_id)
        if live is None:
            c = track.centroid
            live = TargetLive(index=len(self.targets), track_id=track.track_id, roi_points=int(track.roi.sum()),
                              position_m=(float(c[0]), float(c[1]), float(c[2])))
            with self._lock:
                self.targets[track.track_id] = live
        return live

    def _publish(self, track: Any, frame: Any, t_now: float, clouds: list[np.ndarray]) -> None:
        cfg = self.config
        live = self._target(track)
        stamp = frame.stamp_ns
        n = live.index
        icp, micp = np.asarray(track.icp[-1], float), np.asarray(track.micp[-1], float)
        self.sink.json(topics.live_target(n, "translation"), stamp, {
            "icp_m": icp.round(6).tolist(), "micp_m": micp.round(6).tolist(),
            "icp_z_mm": round(float(icp[2]) * 1e3, 4), "micp_z_mm": round(float(micp[2]) * 1e3, 4),
            "icp_minus_micp_z_mm": round(float(icp[2] - micp[2]) * 1e3, 4)}, schemas.LIVE_TRANSLATION)
        filtered, span_s = self._waveform(track, t_now)
        if filtered is not None:
            latency_ms = (self.sink.now_ns() - stamp) / 1e6
            live.signal_mm = float(filtered[-1]) * 1e3
            self.sink.json(topics.live_target(n, "respiration"), stamp, {
                "signal_mm": round(live.signal_mm, 4), "window_s": round(span_s, 3),
                "latency_ms": round(latency_ms, 2)}, schemas.LIVE_RESPIRATION)
            self.latencies_ms.append(latency_ms)
            if span_s >= cfg.min_rate_s and t_now - live._last_rate_t_s >= cfg.rate_period_s:
                live._last_rate_t_s = t_now
                bpm = respiration.best_rate_bpm(filtered, cfg.grid_hz, self.pipeline.rate.band_hz)
                if np.isfinite(bpm):
                    live.rate_bpm = float(bpm)
                    live.rates.append((stamp, float(bpm)))
                    self.sink.json(topics.live_target(n, "rate"), stamp,
                                   {"rate_bpm": round(float(bpm), 3), "window_s": round(span_s, 3)}, schemas.LIVE_RATE)
        points, in_roi = self._person_points(track, clouds)
        box = _roi_box(track, frame)
        live.roi_points_now = int(in_roi.sum())
        live.last_stamp_ns = stamp
        self.sink.json(topics.live_target(n, "roi"), stamp, {
            "bbox_px": list(box) if box is not None else [], "roi_points": live.roi_points,
            "roi_points_now": live.roi_points_now}, schemas.LIVE_ROI)
        if len(points) and stamp - live._last_points_ns >= 1e9 / cfg.points_hz:
            live._last_points_ns = stamp
            self.sink.proto(topics.live_target(n, "points"), stamp, point_cloud(points, in_roi, stamp))

    def _waveform(self, track: Any, t_now: float) -> tuple[np.ndarray | None, float]:
        """y(t) over the last window on a grid ending at this frame, band-passed; None before ``min_waveform_s``."""
        cfg = self.config
        start = bisect.bisect_left(track.t_s, t_now - cfg.window_s)
        t = np.asarray(track.t_s[start:], float)
        if len(t) < 2:
            return None, 0.0
        span = float(t[-1] - t[0])
        if span < cfg.min_waveform_s:
            return None, span
        icp_z = np.fromiter((v[2] for v in track.icp[start:]), float, len(t))
        micp_z = np.fromiter((v[2] for v in track.micp[start:]), float, len(t))
        y = respiration.eq4_signal(icp_z, micp_z, signed=self.pipeline.signed)
        count = int(span * cfg.grid_hz) + 1
        grid = t_now - np.arange(count)[::-1] / cfg.grid_hz
        return respiration.bandpass(np.interp(grid, t, y), cfg.grid_hz, self.pipeline.rate.band_hz), span

    def _person_points(self, track: Any, clouds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """This frame's (decimated) points of the person and which lie in the RoI, judged in the reference
        frame through the person's latest ICP transform. The person is the part whose registered centroid
        lies nearest the reference's."""
        if not clouds:
            return np.zeros((0, 3)), np.zeros(0, bool)
        transform = np.asarray(track.last_icp, float)
        rot, shift = transform[:3, :3], transform[:3, 3]
        aligned = [c @ rot.T + shift for c in clouds]
        distance = [float(np.linalg.norm(a.mean(axis=0) - track.centroid)) if len(a) else np.inf for a in aligned]
        best = int(np.argmin(distance))
        if not np.isfinite(distance[best]) or distance[best] > 0.5:
            return np.zeros((0, 3)), np.zeros(0, bool)
        ref = track.reference.points[track.roi]
        lo, hi = ref.min(axis=0), ref.max(axis=0)
        margin = np.array([0.0, 0.0, 0.05])  # the chest moves along z: the box is the RoI's x–y band
        inside = np.all((aligned[best] >= lo - margin) & (aligned[best] <= hi + margin), axis=1)
        return clouds[best], inside

    # -- what the console and the benchmark read ------------------------------------------------------
    def snapshot(self) -> tuple[int | None, list[TargetLive]]:
        """(last analysed log_time, the people) under the lock, for another thread."""
        with self._lock:
            return self.last_stamp_ns, list(self.targets.values())


def _part_clouds(parts: list[np.ndarray], frame: Any, max_points: int) -> list[np.ndarray]:
    """Each person mask's points in the camera frame, evenly thinned so all of them hold ≤ ``max_points``."""
    from pipeline.pointcloud import backproject

    clouds = [backproject(frame.depth_m, mask, frame.intrinsics)[0] for mask in parts]
    total = sum(len(c) for c in clouds)
    if total > max_points:
        share = max_points / total
        clouds = [c[np.linspace(0, len(c) - 1, max(int(len(c) * share), 1)).astype(np.int64)] if len(c) else c
                  for c in clouds]
    return clouds


def _roi_box(track: Any, frame: Any) -> tuple[int, int, int, int] | None:
    """The RoI's reference points carried into this frame (inverse of the latest ICP transform), projected: px."""
    ref = track.reference.points[track.roi]
    if not len(ref):
        return None
    transform = np.asarray(track.last_icp, float)
    rot, shift = transform[:3, :3], transform[:3, 3]
    now = (ref - shift) @ rot  # inverse of p_ref = R p + t
    now = now[now[:, 2] > 0]
    if not len(now):
        return None
    k = frame.intrinsics
    u = k[0, 0] * now[:, 0] / now[:, 2] + k[0, 2]
    v = k[1, 1] * now[:, 1] / now[:, 2] + k[1, 2]
    h, w = frame.depth_m.shape
    u0, u1 = int(np.clip(np.floor(u.min()), 0, w - 1)), int(np.clip(np.ceil(u.max()), 0, w - 1))
    v0, v1 = int(np.clip(np.floor(v.min()), 0, h - 1)), int(np.clip(np.ceil(v.max()), 0, h - 1))
    return u0, v0, u1, v1


def point_cloud(points: np.ndarray, in_roi: np.ndarray, stamp_ns: int) -> Any:
    """A ``foxglove.PointCloud`` in the LiDAR frame: float32 x, y, z and ``roi`` (1 on RoI points, else 0)."""
    from rig.format.messages import PackedElementField, PointCloud

    packed = np.zeros((len(points), 4), np.float32)
    packed[:, :3] = points
    packed[:, 3] = in_roi.astype(np.float32)
    msg = PointCloud(frame_id=FRAME_LIDAR, point_stride=16, data=packed.astype("<f4").tobytes())
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(stamp_ns), 1_000_000_000)
    msg.pose.orientation.w = 1.0
    for i, name in enumerate(("x", "y", "z", "roi")):
        msg.fields.add(name=name, offset=4 * i, type=PackedElementField.FLOAT32)
    return msg


__all__ = ["LiveLidar", "TargetLive", "point_cloud"]

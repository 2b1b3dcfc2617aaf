"""Data-quality gates: the numbers a trial measured in, a verdict and readable reasons out.

Why: a trial with half its depth frames missing, a clock that reset mid-trial or a person the
registration kept losing must not look like a good one in the catalog, the console or a pooled
statistic. Every number is measured once, where it is produced, and passed on here:

* streams (:class:`StreamQuality`): messages written, first/last ``log_time`` and the longest gap
  per topic come from the recorder (``/rig/stats``, :class:`rig.record.recorder.RecordSummary`);
  drops by cause from the drivers' counters (:mod:`rig.record.sources`: *device* = frame-number or
  counter gaps the device reports, *driver queue* = frames the driver's queue discarded) and the
  recorder's own queue drops (*recorder*);
* clocks (:class:`ClockQuality`): the fit of each device clock (:mod:`rig.clock`): residual scale,
  rejected samples, segments (a reset starts a new one);
* tracking (:class:`TrackingQuality`): from scoring, per scored person, the frames registered
  without a re-seed and the RoI size (:mod:`rig.score`).

The limits are the rig profile's ``[quality]`` section (:class:`rig.profile.QualityProfile`). A
trial outside any of them is ``degraded``; each reason is one phrase, e.g. ``depth 15.2 Hz of 30 Hz
nominal (51 %)``. The steps, one per function: :func:`stream_reasons`, :func:`clock_reasons`,
:func:`tracking_reasons`, then :func:`judge` over all of them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING, Any

from rig.errors import RigError
from rig.format import topics
from rig.profile import LidarProfile, QualityProfile, RadarProfile

if TYPE_CHECKING:
    from rig.clock import ClockSync
    from rig.record.recorder import RecordSummary
    from rig.record.session import RecordingSession

BASE_TELEMETRY_HZ = 20.0
"""The base notifies telemetry at 20 Hz (drivers/robot_base/PROTOCOL.md)."""
OK, DEGRADED = "ok", "degraded"
DROP_CAUSES = ("device", "driver queue", "recorder")


@dataclass(frozen=True)
class StreamSpec:
    """Which recorder topic a stream is, and which of its device's counters are its drops."""

    name: str
    topic: str
    device: str
    """The stats source (``/rig/stats`` ``devices`` key) of its driver."""
    device_drops: str | None
    queue_drops: str | None


STREAMS = (
    StreamSpec("depth", topics.DEPTH, "l515", "driver_dropped", "driver_queue_overflows"),
    StreamSpec("UWB", topics.UWB_BASEBAND, "x4m05", "device_missing", "driver_queue_full"),
    StreamSpec("base telemetry", topics.ROBOT_TELEMETRY, "robot_base", None, None),
)


# -- the measured numbers ---------------------------------------------------------------------------
@dataclass
class StreamQuality:
    """One stream over the trial: how much of its nominal rate arrived, what was lost and why, the longest gap."""

    stream: str
    topic: str
    nominal_hz: float
    delivered: int
    window_s: float
    """From the stream's first message to the trial's last data message (a stream starts when its device
    does; one that stops early is short of frames over this window)."""
    drops: dict[str, int] = field(default_factory=dict)
    """By cause: device, driver queue, recorder."""
    max_gap_s: float = 0.0
    """Longest interval between two messages, or from the last one to the trial's end."""

    @property
    def delivered_hz(self) -> float:
        return (self.delivered - 1) / self.window_s if self.delivered >= 2 and self.window_s > 0 else 0.0

    @property
    def delivered_share(self) -> float:
        return self.delivered_hz / self.nominal_hz if self.nominal_hz > 0 else math.nan

    @property
    def dropped(self) -> int:
        return sum(self.drops.values())

    @property
    def drop_share(self) -> float:
        total = self.delivered + self.dropped
        return self.dropped / total if total else 0.0

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "delivered_hz": _round(self.delivered_hz), "delivered_share": _round(self.delivered_share),
                "dropped": self.dropped, "drop_share": _round(self.drop_share)}


@dataclass
class ClockQuality:
    """One device clock's fit at the end of the trial."""

    device: str
    samples: int
    accepted: int
    """Points the fit accepted (a probe burst counts once)."""
    rejected: int
    segments: int
    scale_ms: float
    drift_ppm: float

    @property
    def resets(self) -> int:
        return max(self.segments - 1, 0)

    @property
    def rejected_share(self) -> float:
        offered = self.accepted + self.rejected
        return self.rejected / offered if offered else 0.0

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "scale_ms": _round(self.scale_ms), "drift_ppm": _round(self.drift_ppm),
                "resets": self.resets, "rejected_share": _round(self.rejected_share)}


@dataclass
class TrackingQuality:
    """One scored person: registered frames, re-seeds and RoI size, from the pipeline's result."""

    target: int
    frames_total: int
    """Depth frames the pipeline processed in the trial."""
    frames: int
    """Frames in which this person was registered (re-seeded ones included)."""
    reseeds: int
    failed_frames: int
    roi_points: int

    @property
    def tracked_share(self) -> float:
        return max(self.frames - self.reseeds, 0) / self.frames_total if self.frames_total else 0.0

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "tracked_share": _round(self.tracked_share)}


@dataclass
class TrialQuality:
    """Everything the gates judge for one trial; ``tracking`` is None until the trial is scored."""

    streams: list[StreamQuality] = field(default_factory=list)
    clocks: list[ClockQuality] = field(default_factory=list)
    tracking: list[TrackingQuality] | None = None

    def to_json(self) -> dict[str, Any]:
        return {"streams": [s.to_json() for s in self.streams], "clocks": [c.to_json() for c in self.clocks],
                "tracking": None if self.tracking is None else [t.to_json() for t in self.tracking]}

    @classmethod
    def from_json(cls, data: Any) -> "TrialQuality":
        """Back from the catalog's ``quality`` column (derived keys are ignored)."""
        if not isinstance(data, dict):
            return cls()

        def make(kind: type, item: dict[str, Any]) -> Any:
            names = {f.name for f in fields(kind)}
            values = {k: (math.nan if v is None else v) for k, v in item.items() if k in names}
            return kind(**values)

        try:
            tracking = data.get("tracking")
            return cls([make(StreamQuality, s) for s in data.get("streams") or []],
                       [make(ClockQuality, c) for c in data.get("clocks") or []],
                       None if tracking is None else [make(TrackingQuality, t) for t in tracking])
        except TypeError as exc:
            raise RigError(f"catalogued quality is not readable ({exc})") from None


@dataclass
class Verdict:
    status: str
    """ok | degraded"""
    reasons: list[str] = field(default_factory=list)

    @property
    def degraded(self) -> bool:
        return self.status == DEGRADED

    def line(self) -> str:
        return "ok" if not self.degraded else "degraded: " + "; ".join(self.reasons)


def _round(value: float, digits: int = 4) -> float | None:
    return None if value is None or not math.isfinite(value) else round(float(value), digits)


def _pct(share: float) -> str:
    return f"{share * 100:.0f} %"


# -- the gates, one step each -------------------------------------------------------------------------
def stream_reasons(s: StreamQuality, limits: QualityProfile) -> list[str]:
    """Delivered rate against nominal, drops by cause, the longest gap."""
    reasons = []
    if s.delivered == 0:
        return [f"{s.stream}: no messages ({s.nominal_hz:.4g} Hz nominal)"]
    if s.nominal_hz > 0 and s.delivered_share < limits.min_delivered_share:
        reasons.append(f"{s.stream} {s.delivered_hz:.1f} Hz of {s.nominal_hz:.4g} Hz nominal ({_pct(s.delivered_share)}; "
                       f"limit ≥ {_pct(limits.min_delivered_share)})")
    if s.dropped and s.drop_share > limits.max_drop_share:
        causes = ", ".join(f"{cause} {s.drops.get(cause, 0)}" for cause in DROP_CAUSES)
        reasons.append(f"{s.stream}: {s.dropped} of {s.delivered + s.dropped} frames dropped ({_pct(s.drop_share)}; "
                       f"limit {_pct(limits.max_drop_share)}): {causes}")
    if s.max_gap_s > limits.max_gap_s:
        reasons.append(f"{s.stream}: gap of {s.max_gap_s:.2f} s (limit {limits.max_gap_s:g} s)")
    return reasons


def clock_reasons(c: ClockQuality, limits: QualityProfile) -> list[str]:
    """Fit residual, rejected samples, resets of one device clock."""
    if c.segments == 0:
        return [f"{c.device} clock: never fitted ({c.samples} samples)"]
    reasons = []
    if math.isfinite(c.scale_ms) and c.scale_ms > limits.max_clock_scale_ms:
        reasons.append(f"{c.device} clock: fit residual {c.scale_ms:.2f} ms (limit {limits.max_clock_scale_ms:g} ms)")
    if c.rejected_share > limits.max_clock_rejected_share:
        reasons.append(f"{c.device} clock: {c.rejected} of {c.accepted + c.rejected} samples rejected "
                       f"({_pct(c.rejected_share)}; limit {_pct(limits.max_clock_rejected_share)})")
    if c.resets > limits.max_clock_resets:
        reasons.append(f"{c.device} clock: {c.resets} reset(s), {c.segments} fit segments "
                       f"(limit {limits.max_clock_resets} reset(s))")
    return reasons


def tracking_reasons(t: TrackingQuality, limits: QualityProfile) -> list[str]:
    """Share of frames registered without a re-seed, and RoI size, of one scored person."""
    reasons = []
    if t.tracked_share < limits.min_tracking_share:
        reasons.append(f"person {t.target}: tracked without re-seed in {_pct(t.tracked_share)} of "
                       f"{t.frames_total} frames ({t.reseeds} re-seeds, {t.failed_frames} failed; "
                       f"limit ≥ {_pct(limits.min_tracking_share)})")
    if t.roi_points < limits.min_roi_points:
        reasons.append(f"person {t.target}: RoI of {t.roi_points} points (limit ≥ {limits.min_roi_points})")
    return reasons


def judge(quality: TrialQuality, limits: QualityProfile) -> Verdict:
    """Every gate over everything measured so far: ``degraded`` with the reasons, or ``ok``."""
    reasons = [r for s in quality.streams for r in stream_reasons(s, limits)]
    reasons += [r for c in quality.clocks for r in clock_reasons(c, limits)]
    reasons += [r for t in quality.tracking or [] for r in tracking_reasons(t, limits)]
    return Verdict(DEGRADED if reasons else OK, reasons)


def describe_streams(quality: TrialQuality) -> str:
    """One line of what each stream delivered against nominal, and its drops (the console's and ``rig record``'s)."""
    return ", ".join(f"{s.stream} {s.delivered_hz:.1f}/{s.nominal_hz:.4g} Hz ({s.dropped} dropped)"
                     for s in quality.streams)


def catalog_json(quality: TrialQuality, verdict: Verdict, limits: QualityProfile) -> dict[str, Any]:
    """What the catalog's ``quality`` column and ``inspect --json`` hold: the numbers, the verdict, the limits."""
    return {**quality.to_json(), "status": verdict.status, "reasons": verdict.reasons, "limits": asdict(limits)}


# -- measurements from where they are produced ------------------------------------------------------
def nominal_rates(lidar_fps: float, radar_hz: float) -> dict[str, float]:
    """Nominal rate per stream topic: the depth mode's, the radar's acknowledged one, the base's 20 Hz."""
    return {topics.DEPTH: float(lidar_fps), topics.UWB_BASEBAND: float(radar_hz),
            topics.ROBOT_TELEMETRY: BASE_TELEMETRY_HZ}


def nominal_from_metadata(metadata: dict[str, Any]) -> dict[str, float]:
    """Nominal rates of a recording, from what it says it was recorded with (devices, then the rig profile)."""
    rig = metadata.get("rig") or {}
    devices = metadata.get("devices") or {}
    fps = (rig.get("lidar") or {}).get("fps")
    mode = str((devices.get("l515") or {}).get("mode", ""))
    if "@" in mode and mode.rsplit("@", 1)[1].isdigit():
        fps = int(mode.rsplit("@", 1)[1])
    radar = (devices.get("x4m05") or {}).get("frame_rate_hz") or (rig.get("radar") or {}).get("frame_rate_hz")
    return nominal_rates(fps or LidarProfile().fps, radar or RadarProfile().frame_rate_hz)


def limits_from_metadata(metadata: dict[str, Any]) -> QualityProfile:
    """The ``[quality]`` limits a recording was made under (its ``rig`` metadata), else the defaults."""
    recorded = (metadata.get("rig") or {}).get("quality")
    if not isinstance(recorded, dict):
        return QualityProfile()
    names = {f.name for f in fields(QualityProfile)}
    try:
        return QualityProfile(**{k: v for k, v in recorded.items() if k in names})
    except TypeError:
        return QualityProfile()


def streams_from_counters(messages: dict[str, int], recorder_dropped: dict[str, int], span_ns: dict[str, Any],
                          max_gap_s: dict[str, float], devices: dict[str, Any],
                          nominal: dict[str, float]) -> list[StreamQuality]:
    """Each stream's numbers from the recorder's per-topic counters and the drivers' counters (``/rig/stats``)."""
    spans = {t: v for t, v in span_ns.items() if isinstance(v, (list, tuple)) and len(v) == 2 and None not in v}
    ends = [spans[s.topic][1] for s in STREAMS if s.topic in spans]
    starts = [spans[s.topic][0] for s in STREAMS if s.topic in spans]
    trial_end = max(ends) if ends else None
    out = []
    for spec in STREAMS:
        counters = devices.get(spec.device) or {}
        drops = {"device": int(counters.get(spec.device_drops, 0) or 0) if spec.device_drops else 0,
                 "driver queue": int(counters.get(spec.queue_drops, 0) or 0) if spec.queue_drops else 0,
                 "recorder": int(recorder_dropped.get(spec.topic, 0) or 0)}
        first_last = spans.get(spec.topic)
        if first_last is None or trial_end is None:
            window = (trial_end - min(starts)) / 1e9 if trial_end is not None else 0.0
            out.append(StreamQuality(spec.name, spec.topic, nominal.get(spec.topic, 0.0), 0, window, drops, window))
            continue
        first, last = first_last
        gap = max(float(max_gap_s.get(spec.topic, 0.0) or 0.0), (trial_end - last) / 1e9)
        out.append(StreamQuality(spec.name, spec.topic, nominal.get(spec.topic, 0.0),
                                 int(messages.get(spec.topic, 0)), (trial_end - first) / 1e9, drops, round(gap, 6)))
    return out


def clock_quality(device: str, sync: ClockSync) -> ClockQuality:
    """One clock's fit as the gates see it (an online fit, or one refitted by ``resync``)."""
    segments = sync.segments
    last = segments[-1] if segments else None
    return ClockQuality(device, len(sync.samples), sum(s.n_points for s in segments), sync.rejected, len(segments),
                        last.scale_s * 1e3 if last else math.nan, last.drift_ppm if last else math.nan)


def tracking_from_scores(scores: dict[str, Any] | None) -> list[TrackingQuality] | None:
    """The scored people's tracking numbers as scoring stored them (``tracking``), None if there are none."""
    items = (scores or {}).get("tracking")
    if not isinstance(items, list):
        return None
    names = {f.name for f in fields(TrackingQuality)}
    return [TrackingQuality(**{k: int(v) for k, v in item.items() if k in names}) for item in items]


def measure_session(session: RecordingSession, summary: RecordSummary) -> TrialQuality:
    """A closed recording session's numbers: the recorder's summary, the drivers' counters, the online clock fits."""
    fps = session.l515.driver.config.fps if session.l515 is not None else session.profile.lidar.fps
    radar_hz = getattr(session.x4m05.driver, "frame_rate_hz", None) if session.x4m05 is not None else None
    nominal = nominal_rates(fps, radar_hz or session.profile.radar.frame_rate_hz)
    streams = streams_from_counters(summary.messages, summary.dropped, summary.span_ns, summary.max_gap_s,
                                    summary.devices, nominal)
    clocks = [clock_quality(source.clock.sync.config.device, source.clock.sync)
              for source in (session.l515, session.x4m05, session.robot) if source is not None]
    return TrialQuality(streams, clocks)


__all__ = ["TrialQuality", "StreamQuality", "ClockQuality", "TrackingQuality", "Verdict", "judge", "stream_reasons",
           "clock_reasons", "tracking_reasons", "catalog_json", "describe_streams", "nominal_rates", "nominal_from_metadata",
           "limits_from_metadata", "streams_from_counters", "clock_quality", "tracking_from_scores",
           "measure_session", "STREAMS", "OK", "DEGRADED", "BASE_TELEMETRY_HZ"]

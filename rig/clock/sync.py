"""Online per-device clock model: device timestamps → host monotonic time.

One :class:`ClockSync` per device.  It is fed raw samples in arrival order
(:meth:`ClockSync.add`) and maps device times to host times at any moment
(:meth:`ClockSync.to_host`, vectorised).  Two kinds of evidence:

* ``source="probes"`` (X4M05's ESP32 time request, the robot base's heartbeat
  echo): NTP-style probes grouped into bursts as Lab Streaming Layer does;
  each burst contributes only its smallest-round-trip probe, because the
  offset's error is bounded by half the round trip and the fastest exchange
  is the one least touched by queueing; the burst midpoints get a Huber fit
  over a sliding window (pyxdf's choice).
* ``source="stamps"`` (L515 hardware timestamps, no request channel): host
  receive time against device time along the lower envelope of the delays
  (see :mod:`rig.clock.fit` for why the envelope and not a robust mean fit).

The model is piecewise: a clock reset, reboot or jump starts a new
:class:`Segment` instead of corrupting the fit.  A point is *suspect* when it
misses the current model by more than ``jump_tolerance_s`` (probes 5 ms plus
half its round trip: an asymmetric delay cannot move an NTP offset further
than that, so a min-RTT burst beyond it is proof of a jump; stamps 50 ms).
A stamp that arrives *late* by less than ``max_delay_s`` is a slow transfer,
not a suspect (envelope fits: the envelope lies below it anyway).
Jumps smaller than the tolerance are not detected; for stamps they bend the
envelope (a backward one, up to ``max_delay_s``, is ignored until the window
forgets the old points).  Suspects are
held back; ``confirm_count`` consecutive suspects that agree with each other
start a new segment, anything else drops them (USB stalls and late frames).
Counters that wrap (``wrap_period_s``) are unwrapped against the model's
prediction from host time, so a wrap is never mistaken for a reset.

Everything is a pure function of the sample sequence: :func:`resync` rebuilds
the model of a recording with the same code the online path ran.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

import numpy as np

from rig.clock.fit import LineFit, huber_line_fit, lower_envelope_fit
from rig.clock.samples import (
    ClockSample,
    ProbeSample,
    StampSample,
    check_sample,
    probe_round_trip_s,
    sample_from_dict,
    sample_to_dict,
)
from rig.errors import RigError

log = logging.getLogger(__name__)

SAMPLES_PER_REFIT_ALWAYS = 20
"""A young segment refits on every point until it has this many."""

MIN_HALF_ROUND_TRIP_S = 50e-6
"""Floor of the error bound used for weights, so one lucky probe cannot dominate."""

HISTORY_PER_WINDOW = 8
"""Fits kept per window length, for reading old samples with a centred window."""


@dataclass(frozen=True)
class ClockConfig:
    """How one device's clock is synchronised.  Defaults follow LSL where it has one."""

    device: str
    source: Literal["probes", "stamps"]
    stamp_fit: Literal["envelope", "huber"] = "envelope"
    wrap_period_s: float | None = None  # e.g. ESP32_US_WRAP_S for a uint32 µs counter
    window_s: float = 120.0  # fit window (LSL/pyxdf use tens of seconds to minutes)
    burst_probes: int = 8  # LSL: 8 probes per burst …
    burst_window_s: float = 1.0  # … 64 ms apart; a probe later than this starts a new burst
    max_round_trip_s: float = 0.25  # a burst whose best probe took longer is discarded
    refit_interval_s: float = 1.0  # stamps: refit the envelope at most this often
    min_drift_span_s: float = 10.0  # below this span the drift is held at the prior, only the offset fit (see refit)
    max_drift_ppm: float = 1000.0  # fitted drift is clamped to ± this
    drift_prior_ppm: float = 100.0  # Huber fits: sigma of the drift prior (crystal tolerance)
    jump_threshold_s: float | None = None  # miss that makes a point suspect (probes 5 ms, stamps 50 ms)
    max_delay_s: float = 0.5  # mapped time this far before arrival is implausible
    confirm_count: int | None = None  # suspects needed for a new segment (probes 1, stamps 5)
    fixed_latency_s: float = 0.0  # stamps: known smallest delay, removed from the envelope
    weight_by_round_trip: bool = True  # probes: weight bursts by 1 / (RTT/2)^2

    def __post_init__(self) -> None:
        if self.source not in ("probes", "stamps"):
            raise RigError(f"clock config {self.device}.source: expected 'probes' or 'stamps', got {self.source!r}")
        if self.stamp_fit not in ("envelope", "huber"):
            raise RigError(f"clock config {self.device}.stamp_fit: expected 'envelope' or 'huber', got {self.stamp_fit!r}")
        positive = ("window_s", "burst_window_s", "max_round_trip_s", "refit_interval_s",
                    "max_drift_ppm", "drift_prior_ppm", "jump_threshold_s", "max_delay_s")
        for name in positive:
            value = getattr(self, name)
            if value is None and name == "jump_threshold_s":
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise RigError(f"clock config {self.device}.{name}: must be a positive number, got {value!r}")
        if self.wrap_period_s is not None and not (
            isinstance(self.wrap_period_s, (int, float)) and math.isfinite(self.wrap_period_s) and self.wrap_period_s > 0
        ):
            raise RigError(f"clock config {self.device}.wrap_period_s: must be positive or null, got {self.wrap_period_s!r}")
        if not isinstance(self.device, str) or not self.device:
            raise RigError(f"clock config device: expected a non-empty name, got {self.device!r}")
        if not isinstance(self.burst_probes, int) or self.burst_probes < 1:
            raise RigError(f"clock config {self.device}.burst_probes: must be an integer ≥ 1, got {self.burst_probes!r}")
        if self.confirm_count is not None and (not isinstance(self.confirm_count, int) or self.confirm_count < 1):
            raise RigError(f"clock config {self.device}.confirm_count: must be an integer ≥ 1, got {self.confirm_count!r}")
        if not isinstance(self.weight_by_round_trip, bool):
            raise RigError(f"clock config {self.device}.weight_by_round_trip: expected true/false, got {self.weight_by_round_trip!r}")
        if not (isinstance(self.fixed_latency_s, (int, float)) and math.isfinite(self.fixed_latency_s)):
            raise RigError(f"clock config {self.device}.fixed_latency_s: expected a number, got {self.fixed_latency_s!r}")

    @property
    def jump_tolerance_s(self) -> float:
        """Probes are tight (their own error is bounded by half the round trip, added per
        point); stamps must tolerate the receive delays' tail and USB stalls."""
        if self.jump_threshold_s is not None:
            return self.jump_threshold_s
        return 0.005 if self.source == "probes" else 0.05

    @property
    def suspects_to_confirm(self) -> int:
        """Probes: one min-RTT burst is proof (NTP bound); stamps: 5 agreeing frames."""
        if self.confirm_count is not None:
            return self.confirm_count
        return 1 if self.source == "probes" else 5

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Any, where: str = "config") -> ClockConfig:
        if not isinstance(data, dict):
            raise RigError(f"{where}: expected an object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise RigError(f"{where}.{unknown[0]}: unknown field")
        for required in ("device", "source"):
            if required not in data:
                raise RigError(f"{where}.{required}: missing")
        try:
            return cls(**data)
        except TypeError as exc:  # wrong value types that comparisons reject
            raise RigError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class Segment:
    """One continuous stretch of a device clock and its current fit (a snapshot)."""

    index: int
    reason: Literal["start", "jump"]
    host_start_s: float
    host_end_s: float
    device_start_s: float  # unwrapped within the segment
    device_end_s: float
    n_points: int
    offset_s: float  # host − device at device_start_s, per the fit
    drift_ppm: float  # device clock rate error relative to the host, ppm
    scale_s: float  # the fit's error scale


@dataclass
class SyncRecord:
    """Everything needed to re-synchronise a recording: the config and the raw samples."""

    config: ClockConfig
    samples: list[ClockSample] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"config": self.config.to_dict(), "samples": [sample_to_dict(s) for s in self.samples]}

    @classmethod
    def from_dict(cls, data: Any, where: str = "clock") -> SyncRecord:
        if not isinstance(data, dict):
            raise RigError(f"{where}: expected an object, got {type(data).__name__}")
        if "config" not in data:
            raise RigError(f"{where}.config: missing")
        config = ClockConfig.from_dict(data["config"], f"{where}.config")
        raw = data.get("samples")
        if not isinstance(raw, list):
            raise RigError(f"{where}.samples: expected a list")
        samples = [sample_from_dict(s, f"{where}.samples[{i}]") for i, s in enumerate(raw)]
        return cls(config=config, samples=samples)


class _Window:
    """Points of the last ``window_s`` of host time, in growable numpy columns.

    A deque of tuples would cost a full conversion on every refit; this keeps
    appends O(1) amortised and hands the fit views.
    """

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._data = np.empty((64, 3))  # device, host, half RTT
        self._start = 0
        self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    def append(self, device_s: float, host_s: float, half_round_trip_s: float) -> None:
        if self._end == len(self._data):
            live = self._data[self._start:self._end]
            grown = np.empty((max(64, 2 * len(live)), 3))
            grown[: len(live)] = live
            self._data, self._start, self._end = grown, 0, len(live)
        self._data[self._end] = (device_s, host_s, half_round_trip_s)
        self._end += 1
        horizon = host_s - self.window_s
        while self._start < self._end and self._data[self._start, 1] < horizon:
            self._start += 1

    def columns(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        live = self._data[self._start:self._end]
        return live[:, 0], live[:, 1], live[:, 2]


class _SegmentState:
    """The mutable inside of a segment: its windowed points, its fits and their history."""

    def __init__(self, index: int, reason: Literal["start", "jump"], config: ClockConfig,
                 prior_drift: float) -> None:
        self.index = index
        self.reason: Literal["start", "jump"] = reason
        self.config = config
        self.prior_drift = prior_drift
        self.fit: LineFit | None = None
        self.n_points = 0
        self.host_start_s = math.nan
        self.host_last_s = math.nan
        self.device_start_s = math.nan
        self.device_last_s = math.nan
        self._points = _Window(config.window_s)
        self._last_refit_host_s = -math.inf
        self.refits = 0
        self._history_host_s: list[float] = []  # when each kept fit was made
        self._history: list[LineFit] = []

    def predict_device(self, host_s: float) -> float:
        """Device time expected at a host time: from the fit, else from the last point."""
        if self.fit is not None:
            return float(self.fit.to_device(host_s))
        return self.device_last_s + (host_s - self.host_last_s) / (1.0 + self.prior_drift)

    def add(self, device_s: float, host_s: float, half_round_trip_s: float = 0.0) -> None:
        """Append one point and refit when due."""
        if self.n_points == 0:
            self.host_start_s, self.device_start_s = host_s, device_s
        self.n_points += 1
        self.host_last_s, self.device_last_s = host_s, device_s
        self._points.append(device_s, host_s, half_round_trip_s)
        due = (self.config.source == "probes" or self.n_points <= SAMPLES_PER_REFIT_ALWAYS
               or host_s - self._last_refit_host_s >= self.config.refit_interval_s)
        if due:
            self.refit()

    def refit(self) -> None:
        """Fit the window; hold the drift at the prior while the span is too short to tell.

        Why 10 s: a slope from a few seconds of points is off by their scatter over the span
        (0.3 ms / 1.5 s = 200 ppm), and the newest sample sits half a span from the centre, so
        an online fit at 2–5 s put samples 0.8–1.1 ms off (end-to-end bench); the robust scale of
        a handful of points is too small for the Huber fit's drift prior to catch that. A held
        drift errs by the crystal's own drift over the span instead (30 ppm × 10 s = 0.3 ms).
        """
        if not len(self._points):
            return
        device, host, half_round_trip = self._points.columns()
        max_drift = self.config.max_drift_ppm * 1e-6
        span = float(device.max() - device.min())
        fixed = self.prior_drift if span < self.config.min_drift_span_s else None
        if self.config.source == "probes" or self.config.stamp_fit == "huber":
            self.fit = huber_line_fit(device, host, fixed_drift=fixed, max_drift=max_drift,
                                      prior_weights=self._probe_weights(half_round_trip),
                                      drift_prior=(self.prior_drift, self.config.drift_prior_ppm * 1e-6))
        else:
            self.fit = lower_envelope_fit(device, host, fixed_drift=fixed, max_drift=max_drift)
        self._last_refit_host_s = self.host_last_s
        self.refits += 1
        keep_every = self.config.window_s / HISTORY_PER_WINDOW
        if not self._history or self.host_last_s - self._history_host_s[-1] >= keep_every:
            self._history_host_s.append(self.host_last_s)
            self._history.append(self.fit)

    def fits_for(self, near_host_s: np.ndarray) -> tuple[list[LineFit], np.ndarray]:
        """The fit to read each arrival time with, as (fits, index per element).

        The first kept fit made at least half a window after the arrival has
        that arrival near its window's centre, where a line fit is best;
        arrivals later than any such fit get the newest fit.  Online that is
        always the newest fit; after the fact (``resync``) it makes the
        piecewise-linear model follow drift wander over a long recording.
        """
        assert self.fit is not None
        index = np.searchsorted(self._history_host_s, near_host_s + self.config.window_s / 2.0, side="left")
        return self._history + [self.fit], index

    def _probe_weights(self, half_round_trip_s: np.ndarray) -> np.ndarray | None:
        """Probes: weight by the inverse square of the NTP error bound (half the round trip).

        Stamps carry no per-point bound (None: equal weights).
        """
        if self.config.source != "probes" or not self.config.weight_by_round_trip:
            return None
        bound = np.maximum(half_round_trip_s, MIN_HALF_ROUND_TRIP_S)
        return 1.0 / (bound * bound)

    def snapshot(self) -> Segment:
        fit = self.fit
        offset = float(fit.to_host(self.device_start_s) - self.device_start_s) if fit else math.nan
        drift_ppm = (1.0 / fit.slope - 1.0) * 1e6 if fit else math.nan
        return Segment(
            index=self.index, reason=self.reason,
            host_start_s=self.host_start_s, host_end_s=self.host_last_s,
            device_start_s=self.device_start_s, device_end_s=self.device_last_s,
            n_points=self.n_points, offset_s=offset, drift_ppm=drift_ppm,
            scale_s=fit.scale_s if fit else math.nan,
        )


@dataclass(frozen=True)
class _Point:
    """One fit point before it is accepted: raw device time, host time, its own tolerance."""

    device_raw_s: float
    host_s: float
    half_round_trip_s: float


class ClockSync:
    """The online clock model of one device; see the module docstring."""

    def __init__(self, config: ClockConfig) -> None:
        self.config = config
        self.samples: list[ClockSample] = []
        self.rejected = 0  # samples or bursts dropped as implausible
        self._segments: list[_SegmentState] = []
        self._suspects: list[_Point] = []
        self._burst: list[ProbeSample] = []

    # ----------------------------------------------------------------- input
    def add(self, sample: ClockSample) -> None:
        """Feed one raw sample (in arrival order); it is also kept for the record."""
        where = f"{self.config.device} sample {len(self.samples)}"
        check_sample(sample, where)
        expected = ProbeSample if self.config.source == "probes" else StampSample
        if not isinstance(sample, expected):
            raise RigError(f"{where}: a {self.config.source} clock got a {sample.kind} sample")
        self.samples.append(sample)
        if isinstance(sample, StampSample):
            self._offer(_Point(sample.device_s, sample.host_receive_s, 0.0))
            return
        if self._burst and (len(self._burst) >= self.config.burst_probes
                            or sample.host_send_s - self._burst[0].host_send_s > self.config.burst_window_s):
            self._close_burst()
        self._burst.append(sample)
        if len(self._burst) >= self.config.burst_probes:
            self._close_burst()

    def flush(self) -> None:
        """Close an open probe burst and refit, so the model reflects every sample."""
        if self._burst:
            self._close_burst()
        if self._segments:
            self._segments[-1].refit()

    def record(self) -> SyncRecord:
        """The config and raw samples, for the recording (``resync`` input)."""
        return SyncRecord(config=self.config, samples=list(self.samples))

    def _close_burst(self) -> None:
        """Reduce a burst to its smallest-round-trip probe and offer its midpoint."""
        burst, self._burst = self._burst, []
        best: tuple[float, ProbeSample, float] | None = None
        for probe in burst:
            turnaround = self._device_span(probe.device_receive_s, probe.device_send_s)
            rtt = probe_round_trip_s(probe, probe.device_receive_s + turnaround)
            if rtt < 0 or rtt > self.config.max_round_trip_s:
                continue
            if best is None or rtt < best[0]:
                best = (rtt, probe, turnaround)
        if best is None:
            self.rejected += 1
            log.debug("%s: burst of %d probes discarded (no plausible round trip)", self.config.device, len(burst))
            return
        rtt, probe, turnaround = best
        host_mid = (probe.host_send_s + probe.host_receive_s) / 2.0
        self._offer(_Point(probe.device_receive_s + turnaround / 2.0, host_mid, rtt / 2.0))

    def _device_span(self, earlier_s: float, later_s: float) -> float:
        """later − earlier on the device counter, across a wrap if it has one."""
        span = later_s - earlier_s
        if self.config.wrap_period_s is not None:
            span %= self.config.wrap_period_s
        return span

    # ------------------------------------------------------- jump detection
    def _offer(self, point: _Point) -> None:
        """Accept a point into the current segment, hold it as suspect, or start a segment."""
        if not self._segments:
            self._start_segment([point], "start")
            return
        seg = self._segments[-1]
        device = self._unwrap(seg, point.device_raw_s, point.host_s)
        if seg.fit is not None:
            miss = point.host_s - float(seg.fit.to_host(device))
        else:
            miss = point.host_s - seg.host_last_s - (device - seg.device_last_s) * (1.0 + seg.prior_drift)
        if abs(miss) <= self.config.jump_tolerance_s + point.half_round_trip_s or self._late_stamp(miss):
            if self._suspects:
                self.rejected += len(self._suspects)
                self._suspects = []
            seg.add(device, point.host_s, point.half_round_trip_s)
            return
        self._suspects.append(point)
        self._confirm_jump()

    def _late_stamp(self, miss_s: float) -> bool:
        """A stamp arriving later than the model expects, by less than ``max_delay_s``: a slow
        transfer (a loaded host, a USB hiccup), never evidence of a jump. A run of such frames
        agreeing with each other is a backlog, and starting a segment on it put the clock a
        backlog late until the next "jump" back (the L515's spurious resets). The envelope lies
        below it, so accepting it costs nothing; a backward clock step smaller than ``max_delay_s``
        goes undetected, as for any one-way stamp."""
        return self.config.source == "stamps" and self.config.stamp_fit == "envelope" and (
            0.0 < miss_s <= self.config.max_delay_s)

    def _confirm_jump(self) -> None:
        """Start a segment when the newest suspects agree with each other; else age them out."""
        needed = self.config.suspects_to_confirm
        if len(self._suspects) < needed:
            return
        recent = self._suspects[-needed:]
        offsets = [p.host_s - p.device_raw_s for p in recent]
        if self.config.wrap_period_s is not None:  # a wrap among the suspects shifts them by W
            w = self.config.wrap_period_s
            offsets = [(o - offsets[0] + w / 2) % w - w / 2 + offsets[0] for o in offsets]
        if max(offsets) - min(offsets) <= self.config.jump_tolerance_s / 2 + max(p.half_round_trip_s for p in recent):
            self.rejected += len(self._suspects) - needed
            self._suspects = []
            log.info("%s: clock jump detected, starting segment %d", self.config.device, len(self._segments))
            self._start_segment(recent, "jump")
        else:
            self._suspects.pop(0)
            self.rejected += 1

    def _start_segment(self, points: list[_Point], reason: Literal["start", "jump"]) -> None:
        previous = self._segments[-1] if self._segments else None
        prior = previous.fit.drift if previous is not None and previous.fit is not None else 0.0
        seg = _SegmentState(len(self._segments), reason, self.config, prior)
        self._segments.append(seg)
        for i, p in enumerate(points):
            device = p.device_raw_s if i == 0 else self._unwrap(seg, p.device_raw_s, p.host_s)
            seg.add(device, p.host_s, p.half_round_trip_s)

    def _unwrap(self, seg: _SegmentState, device_raw_s: float, host_s: float) -> float:
        """The raw counter value plus the whole number of wraps nearest the model's prediction."""
        w = self.config.wrap_period_s
        if w is None:
            return device_raw_s
        predicted = seg.predict_device(host_s)
        return device_raw_s + round((predicted - device_raw_s) / w) * w

    # ---------------------------------------------------------------- output
    @property
    def segments(self) -> list[Segment]:
        """Snapshots of every segment so far, oldest first."""
        return [s.snapshot() for s in self._segments]

    @property
    def synchronised(self) -> bool:
        return bool(self._segments) and self._segments[-1].fit is not None

    def to_host(self, device_s: np.ndarray | float, near_host_s: np.ndarray | float | None = None) -> np.ndarray:
        """Map device timestamps (raw, possibly wrapped) to host seconds; NaN where it cannot.

        Without ``near_host_s`` every time is read in the current segment.  With
        it (the sample's arrival time, as a recording has), each time is read in
        the segment its arrival falls in, or a neighbour where that one maps
        it implausibly (arrival before the event, or ``max_delay_s`` after);
        samples no segment explains (e.g. while a jump awaits confirmation)
        come back NaN rather than wrong.
        """
        return self._map(device_s, near_host_s)[0]

    def uncertainty_s(self, device_s: np.ndarray | float, near_host_s: np.ndarray | float | None = None) -> np.ndarray:
        """One-sigma error of :meth:`to_host` from the fit (NaN where unmapped)."""
        return self._map(device_s, near_host_s)[1]

    def _map(self, device_s: np.ndarray | float, near_host_s: np.ndarray | float | None) -> tuple[np.ndarray, np.ndarray]:
        raw_in = np.asarray(device_s, dtype=np.float64)
        mapped, sigma = self._map_flat(raw_in.reshape(-1), near_host_s, raw_in.shape)
        return mapped.reshape(raw_in.shape), sigma.reshape(raw_in.shape)

    def _map_flat(self, raw: np.ndarray, near_host_s: np.ndarray | float | None,
                  shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_map` on a flat array; ``near_host_s`` broadcasts to ``shape``."""
        mapped = np.full(raw.shape, np.nan)
        sigma = np.full(raw.shape, np.nan)
        fitted = [s for s in self._segments if s.fit is not None]
        if not fitted:
            return mapped, sigma
        if near_host_s is None:
            seg = fitted[-1]
            fit: LineFit = seg.fit  # type: ignore[assignment]
            device = self._unwrap_array(raw, np.full(raw.shape, seg.device_last_s))
            return fit.to_host(device) - self._latency_s, fit.uncertainty_s(device)
        near = np.broadcast_to(np.asarray(near_host_s, dtype=np.float64), shape).reshape(-1)
        starts = np.array([s.host_start_s for s in fitted])
        home = np.searchsorted(starts, near, side="right") - 1
        for shift in (0, 1, -1):  # the arrival's segment first, then its neighbours
            todo = np.isnan(mapped)
            if not todo.any():
                break
            candidate = home + shift
            for k in _distinct(candidate[todo]):
                if 0 <= k < len(fitted):
                    sel = np.flatnonzero(todo & (candidate == k))
                    self._map_in_segment(fitted[k], raw, near, sel, mapped, sigma)
        return mapped, sigma

    @property
    def _latency_s(self) -> float:
        return self.config.fixed_latency_s if self.config.source == "stamps" else 0.0

    def _map_in_segment(self, seg: _SegmentState, raw: np.ndarray, near: np.ndarray, sel: np.ndarray,
                        mapped: np.ndarray, sigma: np.ndarray) -> None:
        """Fill ``mapped``/``sigma`` at ``sel`` where this segment explains the arrival."""
        fits, which = seg.fits_for(near[sel])
        for j in _distinct(which):
            part = sel[which == j]
            fit = fits[j]
            device = self._unwrap_array(raw[part], fit.to_device(near[part]))
            host = fit.to_host(device) - self._latency_s
            lag = near[part] - host
            ok = (lag >= -self.config.jump_tolerance_s) & (lag <= self.config.max_delay_s)
            mapped[part[ok]] = host[ok]
            sigma[part[ok]] = fit.uncertainty_s(device[ok])

    def _unwrap_array(self, raw: np.ndarray, reference: np.ndarray) -> np.ndarray:
        w = self.config.wrap_period_s
        if w is None:
            return raw
        return raw + np.round((reference - raw) / w) * w


def _distinct(values: np.ndarray) -> list[int]:
    """Sorted distinct ints; a set beats np.unique on the one-element arrays of online use."""
    return sorted(set(values.tolist())) if values.size < 256 else np.unique(values).tolist()


def resync(record: SyncRecord | dict[str, Any]) -> ClockSync:
    """Rebuild a device's clock model from its recorded samples (pure; the online code path)."""
    if not isinstance(record, SyncRecord):
        record = SyncRecord.from_dict(record)
    sync = ClockSync(record.config)
    for sample in record.samples:
        sync.add(sample)
    sync.flush()
    return sync


def resync_all(records: Iterable[SyncRecord | dict[str, Any]]) -> dict[str, ClockSync]:
    """Resync several devices, keyed by their config's device name."""
    result: dict[str, ClockSync] = {}
    for record in records:
        sync = resync(record)
        result[sync.config.device] = sync
    return result

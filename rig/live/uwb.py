"""The radar's live analysis: a rolling buffer of baseband frames through :mod:`pipeline.uwb`'s steps.

The X4M05 reader appends every frame it writes to a bounded deque (an O(1) append, never a wait); every
``uwb_period_s`` a thread re-runs the radar chain over the last ``window_s`` — resample, clutter removal,
band energy, bin selection, circle-centred phase, band-pass — and writes per reflector (nearest first):

* ``/live/uwb<N>/respiration``: the band-passed displacement, the samples new since the last pass, each on
  its own sample time;
* ``/live/uwb<N>/rate``: breaths per minute over the window, once ``min_rate_s`` of frames exist.

Before the 20 s that :func:`pipeline.uwb.respiration_from_baseband` asks for, the steps are run one by one
from ``min_waveform_s`` on, so the operator sees the radar working within seconds.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline import respiration, uwb
from rig.errors import RigError
from rig.format import schemas, topics
from rig.live.config import LiveConfig
from rig.live.priority import lower_this_thread
from rig.live.sink import LiveSink

log = logging.getLogger(__name__)

MAX_FRAME_RATE_HZ = 40.0
"""Bounds the buffer: the X4M05's fastest acknowledged rate is 34 Hz."""


@dataclass
class ReflectorLive:
    """One radar reflector (a person) as the live view keeps it."""

    index: int
    range_m: float = float("nan")
    rate_bpm: float | None = None
    rate_stamp_ns: int = 0
    last_sample_ns: int = 0
    rates: list[tuple[int, float]] = field(default_factory=list)


class LiveUwb:
    """The radar's live waveform and rate per reflector (see the module docstring)."""

    def __init__(self, sink: LiveSink, config: LiveConfig = LiveConfig(), people: int = 1,
                 uwb_config: uwb.UwbConfig | None = None) -> None:
        self.sink = sink
        self.config = config
        self.uwb = uwb_config or uwb.UwbConfig(people=people)
        self.buffer: deque[Any] = deque(maxlen=int(config.window_s * MAX_FRAME_RATE_HZ))
        self.reflectors: list[ReflectorLive] = [ReflectorLive(k) for k in range(self.uwb.people)]
        self.passes = 0
        self.errors = 0
        self.last_error: str | None = None
        self._origin_ns: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._buffer_lock = threading.Lock()

    def offer(self, tapped: Any) -> None:
        """The X4M05 reader's tap: an append to a bounded deque (the oldest frame falls out)."""
        with self._buffer_lock:
            self.buffer.append(tapped)

    def start(self) -> "LiveUwb":
        self._thread = threading.Thread(target=self._run, name="live-uwb", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        lower_this_thread(self.config.nice)
        while not self._stop.wait(self.config.uwb_period_s):
            try:
                self.update()
            except RigError as exc:  # frames that cannot be analysed yet (geometry changed, too few): next pass
                self.last_error = str(exc)
            except Exception:  # noqa: BLE001 - the live view must not end the recording
                self.errors += 1
                log.exception("live UWB analysis failed")

    def update(self) -> bool:
        """One pass over the window; False while there is too little signal (callable without the thread)."""
        with self._buffer_lock:
            frames = list(self.buffer)
        if len(frames) < 2:
            return False
        last = frames[-1]
        frames = [f for f in frames if f.stamp_ns >= last.stamp_ns - self.config.window_s * 1e9
                  and f.baseband.shape == last.baseband.shape and f.range_offset_m == last.range_offset_m]
        stamps = np.array([f.stamp_ns for f in frames], np.int64)
        keep = np.concatenate([[True], np.diff(stamps) > 0])  # the chain wants strictly increasing times
        frames = [f for f, k in zip(frames, keep) if k]
        if self._origin_ns is None:
            self._origin_ns = int(stamps[0])
        times = (stamps[keep] - self._origin_ns) * 1e-9
        if len(times) < 2 or times[-1] - times[0] < self.config.min_waveform_s:
            return False
        baseband = np.stack([f.baseband for f in frames]).astype(np.complex64)
        range_m = last.range_offset_m + last.bin_length_m * np.arange(baseband.shape[1])
        grid, uniform, rate_hz = uwb.resample_uniform(times, baseband)
        energy = uwb.respiration_band_energy(uwb.remove_clutter(uniform), rate_hz, self.uwb.band_hz)
        span = float(grid[-1] - grid[0])
        for reflector, index in zip(self.reflectors, uwb.select_bins(energy, range_m, self.uwb)):
            raw = uwb.displacement_at_bin(uniform, index, last.carrier_hz)
            filtered = uwb.bandpass(raw, rate_hz, self.uwb.band_hz, self.uwb.filter_order)
            self._publish(reflector, grid, filtered, float(range_m[index]), rate_hz, span)
        self.passes += 1
        return True

    def _publish(self, reflector: ReflectorLive, grid: np.ndarray, filtered: np.ndarray, range_m: float,
                 rate_hz: float, span_s: float) -> None:
        assert self._origin_ns is not None
        stamps = self._origin_ns + np.round(grid * 1e9).astype(np.int64)
        n = reflector.index
        reflector.range_m = range_m
        # New samples only; the first pass starts one period back, not at the window's start (a back-filled
        # second would reach the writer "late", and the operator never saw it live).
        since = reflector.last_sample_ns or int(stamps[-1] - self.config.uwb_period_s * 1e9)
        # Each pass's grid starts at its window's first frame: half a period past the last sample written
        # keeps the written samples one per frame period where two passes' grids interleave.
        fresh = stamps > since + 0.5e9 / rate_hz
        for stamp, value in zip(stamps[fresh], filtered[fresh]):
            self.sink.json(topics.live_uwb(n, "respiration"), int(stamp),
                           {"displacement_mm": round(float(value) * 1e3, 4), "range_m": round(range_m, 4)},
                           schemas.LIVE_UWB_RESPIRATION)
        reflector.last_sample_ns = int(stamps[-1])
        if span_s >= self.config.min_rate_s:
            bpm = respiration.best_rate_bpm(filtered, rate_hz, self.uwb.band_hz)
            if np.isfinite(bpm):
                with self._lock:
                    reflector.rate_bpm, reflector.rate_stamp_ns = float(bpm), int(stamps[-1])
                    reflector.rates.append((int(stamps[-1]), float(bpm)))
                self.sink.json(topics.live_uwb(n, "rate"), int(stamps[-1]),
                               {"rate_bpm": round(float(bpm), 3), "window_s": round(span_s, 3),
                                "range_m": round(range_m, 4)}, schemas.LIVE_RATE)

    def snapshot(self) -> list[ReflectorLive]:
        with self._lock:
            return [ReflectorLive(r.index, r.range_m, r.rate_bpm, r.rate_stamp_ns, r.last_sample_ns)
                    for r in self.reflectors]


__all__ = ["LiveUwb", "ReflectorLive"]

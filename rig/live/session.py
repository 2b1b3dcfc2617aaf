"""The live analysis of one recording session: both analysers, their taps on the readers, the status.

Attached by :class:`rig.record.session.RecordingSession` before the streams start; it writes through
the recorder's own ``live`` queue, and the readers only ever offer into a mailbox or a ring buffer, so
nothing here can block or slow the recording (it skips frames instead, and counts them).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from rig.live.analysis import LiveLidar
from rig.live.config import LiveConfig
from rig.live.sink import LiveSink, RecorderSink
from rig.live.status import LiveStatus, live_status
from rig.live.uwb import LiveUwb


class LiveAnalysis:
    """LiDAR and radar live analysis beside one recorder (see the module docstring)."""

    def __init__(self, recorder: Any, names: Sequence[str], margin_bpm: float, lost_after_s: float,
                 radar_position_m: Sequence[float] | None = None, config: LiveConfig = LiveConfig(),
                 segmenter: Any = None, sink: LiveSink | None = None) -> None:
        self.sink = sink or RecorderSink(recorder)
        self.names = tuple(names)
        self.margin_bpm = margin_bpm
        self.lost_after_s = lost_after_s
        self.radar_position = None if radar_position_m is None else np.asarray(radar_position_m, float)
        self.lidar = LiveLidar(self.sink, config, segmenter=segmenter)
        self.uwb = LiveUwb(self.sink, config, people=max(len(self.names), 1))
        self._started = False

    @classmethod
    def for_profile(cls, recorder: Any, profile: Any, names: Sequence[str], **kwargs: Any) -> "LiveAnalysis":
        """With the rig profile's ``[live]`` margins and the radar's position from ``[geometry]``."""
        return cls(recorder, names, profile.live.rate_margin_bpm, profile.live.lost_after_s,
                   profile.geometry.radar_position_m, **kwargs)

    def attach(self, l515: Any, x4m05: Any) -> None:
        """Tap the readers (before they start): each frame they write is offered here too."""
        if l515 is not None:
            l515.tap = self.lidar.offer
        if x4m05 is not None:
            x4m05.tap = self.uwb.offer

    def start(self) -> "LiveAnalysis":
        self.lidar.start()
        self.uwb.start()
        self._started = True
        return self

    def stop(self) -> None:
        if self._started:
            self._started = False
            self.lidar.stop()
            self.uwb.stop()

    def status(self) -> LiveStatus:
        return live_status(self.lidar, self.uwb, self.names, self.margin_bpm, self.lost_after_s, self.sink.now_ns(),
                           self.radar_position)

    def counts(self) -> dict[str, Any]:
        """Cheap counters for every ``/rig/stats`` message."""
        box = self.lidar.mailbox
        return {"frames_offered": box.offered, "frames_analysed": self.lidar.frames, "frames_skipped": box.skipped,
                "errors": self.lidar.errors + self.uwb.errors, "uwb_passes": self.uwb.passes}

    def summary(self) -> dict[str, Any]:
        """Counts and latencies (the benchmark's numbers)."""
        latencies = np.asarray(self.lidar.latencies_ms, float)
        waits = np.asarray(self.lidar.waits_ms, float)
        box = self.lidar.mailbox
        return {"frames_offered": box.offered, "frames_analysed": self.lidar.frames, "frames_skipped": box.skipped,
                "errors": self.lidar.errors + self.uwb.errors, "latency_samples": int(latencies.size),
                "latency_ms_median": float(np.median(latencies)) if latencies.size else None,
                "latency_ms_p99": float(np.percentile(latencies, 99)) if latencies.size else None,
                "wait_ms_median": float(np.median(waits)) if waits.size else None,
                "uwb_passes": self.uwb.passes}


__all__ = ["LiveAnalysis"]

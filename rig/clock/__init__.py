"""Clock synchronisation: every device timestamp onto the host's monotonic timeline.

``ClockSync(ClockConfig(...))`` per device, fed ``ProbeSample``/``StampSample``
in arrival order; ``to_host`` maps device times (vectorised); ``segments``
lists the clock's continuous stretches; ``record()``/``resync()`` rebuild the
model from a recording.  The benchmark lives in :mod:`rig.clock.bench`
(imported lazily: it pulls in the simulators and rich).
"""

from rig.clock.fit import LineFit, huber_line_fit, lower_envelope_fit
from rig.clock.samples import (
    ESP32_US_WRAP_S,
    ClockSample,
    ProbeSample,
    StampSample,
    probe_offset_s,
    probe_round_trip_s,
)
from rig.clock.sync import ClockConfig, ClockSync, Segment, SyncRecord, resync, resync_all

__all__ = [
    "ESP32_US_WRAP_S",
    "ClockConfig",
    "ClockSample",
    "ClockSync",
    "LineFit",
    "ProbeSample",
    "Segment",
    "StampSample",
    "SyncRecord",
    "huber_line_fit",
    "lower_envelope_fit",
    "probe_offset_s",
    "probe_round_trip_s",
    "resync",
    "resync_all",
]

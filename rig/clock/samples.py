"""The raw evidence a clock model is built from, as plain serialisable dataclasses.

A recording stores these (``SyncRecord.to_dict()``) next to the data so that
``resync`` can rebuild the clock model afterwards with the very code the online
path ran.  Device times are the device's own counter in seconds *as received*
(still wrapped, if the counter wraps); host times are the host's monotonic
clock in seconds.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

from rig.errors import RigError

ESP32_US_WRAP_S = 2**32 * 1e-6
"""The ESP32's 32-bit microsecond counter wraps every 4294.967296 s (71.6 min)."""


@dataclass(frozen=True)
class ProbeSample:
    """One NTP-style time request: host send, device receive, device reply, host receive.

    Devices that echo with a single timestamp (the robot base's heartbeat)
    give ``device_receive_s == device_send_s``.
    """

    host_send_s: float  # t0
    device_receive_s: float  # t1
    device_send_s: float  # t2
    host_receive_s: float  # t3
    kind: Literal["probe"] = "probe"


@dataclass(frozen=True)
class StampSample:
    """One hardware-timestamped sample of a stream and the host time it arrived."""

    device_s: float
    host_receive_s: float
    kind: Literal["stamp"] = "stamp"


ClockSample = ProbeSample | StampSample

_SAMPLE_TYPES: dict[str, type[ProbeSample] | type[StampSample]] = {
    "probe": ProbeSample,
    "stamp": StampSample,
}


def probe_offset_s(probe: ProbeSample, device_send_s: float | None = None) -> float:
    """NTP offset (device − host): ((t1 − t0) + (t2 − t3)) / 2.

    ``device_send_s`` may pass an unwrapped t2.
    """
    t2 = probe.device_send_s if device_send_s is None else device_send_s
    return ((probe.device_receive_s - probe.host_send_s) + (t2 - probe.host_receive_s)) / 2.0


def probe_round_trip_s(probe: ProbeSample, device_send_s: float | None = None) -> float:
    """NTP round-trip delay: (t3 − t0) − (t2 − t1), the bound on the offset's error ×2."""
    t2 = probe.device_send_s if device_send_s is None else device_send_s
    return (probe.host_receive_s - probe.host_send_s) - (t2 - probe.device_receive_s)


def sample_to_dict(sample: ClockSample) -> dict[str, Any]:
    """A JSON-ready dict with a ``kind`` tag."""
    return asdict(sample)


def sample_from_dict(data: Any, where: str = "sample") -> ClockSample:
    """Parse one sample dict, naming ``where`` and the field on bad input."""
    if not isinstance(data, dict):
        raise RigError(f"{where}: expected an object, got {type(data).__name__}")
    kind = data.get("kind")
    cls = _SAMPLE_TYPES.get(kind)  # type: ignore[arg-type]
    if cls is None:
        raise RigError(f"{where}.kind: expected 'probe' or 'stamp', got {kind!r}")
    values: dict[str, float] = {}
    for f in fields(cls):
        if f.name == "kind":
            continue
        if f.name not in data:
            raise RigError(f"{where}.{f.name}: missing")
        values[f.name] = _finite_float(data[f.name], f"{where}.{f.name}")
    return cls(**values)  # type: ignore[arg-type]


def _finite_float(value: Any, where: str) -> float:
    """A finite float or a RigError naming the field."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RigError(f"{where}: expected a number, got {value!r}")
    result = float(value)
    if not math.isfinite(result):
        raise RigError(f"{where}: not finite ({value!r})")
    return result


def check_sample(sample: ClockSample, where: str = "sample") -> None:
    """Reject non-finite fields and probes whose host reply precedes the request."""
    for f in fields(sample):
        if f.name != "kind":
            _finite_float(getattr(sample, f.name), f"{where}.{f.name}")
    if isinstance(sample, ProbeSample) and sample.host_receive_s < sample.host_send_s:
        raise RigError(
            f"{where}.host_receive_s: {sample.host_receive_s!r} precedes host_send_s "
            f"{sample.host_send_s!r}"
        )

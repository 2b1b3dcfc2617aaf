"""Every topic of a rig recording, and which device's clock stamps it (docs/recording-format.md).

Writers and readers use these names; none spells a topic itself.
"""

from __future__ import annotations

# The LiDAR (L515, simulator, importers).
DEPTH = "/lidar/depth"
CALIBRATION = "/lidar/calibration"
COLOR = "/lidar/color"
CONFIDENCE = "/lidar/confidence"
"""Stray Scanner per-pixel confidence."""
IMU = "/imu"
"""Stray Scanner IMU."""
TF = "/tf"

# Simulator ground truth.
TRUTH = "/sim/truth"
INSTANCES = "/sim/instances"
SIM_CAPTURE = "/sim/capture"
"""Simulation only: each recorded device message's true capture time (log_time), keyed by the
message's topic and ``publish_time`` (its device stamp)."""

# The UWB radar (X4M05) and the robot base.
UWB_BASEBAND = "/uwb/baseband"
UWB_RESPIRATION_LEGACY = "/uwb/respiration"
"""An online radar rate the recorder wrote until nothing read it; old files still carry it (resync re-times it)."""
ROBOT_TELEMETRY = "/robot/telemetry"
ROBOT_COMMAND = "/robot/command"

# The recorder's own channels.
STATS = "/rig/stats"
EVENTS = "/rig/events"

_CLOCK_PREFIX = "/clock/"
_PIPELINE_PREFIX = "/pipeline/target"
_UWB_OUTPUT_PREFIX = "/pipeline/uwb"
_LIVE_TARGET_PREFIX = "/live/target"
_LIVE_UWB_PREFIX = "/live/uwb"
LIVE_TARGET_STREAMS: tuple[str, ...] = ("translation", "respiration", "rate", "roi", "points")
"""What the live analysis writes per LiDAR target (``/live/target<N>/<stream>``)."""
LIVE_UWB_STREAMS: tuple[str, ...] = ("respiration", "rate")
"""What the live analysis writes per radar reflector (``/live/uwb<N>/<stream>``)."""


def clock(device: str) -> str:
    """``/clock/<device>``: the raw clock-sync samples of one device."""
    return _CLOCK_PREFIX + device


def clock_device(topic: str) -> str | None:
    """The device of a ``/clock/<device>`` topic, None for any other topic."""
    return topic[len(_CLOCK_PREFIX):] if topic.startswith(_CLOCK_PREFIX) else None


def pipeline_output(target: int, stream: str) -> str:
    """``/pipeline/target<N>/<stream>`` (``translation``, ``respiration``, ``rate``) of pipeline outputs."""
    return f"{_PIPELINE_PREFIX}{target}/{stream}"


def uwb_output(reflector: int, stream: str) -> str:
    """``/pipeline/uwb<N>/<stream>`` (``respiration``, ``rate``): the radar reference as scored, in pipeline outputs."""
    return f"{_UWB_OUTPUT_PREFIX}{reflector}/{stream}"


def live_target(target: int, stream: str) -> str:
    """``/live/target<N>/<stream>`` (one of :data:`LIVE_TARGET_STREAMS`): the live analysis during the trial.

    Written beside the raw streams while recording, marked live (channel metadata ``live=true``); the
    offline analysis after the trial (``/pipeline/…``) stays the one that is scored."""
    if stream not in LIVE_TARGET_STREAMS:
        raise ValueError(f"live target stream {stream!r}: not one of {', '.join(LIVE_TARGET_STREAMS)}")
    return f"{_LIVE_TARGET_PREFIX}{target}/{stream}"


def live_uwb(reflector: int, stream: str) -> str:
    """``/live/uwb<N>/<stream>`` (one of :data:`LIVE_UWB_STREAMS`): the radar's live waveform and rate."""
    if stream not in LIVE_UWB_STREAMS:
        raise ValueError(f"live UWB stream {stream!r}: not one of {', '.join(LIVE_UWB_STREAMS)}")
    return f"{_LIVE_UWB_PREFIX}{reflector}/{stream}"


def is_live(topic: str) -> bool:
    """A topic of the live analysis (not a device stream, not scored)."""
    return topic.startswith((_LIVE_TARGET_PREFIX, _LIVE_UWB_PREFIX))


DEVICE_STAMPED: dict[str, str] = {
    DEPTH: "l515",
    COLOR: "l515",
    UWB_BASEBAND: "x4m05",
    UWB_RESPIRATION_LEGACY: "x4m05",
    ROBOT_TELEMETRY: "robot_base",
}
"""Topics whose ``publish_time`` is the device's own clock, by device (what ``resync`` re-times)."""

FOLLOWERS: dict[str, str] = {CALIBRATION: "l515", TF: "robot_base"}
"""Topics written with the same stamp as a device-stamped message, which they follow."""

CAPTURE_TRUTH_TOPICS: tuple[str, ...] = (DEPTH, UWB_BASEBAND, ROBOT_TELEMETRY)
"""The device-stamped topics a simulated recording has ``/sim/capture`` truth for (one per message)."""

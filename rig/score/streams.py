"""Reading the streams that scoring compares from a recording: the radar frames and the depth frames' times.

The UWB frames are protobuf ``lidar_rig.UwbBasebandFrame`` (:mod:`rig.format.messages`), as the
recorder and the UWB simulator write them. Files from before the simulator wrote protobuf carry
JSON frames; they are refused with a one-line error naming the file and topic.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig import recording
from rig.errors import RigError
from rig.format import topics
from rig.format.messages import UwbBasebandFrame

UWB_FRAME_NAME = UwbBasebandFrame.DESCRIPTOR.full_name


@dataclass
class UwbStream:
    """The radar frames of one recording, ready for :mod:`pipeline.uwb`."""

    log_time_ns: np.ndarray
    """int64 capture times on the synchronised host timeline."""
    baseband: np.ndarray
    """(frames, bins) complex64."""
    range_m: np.ndarray
    carrier_hz: float
    device_time_us: np.ndarray


def _decode_uwb_frame(message: Any, where: str) -> tuple[np.ndarray, float, float, float, int]:
    """(iq, range_offset_m, bin_length_m, carrier_hz, device_time_us) of one frame; RigError naming the field."""
    i, q = np.asarray(message.i, np.float32), np.asarray(message.q, np.float32)
    if i.size == 0 or i.size != q.size:
        raise RigError(f"{where}: field 'i' has {i.size} values and 'q' {q.size}; expected the same, > 0")
    values = [float(getattr(message, name)) for name in ("range_offset_m", "bin_length_m", "carrier_hz")]
    for name, value in zip(("range_offset_m", "bin_length_m", "carrier_hz"), values):
        if not np.isfinite(value):
            raise RigError(f"{where}: field {name!r} is {value!r}, expected a number")
    if values[1] <= 0 or values[2] <= 0:
        raise RigError(f"{where}: fields 'bin_length_m' and 'carrier_hz' must be > 0")
    return (i + 1j * q).astype(np.complex64), values[0], values[1], values[2], int(message.device_time_us)


def _check_encoding(path: Path, schema: Any, channel: Any) -> None:
    """Only protobuf frames are read: JSON ones came from the UWB simulator before it wrote the recorder's message."""
    name = schema.name if schema is not None else ""
    if channel.message_encoding != "protobuf" or name != UWB_FRAME_NAME:
        raise RigError(f"{path}: {channel.topic} is {channel.message_encoding} {name!r}, not protobuf {UWB_FRAME_NAME} "
                       "(JSON UWB from an older simulator is no longer read; re-add it with the current rig)")


def read_uwb_stream(path: Path) -> UwbStream:
    """All ``/uwb/baseband`` frames in log-time order; one-line RigError if there are none or one is bad."""
    info = recording.read_info(path)
    if not info.topics.get(topics.UWB_BASEBAND):
        raise RigError(f"{path}: no UWB frames (topic {topics.UWB_BASEBAND} missing or empty): nothing to score the LiDAR against")
    times: list[int] = []
    frames: list[np.ndarray] = []
    device_us: list[int] = []
    geometry: tuple[float, float, float] | None = None
    try:
        for schema, channel, message, decoded in recording.iter_checked_messages(path, [topics.UWB_BASEBAND],
                                                                                 decode=True):
            if not frames:
                _check_encoding(path, schema, channel)
            where = f"{path}: {topics.UWB_BASEBAND} frame {len(frames)}"
            iq, offset, bin_length, carrier, dev = _decode_uwb_frame(decoded, where)
            if geometry is None:
                geometry = (offset, bin_length, carrier)
            elif not np.allclose(geometry, (offset, bin_length, carrier)) or iq.size != frames[0].size:
                raise RigError(f"{where}: frame area or carrier changed mid-recording "
                               f"({frames[0].size} bins from {geometry[0]:.3f} m before, {iq.size} from {offset:.3f} m now)")
            times.append(message.log_time)
            frames.append(iq)
            device_us.append(dev)
    except recording.READ_ERRORS as exc:
        raise RigError(f"{path}: corrupt MCAP in {topics.UWB_BASEBAND} after frame {len(frames)} ({exc})") from None
    except Exception as exc:  # the decoder factories' own errors (unknown encoding, bad protobuf)
        if isinstance(exc, RigError):
            raise
        raise RigError(f"{path}: {topics.UWB_BASEBAND} frame {len(frames)} cannot be decoded ({exc})") from exc
    if geometry is None:
        raise RigError(f"{path}: no readable UWB frames (every chunk holding {topics.UWB_BASEBAND} is damaged)")
    log_ns = np.asarray(times, np.int64)
    order = np.argsort(log_ns, kind="stable")
    offset, bin_length, carrier = geometry
    return UwbStream(
        log_time_ns=log_ns[order], baseband=np.stack(frames)[order],
        range_m=offset + bin_length * np.arange(frames[0].size), carrier_hz=carrier,
        device_time_us=np.asarray(device_us, np.int64)[order],
    )


def depth_log_times_ns(path: Path) -> np.ndarray:
    """log_time of every depth frame (no image decoding), to check overlap before the costly pipeline."""
    try:
        return np.sort(np.fromiter((m.log_time for _s, _c, m, _d in recording.iter_checked_messages(path, [topics.DEPTH])),
                                   np.int64))
    except recording.READ_ERRORS as exc:
        raise RigError(f"{path}: corrupt MCAP in {topics.DEPTH} ({exc})") from None

"""What a recording says independently of the LiDAR pipeline: the base's odometry and the simulator's truth.

Both are put on the LiDAR signal's time axis (seconds from the first depth frame, from ``log_time``
as the UWB stream is), so that the report can draw them over the pipeline's translations and
respiration. Either may be absent (a lab trial has no truth; an imported file may have no pose):
the readers then return None and the report says so instead of failing. A malformed message is
named in one line (:class:`TruthProblem`) and the overlay is left out.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig import recording
from rig.errors import RigError
from rig.format import topics


@dataclass
class Odometry:
    """The device's displacement along the optical axis, in the first depth frame's camera frame."""

    source: str
    """The topic it comes from (``/tf``, else ``/robot/telemetry``)."""
    t_s: np.ndarray
    z_m: np.ndarray
    """Comparable with the ICP/MICP translations: both map a frame onto the first one (T₀⁻¹·Tₜ)."""


@dataclass
class TruthPerson:
    """One simulated person's true chest motion (``/sim/truth``)."""

    pseudonym: str
    bbox_px: tuple[int, int, int, int] | None
    t_s: np.ndarray
    chest_m: np.ndarray
    mean_rate_bpm: float


def _pose(decoded: Any) -> np.ndarray:
    """A ``foxglove.FrameTransform`` as a 4×4 matrix."""
    r, t = decoded.rotation, decoded.translation
    pose = np.eye(4)
    pose[:3, :3] = recording._matrix_from_quaternion(r.x, r.y, r.z, r.w)
    pose[:3, 3] = [t.x, t.y, t.z]
    return pose


def read_odometry(path: Path, first_stamp_ns: int, first_pose: np.ndarray | None) -> Odometry | None:
    """The base's (or simulator's) pose over time as a z displacement; None if the file has neither stream.

    ``/tf`` is preferred (recorded trials write the wheel odometry there, simulations the true pose);
    ``/robot/telemetry``'s ``position_from_start_m`` is the fallback (the base moves along z).
    """
    info = recording.read_info(path)
    if info.topics.get(topics.TF):
        times, z = [], []
        start_inverse = np.linalg.inv(first_pose) if first_pose is not None else None
        for _s, _c, message, decoded in recording.iter_checked_messages(path, [topics.TF], decode=True):
            try:
                pose = _pose(decoded)
            except ValueError as exc:
                raise RigError(f"{path}: {topics.TF} at log_time {message.log_time}: {exc}") from None
            if start_inverse is None:
                start_inverse = np.linalg.inv(pose)
            times.append((message.log_time - first_stamp_ns) * 1e-9)
            z.append(float((start_inverse @ pose)[2, 3]))
        return _sorted(topics.TF, times, z)
    if info.topics.get(topics.ROBOT_TELEMETRY):
        times, z = [], []
        for _s, _c, message, decoded in recording.iter_checked_messages(path, [topics.ROBOT_TELEMETRY], decode=True):
            value = decoded.get("position_from_start_m") if isinstance(decoded, dict) else None
            if isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value):
                times.append((message.log_time - first_stamp_ns) * 1e-9)
                z.append(float(value))
        if z:
            z0 = float(np.interp(0.0, times, z)) if len(z) > 1 else z[0]
            return _sorted(topics.ROBOT_TELEMETRY, times, [v - z0 for v in z])
    return None


def _sorted(source: str, times: list[float], values: list[float]) -> Odometry | None:
    if not times:
        return None
    order = np.argsort(times, kind="stable")
    return Odometry(source, np.asarray(times)[order], np.asarray(values)[order])


class TruthProblem(Exception):
    """``/sim/truth`` is there but unusable; the message names the file, the message and the field."""


def read_truth(path: Path, first_stamp_ns: int) -> list[TruthPerson] | None:
    """Each simulated person's chest motion over time; None if the recording has no ``/sim/truth``."""
    info = recording.read_info(path)
    if not info.topics.get(topics.TRUTH):
        return None
    people: dict[str, dict[str, Any]] = {}
    for k, (_s, _c, message, decoded) in enumerate(
            recording.iter_checked_messages(path, [topics.TRUTH], decode=True)):
        where = f"{path}: {topics.TRUTH} message {k}"
        listed = decoded.get("people") if isinstance(decoded, dict) else None
        if not isinstance(listed, list):
            raise TruthProblem(f"{where}: field 'people' is missing or not a list")
        t = (message.log_time - first_stamp_ns) * 1e-9
        for n, person in enumerate(listed):
            chest = person.get("chest_mm") if isinstance(person, dict) else None
            if isinstance(chest, bool) or not isinstance(chest, (int, float)) or not np.isfinite(chest):
                raise TruthProblem(f"{where}: people[{n}].chest_mm is {chest!r}, expected a number (mm)")
            name = str(person.get("pseudonym") or person.get("id", n))
            entry = people.setdefault(name, {"t": [], "chest": [], "rate": [], "bbox": None})
            entry["t"].append(t)
            entry["chest"].append(float(chest) * 1e-3)
            rate = person.get("rate_bpm")
            if isinstance(rate, (int, float)) and not isinstance(rate, bool) and np.isfinite(rate):
                entry["rate"].append(float(rate))
            bbox = person.get("bbox_px")
            if entry["bbox"] is None and isinstance(bbox, list) and len(bbox) == 4 and all(
                    isinstance(v, (int, float)) for v in bbox):  # the first sighting, as the target's box
                entry["bbox"] = tuple(int(v) for v in bbox)
    out = []
    for name, e in people.items():
        order = np.argsort(e["t"], kind="stable")
        out.append(TruthPerson(name, e["bbox"], np.asarray(e["t"])[order], np.asarray(e["chest"])[order],
                               float(np.mean(e["rate"])) if e["rate"] else float("nan")))
    return out


def _iou(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> float:
    ix = max(0, min(a[2], b[2]) - max(a[0], b[0]) + 1)
    iy = max(0, min(a[3], b[3]) - max(a[1], b[1]) + 1)
    inter = ix * iy
    union = (a[2] - a[0] + 1) * (a[3] - a[1] + 1) + (b[2] - b[0] + 1) * (b[3] - b[1] + 1) - inter
    return inter / union if union > 0 else 0.0


def match_truth(target_bboxes: list[tuple[int, int, int, int]], people: list[TruthPerson]) -> list[TruthPerson | None]:
    """The simulated person each LiDAR target is: one of each trivially, else the best-overlapping box."""
    if len(target_bboxes) == 1 and len(people) == 1:
        return [people[0]]
    out: list[TruthPerson | None] = []
    for box in target_bboxes:
        scored = [(_iou(box, p.bbox_px), p) for p in people if p.bbox_px is not None]
        best = max(scored, key=lambda s: s[0], default=(0.0, None))
        out.append(best[1] if best[0] > 0.1 else None)
    return out


def odometry_offset_s(t_s: np.ndarray, icp_z_m: np.ndarray, odometry: Odometry | None,
                      min_speed_m_s: float = 0.01) -> float:
    """How much later the odometry's stamps run than the depth frames' for the same motion (s), or NaN.

    If the odometry were stamped Δ late, ICP z − odometry z ≈ v·Δ (v the device's velocity): the
    least-squares Δ (with a constant offset) over the frames where the device moves faster than ``min_speed_m_s``. Breathing
    (uncorrelated with v over a trial) averages out. A still trial has no motion to time: NaN.
    """
    if odometry is None or odometry.t_s.size < 3 or t_s.size < 3:
        return float("nan")
    inside = (t_s >= odometry.t_s[0]) & (t_s <= odometry.t_s[-1])
    if inside.sum() < 3:
        return float("nan")
    t, icp = t_s[inside], icp_z_m[inside]
    z = np.interp(t, odometry.t_s, odometry.z_m)
    v = np.gradient(z, t)
    moving = np.abs(v) > min_speed_m_s
    if moving.sum() < 10:
        return float("nan")
    design = np.column_stack([v[moving], np.ones(int(moving.sum()))])  # with an intercept: a constant offset is not a lag
    (delta, _offset), *_ = np.linalg.lstsq(design, (icp - z)[moving], rcond=None)
    return float(delta)


def lag_s(t_a: np.ndarray, a: np.ndarray, t_b: np.ndarray, b: np.ndarray, fs_hz: float = 10.0,
          max_lag_s: float = 2.0) -> float:
    """How much later signal ``a`` runs than ``b`` (s), by cross-correlation on their common span; NaN if none.

    With the simulator's truth as ``b`` this splits the LiDAR–UWB lag into each sensor's own delay.
    """
    from rig.score.metrics import common_grid, lagged_correlation

    if t_a.size < 8 or t_b.size < 8:
        return float("nan")
    grid = common_grid(t_a, t_b, fs_hz)
    if grid.size < 8 * fs_hz:
        return float("nan")
    _r, lag, _r0 = lagged_correlation(np.interp(grid, t_a, a), np.interp(grid, t_b, b), fs_hz, max_lag_s)
    return lag

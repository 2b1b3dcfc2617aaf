"""Who is who from frame to frame: person masks in, person identities out (paper II.B, extended).

The paper films one still person; the rig's participants sway, shift, raise an arm, get up and come back,
and the base drifts sideways, sliding them across the image. An identity is therefore kept two ways:

- by overlap of the masks while a person is seen (Hungarian assignment on mask IoU), and
- by 3-D position and size when overlap fails or the person was away: a track remembers where in the
  camera frame the person was (box centre and median depth through the intrinsics) and how big (metres),
  and a part within the gate of a remembered track is that person again.

A track seen for ``confirm_frames`` is remembered for the whole trial (a person who leaves comes back as
themselves); one seen fewer times is a fluke and forgotten after ``max_missing`` frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from pipeline.segmentation import mask_box, mask_iou

_NO_MATCH = 1e6


@dataclass
class PersonInstance:
    track_id: int
    mask: np.ndarray
    """bool (H, W)."""
    bbox_px: tuple[int, int, int, int]
    """(u0, v0, u1, v1) inclusive."""
    median_depth_m: float


@dataclass
class _Remembered:
    mask: np.ndarray
    box: tuple[int, int, int, int]
    centre_m: np.ndarray | None
    """Camera-frame centre of the box at the median depth (None without intrinsics)."""
    size_m: np.ndarray | None
    """Width and height (m)."""
    hits: int = 1
    missing: int = 0


def _placement(box: tuple[int, int, int, int], depth_m: float,
               intrinsics: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Camera-frame centre and metric size of a box (u0, v0, u1, v1) at a depth, by the pinhole model."""
    if intrinsics is None or not np.isfinite(depth_m) or depth_m <= 0:
        return None, None
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    u, v = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    centre = np.array([(u - cx) * depth_m / fx, (v - cy) * depth_m / fy, depth_m])
    size = np.array([(box[2] - box[0] + 1) * depth_m / fx, (box[3] - box[1] + 1) * depth_m / fy])
    return centre, size


@dataclass
class InstanceTracker:
    """Keeps person identities across frames by mask overlap, and by 3-D position after a gap.

    Overlaps are counted in the masks' boxes (the same numbers as over the whole frame, a fraction of
    the work: about 1.2 → 0.2 ms a frame for one person).
    """

    min_iou: float = 0.2
    max_missing: int = 15
    """Frames an unconfirmed track (and mask-overlap matching of any track) survives unseen."""
    confirm_frames: int = 5
    """A track seen this often is a person, remembered for the whole trial."""
    gate_m: tuple[float, float, float] = (0.35, 0.30, 0.80)
    """Largest change of a person's camera-frame centre (x across, y down, z along the axis) to be the same
    person by position: under half the 0.9 m between people seated side by side across, and the base's
    0.5 m travel plus sway along the axis."""
    max_size_ratio: float = 1.8
    """…and of their metric width or height (a person half hidden behind another is still them)."""
    _tracks: dict[int, _Remembered] = field(default_factory=dict)
    _next_id: int = 0

    def _cost(self, track: _Remembered, part: np.ndarray, box: tuple[int, int, int, int],
              centre: np.ndarray | None, size: np.ndarray | None) -> float:
        """0–1 by overlap (1 − IoU), 1–2 by position (the gated distance), 2 more for an unconfirmed track, or
        no match. A person coming back often first shows as a flicker (the model's averaged probability on
        the empty chair) that starts a track of its own; the person who sat there before wins over it."""
        cost = self._match(track, part, box, centre, size)
        return cost + 2.0 if cost < _NO_MATCH and track.hits < self.confirm_frames else cost

    def _match(self, track: _Remembered, part: np.ndarray, box: tuple[int, int, int, int],
               centre: np.ndarray | None, size: np.ndarray | None) -> float:
        if track.missing <= self.max_missing:
            iou = mask_iou(track.mask, part, track.box, box)
            if iou >= self.min_iou:
                return 1.0 - iou
        if centre is None or size is None or track.centre_m is None or track.size_m is None:
            return _NO_MATCH
        offset = np.abs(centre - track.centre_m) / np.asarray(self.gate_m)
        ratio = np.maximum(size / track.size_m, track.size_m / size)
        if offset.max() > 1.0 or ratio.max() > self.max_size_ratio:
            return _NO_MATCH
        return 1.0 + float(offset.max())

    def update(self, parts: list[np.ndarray], depth_m: np.ndarray,
               intrinsics: np.ndarray | None = None) -> list[PersonInstance]:
        ids = list(self._tracks)
        boxes = [mask_box(p) for p in parts]
        medians = []
        for part, box in zip(parts, boxes):
            inside = (slice(box[1], box[3] + 1), slice(box[0], box[2] + 1))
            values = depth_m[inside][part[inside]]
            values = values[values > 0]
            medians.append(float(np.median(values)) if len(values) else float("nan"))
        placed = [_placement(box, z, intrinsics) for box, z in zip(boxes, medians)]
        assigned: dict[int, int] = {}
        if ids and parts:
            cost = np.array([[self._cost(self._tracks[i], p, box, c, s) for p, box, (c, s) in zip(parts, boxes, placed)]
                             for i in ids])
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols):
                if cost[r, c] < _NO_MATCH:
                    assigned[c] = ids[r]
        out = []
        for c, (part, box) in enumerate(zip(parts, boxes)):
            centre, size = placed[c]
            if c in assigned:
                tid = assigned[c]
                track = self._tracks[tid]
                track.mask, track.box, track.missing, track.hits = part, box, 0, track.hits + 1
                if centre is not None:
                    track.centre_m, track.size_m = centre, size
            else:
                tid = self._next_id
                self._next_id += 1
                self._tracks[tid] = _Remembered(part, box, centre, size)
            out.append(PersonInstance(tid, part, box, medians[c]))
        seen = set(assigned.values())
        for tid in ids:
            if tid not in seen:
                track = self._tracks[tid]
                track.missing += 1
                if track.hits < self.confirm_frames and track.missing > self.max_missing:
                    del self._tracks[tid]
        return sorted(out, key=lambda inst: inst.track_id)

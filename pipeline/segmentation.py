"""Person masks from depth, split into people who keep their identity (paper II.B).

Stage 1 of the pipeline: CLAHE-enhanced depth → RGB person-segmentation model
→ a binary person mask → one mask per person. The model sees people but not
who is who; people are separated by connected components that may not cross
depth edges (two people side by side at different depths, or touching in the
image, come apart in 3-D) and tracked from frame to frame by overlap.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from pipeline.depth_image import EnhanceConfig, enhanced_depth, to_model_input


@dataclass(frozen=True)
class SegmentationConfig:
    threshold: float = 0.5
    use_clahe: bool = True
    enhance: EnhanceConfig = EnhanceConfig()
    depth_edge_m: float = 0.12
    """Neighbouring pixels further apart in depth than this belong to different objects."""
    min_pixels: int = 150
    """Smaller components are noise or fragments, not people."""
    depth_band_m: float = 0.7
    """Pixels deeper than this behind a person's median depth are background leaking into the mask."""
    min_mean_probability: float = 0.75
    """A person is seen with confidence; a component the model is unsure of is leakage onto furniture."""
    height_m: tuple[float, float] = (0.55, 2.3)
    """Plausible vertical extent of a (possibly cropped) person, metres."""
    width_m: tuple[float, float] = (0.15, 1.6)
    temporal_weight: float = 0.5
    """Weight of the newest frame in the running average of the model's probability (1: no averaging).
    The model's mask of a small, far person flickers from frame to frame; the device moves the person
    by well under a pixel between frames, so averaging steadies the mask without smearing it."""
    completion_step_m: float = 0.05
    """Mask completion: neighbouring pixels closer than this in depth belong to the same surface."""
    completion_grow: tuple[float, float, float] = (0.4, 0.25, 0.1)
    """How far completion may reach beyond the model's box, as shares of its size: up, sideways, down.
    Up finds a missed head, sideways the arms; down stays small so the floor at the feet is not taken."""
    min_share_of_largest: float = 0.2
    """Components smaller than this share of the largest person are fragments (a chair, an arm)."""


@dataclass
class PersonInstance:
    track_id: int
    mask: np.ndarray
    """bool (H, W)."""
    bbox_px: tuple[int, int, int, int]
    """(u0, v0, u1, v1) inclusive."""
    median_depth_m: float


def model_input(depth_m: np.ndarray, config: SegmentationConfig) -> np.ndarray:
    """The float RGB image the segmentation model gets for this depth frame."""
    return to_model_input(enhanced_depth(depth_m, config.enhance, use_clahe=config.use_clahe))


def person_mask(probability: np.ndarray, depth_m: np.ndarray, config: SegmentationConfig) -> np.ndarray:
    """Threshold the model's probability (dropout pixels stay in: they hold the person together)."""
    return probability >= config.threshold


def fill_dropouts(depth_m: np.ndarray) -> np.ndarray:
    """Depth with isolated no-return pixels filled from their neighbourhood, for connectivity only."""
    holes = depth_m <= 0
    if not holes.any():
        return depth_m
    filled = cv2.dilate(depth_m.astype(np.float32), np.ones((3, 3), np.uint8))
    smoothed = cv2.medianBlur(filled, 5)
    return np.where(holes, smoothed, depth_m)


def segment_probability(depth_m: np.ndarray, segmenter, config: SegmentationConfig) -> np.ndarray:
    """Person probability of a depth frame: the enhanced frame through the model at native resolution."""
    return segmenter.predict(model_input(depth_m, config))


def _cut_at_depth_edges(region: np.ndarray, depth_m: np.ndarray, step_m: float) -> np.ndarray:
    """The region with pixels removed where depth jumps by more than ``step_m`` to the left or upper neighbour."""
    d = np.where(region, depth_m, 0.0).astype(np.float32)
    cut = region.copy()
    cut[:, 1:] &= ~(np.abs(np.diff(d, axis=1)) > step_m)
    cut[1:, :] &= ~(np.abs(np.diff(d, axis=0)) > step_m)
    return cut


def complete_by_depth(part: np.ndarray, depth_m: np.ndarray, config: SegmentationConfig) -> np.ndarray:
    """Grow a person mask over the depth surface it lies on, within a box around it.

    An RGB model on depth misses parts of small, far people (a head, an arm);
    those parts are still joined to the body by smooth depth. Pixels reachable
    from the mask without crossing a depth step, within the mask's depth band
    and a box grown mostly upward, are added.
    """
    vs, us = np.nonzero(part)
    if not len(vs):
        return part
    h, w = vs.max() - vs.min() + 1, us.max() - us.min() + 1
    up, side, down = config.completion_grow
    v0, v1 = max(int(vs.min() - up * h), 0), min(int(vs.max() + down * h), part.shape[0] - 1)
    u0, u1 = max(int(us.min() - side * w), 0), min(int(us.max() + side * w), part.shape[1] - 1)
    window = (slice(v0, v1 + 1), slice(u0, u1 + 1))
    seed, depth = part[window], depth_m[window]
    median = float(np.median(depth[seed]))
    region = (depth > 0) & (np.abs(depth - median) < config.depth_band_m)
    cut = _cut_at_depth_edges(region | seed, fill_dropouts(depth), config.completion_step_m)
    n, labels = cv2.connectedComponents(cut.astype(np.uint8), connectivity=8)
    touching = np.unique(labels[seed & cut])
    grown = np.isin(labels, touching[touching > 0]) & region
    out = part.copy()
    out[window] |= grown
    return out


def _metric_extent(part: np.ndarray, depth_m: float, intrinsics: np.ndarray | None) -> tuple[float, float]:
    """Approximate width and height (m) of an image region at a depth, by the pinhole model."""
    vs, us = np.nonzero(part)
    fx, fy = (intrinsics[0, 0], intrinsics[1, 1]) if intrinsics is not None else (1.0, 1.0)
    return (us.max() - us.min() + 1) * depth_m / fx, (vs.max() - vs.min() + 1) * depth_m / fy


def split_instances(mask: np.ndarray, depth_m: np.ndarray, config: SegmentationConfig,
                    probability: np.ndarray | None = None, intrinsics: np.ndarray | None = None) -> list[np.ndarray]:
    """Connected components of the mask that do not cross depth edges and look like people, largest first.

    A component is kept if it is large enough, the model is confident about it
    on average, and (given intrinsics) its metric size is that of a person.
    """
    d = np.where(mask, fill_dropouts(depth_m), 0.0).astype(np.float32)
    edge_x = np.abs(np.diff(d, axis=1)) > config.depth_edge_m
    edge_y = np.abs(np.diff(d, axis=0)) > config.depth_edge_m
    cut = mask.copy()
    cut[:, 1:] &= ~edge_x
    cut[1:, :] &= ~edge_y
    n, labels, stats, _ = cv2.connectedComponentsWithStats(cut.astype(np.uint8), connectivity=4)
    order = np.argsort(-stats[1:, cv2.CC_STAT_AREA]) + 1
    parts: list[np.ndarray] = []
    for label in order:
        area = stats[label, cv2.CC_STAT_AREA]
        if area < config.min_pixels or (parts and area < config.min_share_of_largest * parts[0].sum()):
            break
        part = (labels == label) & (depth_m > 0)
        if part.sum() < config.min_pixels:
            continue
        median = float(np.median(depth_m[part]))
        part &= depth_m < median + config.depth_band_m
        if probability is not None and float(probability[part].mean()) < config.min_mean_probability:
            continue
        part = complete_by_depth(part, depth_m, config)
        if intrinsics is not None:
            width, height = _metric_extent(part, median, intrinsics)
            if not (config.width_m[0] <= width <= config.width_m[1] and config.height_m[0] <= height <= config.height_m[1]):
                continue
        parts.append(part)
    return parts


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    vs, us = np.nonzero(mask)
    return int(us.min()), int(vs.min()), int(us.max()), int(vs.max())


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.count_nonzero(a & b)
    return inter / max(np.count_nonzero(a | b), 1)


@dataclass
class InstanceTracker:
    """Keeps person identities across frames by mask overlap (Hungarian assignment).

    A person the camera loses for a few frames (a dropout, a segmentation miss)
    keeps their id if they reappear where they were; new people get new ids.
    """

    min_iou: float = 0.2
    max_missing: int = 15
    _last: dict[int, np.ndarray] = field(default_factory=dict)
    _missing: dict[int, int] = field(default_factory=dict)
    _next_id: int = 0

    def update(self, parts: list[np.ndarray], depth_m: np.ndarray) -> list[PersonInstance]:
        ids = list(self._last)
        assigned: dict[int, int] = {}
        if ids and parts:
            cost = np.array([[1.0 - _iou(self._last[i], p) for p in parts] for i in ids])
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols):
                if 1.0 - cost[r, c] >= self.min_iou:
                    assigned[c] = ids[r]
        out = []
        for c, part in enumerate(parts):
            if c not in assigned:
                assigned[c] = self._next_id
                self._next_id += 1
            tid = assigned[c]
            self._last[tid], self._missing[tid] = part, 0
            out.append(PersonInstance(tid, part, _bbox(part), float(np.median(depth_m[part]))))
        for tid in ids:
            if tid not in assigned.values():
                self._missing[tid] += 1
                if self._missing[tid] > self.max_missing:
                    del self._last[tid], self._missing[tid]
        return sorted(out, key=lambda inst: inst.track_id)

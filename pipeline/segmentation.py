"""Person masks from depth, split into people who keep their identity (paper II.B).

Stage 1 of the pipeline: CLAHE-enhanced depth → RGB person-segmentation model
→ a binary person mask → one mask per person. The model sees people but not
who is who; people are separated by connected components that may not cross
depth edges (two people side by side at different depths, or touching in the
image, come apart in 3-D), and the pieces of one person are merged back into
them. :mod:`pipeline.tracking` keeps who is who from frame to frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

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
    min_mean_probability: float = 0.6
    """A person is seen with confidence; a component the model is unsure of is leakage onto furniture. Was
    0.75: a person at 4 m whom the model sees at a mean of 0.6–0.7 was then dropped in half the frames (the
    hard grid's 4 m trials tracked 43–57 %); look-alikes that pass this are what the head-and-shoulders check
    (:mod:`pipeline.person_shape`) rejects."""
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
    fragment_depth_m: float = 0.4
    """A part across a larger part's columns and this close to its depth is a fragment of it (merged)."""
    model_interval_s: float = 0.0
    """The model runs on a frame when its last run is at least this old; frames in between reuse its
    (averaged) probability and are split on their own depth (0, the default: every frame; 0.09: every
    third frame at 30 Hz). See :meth:`pipeline.analyze.Analyzer.segment`: it saves 3.5 ms of CPU a
    frame but costs accuracy, so it is off unless asked for."""
    reuse_min_iou: float = 0.6
    """A frame that reused the probability is segmented afresh when one of its people overlaps the
    previous frame's by less than this, or the number of people changed. Consecutive masks of a person
    overlap by 0.75–0.9 even with the model on every frame (the completion over the chair and floor
    varies with the depth noise), so the threshold sits below that."""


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


def bounds(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(v0, v1, u0, u1), inclusive, of a mask's pixels; None if it has none.

    From row and column projections: two reductions instead of the coordinates of every pixel, so the
    later stages can work in the box (a person covers a tenth of the frame at 2 m, less farther away).
    """
    rows = np.flatnonzero(mask.any(axis=1))
    if not len(rows):
        return None
    cols = np.flatnonzero(mask[rows[0]:rows[-1] + 1].any(axis=0))
    return int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])


def complete_by_depth(part: np.ndarray, depth_m: np.ndarray, config: SegmentationConfig) -> np.ndarray:
    """Grow a person mask over the depth surface it lies on, within a box around it.

    An RGB model on depth misses parts of small, far people (a head, an arm);
    those parts are still joined to the body by smooth depth. Pixels reachable
    from the mask without crossing a depth step, within the mask's depth band
    and a box grown mostly upward, are added.
    """
    box = bounds(part)
    return part if box is None else _complete_in_box(part, box, depth_m, config)[0]


def _complete_in_box(part: np.ndarray, box: tuple[int, int, int, int], depth_m: np.ndarray,
                     config: SegmentationConfig) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """:func:`complete_by_depth` of a part whose bounds are known, and the grown part's bounds."""
    pv0, pv1, pu0, pu1 = box
    h, w = pv1 - pv0 + 1, pu1 - pu0 + 1
    up, side, down = config.completion_grow
    v0, v1 = max(int(pv0 - up * h), 0), min(int(pv1 + down * h), part.shape[0] - 1)
    u0, u1 = max(int(pu0 - side * w), 0), min(int(pu1 + side * w), part.shape[1] - 1)
    window = (slice(v0, v1 + 1), slice(u0, u1 + 1))
    seed, depth = part[window], depth_m[window]
    median = float(np.median(depth[seed]))
    region = (depth > 0) & (np.abs(depth - median) < config.depth_band_m)
    cut = _cut_at_depth_edges(region | seed, fill_dropouts(depth), config.completion_step_m)
    n, labels = cv2.connectedComponents(cut.astype(np.uint8), connectivity=8)
    touching = np.zeros(n, bool)  # the labels the seed touches, as a lookup table (np.isin would sort)
    touching[labels[seed & cut]] = True
    touching[0] = False
    grown = touching[labels] & region
    out = part.copy()
    out[window] |= grown
    gv0, gv1, gu0, gu1 = bounds(out[window]) or (pv0 - v0, pv1 - v0, pu0 - u0, pu1 - u0)
    return out, (min(pv0, v0 + gv0), max(pv1, v0 + gv1), min(pu0, u0 + gu0), max(pu1, u0 + gu1))


def _metric_extent(box: tuple[int, int, int, int], depth_m: float,
                   intrinsics: np.ndarray | None) -> tuple[float, float]:
    """Approximate width and height (m) of an image box (v0, v1, u0, u1) at a depth, by the pinhole model."""
    fx, fy = (intrinsics[0, 0], intrinsics[1, 1]) if intrinsics is not None else (1.0, 1.0)
    return (box[3] - box[2] + 1) * depth_m / fx, (box[1] - box[0] + 1) * depth_m / fy


_FILL_REACH_PX = 3
"""How far :func:`fill_dropouts` looks (3×3 dilation, then a 5×5 median): inside a box grown by this
much, the box's filled depth is exactly the whole frame's."""


def split_instances(mask: np.ndarray, depth_m: np.ndarray, config: SegmentationConfig,
                    probability: np.ndarray | None = None, intrinsics: np.ndarray | None = None) -> list[np.ndarray]:
    """Connected components of the mask that do not cross depth edges and look like people, largest first.

    A component is kept if it is large enough, the model is confident about it
    on average, and (given intrinsics) its metric size is that of a person.

    Speed: every step runs inside the mask's bounding box (grown by the dropout filler's reach) and each
    candidate's completion inside its own box, with the whole frame's results (the same components in
    the same raster order, so the same labels and order). CPU a frame on the 60 s bench trial: 2.5 →
    1.3 ms for one person at 2 m, 3.4 → 1.6 ms for three at 3 m.
    """
    box = bounds(mask)
    if box is None:
        return []
    height, width = mask.shape
    reach = _FILL_REACH_PX
    v0, v1 = max(box[0] - reach, 0), min(box[1] + reach, height - 1)
    u0, u1 = max(box[2] - reach, 0), min(box[3] + reach, width - 1)
    window = (slice(v0, v1 + 1), slice(u0, u1 + 1))
    crop, depth = mask[window], depth_m[window]
    d = np.where(crop, fill_dropouts(depth), 0.0).astype(np.float32)
    edge_x = np.abs(np.diff(d, axis=1)) > config.depth_edge_m
    edge_y = np.abs(np.diff(d, axis=0)) > config.depth_edge_m
    cut = crop.copy()
    cut[:, 1:] &= ~edge_x
    cut[1:, :] &= ~edge_y
    n, labels, stats, _ = cv2.connectedComponentsWithStats(cut.astype(np.uint8), connectivity=4)
    order = np.argsort(-stats[1:, cv2.CC_STAT_AREA]) + 1
    valid = depth > 0
    crop_probability = None if probability is None else probability[window]
    parts: list[np.ndarray] = []
    medians: list[float] = []
    largest = 0
    for label in order:
        area = stats[label, cv2.CC_STAT_AREA]
        if area < config.min_pixels or (parts and area < config.min_share_of_largest * largest):
            break
        x, y = int(stats[label, cv2.CC_STAT_LEFT]), int(stats[label, cv2.CC_STAT_TOP])
        box_of = (slice(y, y + int(stats[label, cv2.CC_STAT_HEIGHT])), slice(x, x + int(stats[label, cv2.CC_STAT_WIDTH])))
        part = (labels[box_of] == label) & valid[box_of]
        if np.count_nonzero(part) < config.min_pixels:
            continue
        median = float(np.median(depth[box_of][part]))
        part &= depth[box_of] < median + config.depth_band_m
        if crop_probability is not None and float(crop_probability[box_of][part].mean()) < config.min_mean_probability:
            continue
        inner = bounds(part)
        if inner is None:
            continue
        full = np.zeros((height, width), bool)
        full[v0 + y:v0 + y + part.shape[0], u0 + x:u0 + x + part.shape[1]] = part
        full, grown = _complete_in_box(full, (v0 + y + inner[0], v0 + y + inner[1], u0 + x + inner[2],
                                              u0 + x + inner[3]), depth_m, config)
        if intrinsics is not None:
            w_m, h_m = _metric_extent(grown, median, intrinsics)
            if not (config.width_m[0] <= w_m <= config.width_m[1] and config.height_m[0] <= h_m <= config.height_m[1]):
                continue
        parts.append(full)
        medians.append(median)
        if len(parts) == 1:
            largest = int(np.count_nonzero(full[grown[0]:grown[1] + 1, grown[2]:grown[3] + 1]))
    return merge_fragments(parts, medians, config)


def merge_fragments(parts: list[np.ndarray], medians: list[float], config: SegmentationConfig) -> list[np.ndarray]:
    """Parts (largest first) with every fragment of a person merged into that person.

    A depth edge across a person (an arm in front of the body, a hand on the lap, a sideways slide that
    the edge cut follows) leaves a piece large enough to pass as a person, often grown by the completion
    back over the same body. A part whose box centre lies across the columns of a larger part, at that
    part's depth (within ``fragment_depth_m``), is part of it: two people side by side never overlap so,
    and one seated behind another is deeper.
    """
    if len(parts) < 2:
        return parts
    boxes = [mask_box(p) for p in parts]
    owner = list(range(len(parts)))
    for j in range(1, len(parts)):
        u_centre = (boxes[j][0] + boxes[j][2]) / 2
        for i in range(j):
            if owner[i] != i:
                continue
            u0, _, u1, _ = boxes[i]
            if u0 <= u_centre <= u1 and abs(medians[j] - medians[i]) < config.fragment_depth_m:
                owner[j] = i
                break
    people = {i: parts[i] for i in range(len(parts)) if owner[i] == i}
    for j, i in enumerate(owner):
        if i != j:
            people[i] = people[i] | parts[j]
    return list(people.values())


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1), inclusive, of a non-empty mask (the order of ``PersonInstance.bbox_px``)."""
    v0, v1, u0, u1 = bounds(mask)  # type: ignore[misc]
    return u0, v0, u1, v1


def mask_iou(a: np.ndarray, b: np.ndarray, box_a: tuple[int, int, int, int] | None = None,
         box_b: tuple[int, int, int, int] | None = None) -> float:
    """Intersection over union of two masks; with their boxes (u0, v0, u1, v1), counted only in the boxes' hull."""
    if box_a is None or box_b is None:
        inter = np.count_nonzero(a & b)
        return inter / max(np.count_nonzero(a | b), 1)
    if box_a[0] > box_b[2] or box_b[0] > box_a[2] or box_a[1] > box_b[3] or box_b[1] > box_a[3]:
        return 0.0
    hull = (slice(min(box_a[1], box_b[1]), max(box_a[3], box_b[3]) + 1),
            slice(min(box_a[0], box_b[0]), max(box_a[2], box_b[2]) + 1))
    a, b = a[hull], b[hull]
    return np.count_nonzero(a & b) / max(np.count_nonzero(a | b), 1)

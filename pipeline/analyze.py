"""The whole pipeline over a recording: depth frames in, per-person respiration out.

Per frame: segment people (II.B), build each person's cloud and clean it with
SOR (II.B), register it onto that person's first cloud with ICP and MICP,
warm-started from the previous frame (II.C–D), and keep the translations. At
the end, eq. 4 turns the translations into a respiration signal and rate
(II.E), next to the paper's two baselines. A registration that loses lock
(after a bump or a run of dropped frames) is detected and re-seeded.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import baselines, projection, respiration
from pipeline.micp import ICPConfig, PairResult, ReferenceCloud, constant_velocity_init, register_pair, roi_weights
from pipeline.person_shape import ShapeConfig, judge
from pipeline.pointcloud import CloudConfig, person_cloud, upper_body
from pipeline.roi import RoiSpec, select_roi
from pipeline.segmentation import (SegmentationConfig, mask_box, mask_iou, person_mask, segment_probability,
                                   split_instances)
from pipeline.tracking import InstanceTracker, PersonInstance
from rig.errors import RigError
from rig.format import topics
from rig.recording import DepthFrame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RelockConfig:
    """When a warm-started registration counts as lost, and is re-seeded."""

    min_fitness: float = 0.35
    """Below this inlier fraction a registration has lost the person."""
    fitness_ratio: float = 0.7
    """…or below this share of the other registration's fitness (ICP and MICP should agree)."""
    max_step_m: float = 0.08
    """…or a jump of the translation larger than the base can move between two frames."""


@dataclass(frozen=True)
class PipelineConfig:
    segmentation: SegmentationConfig = SegmentationConfig()
    reference_cloud: CloudConfig = CloudConfig(max_points=20000)
    source_cloud: CloudConfig = CloudConfig(max_points=2000, sor_neighbours=10)
    """The source is thinned before SOR: ICP uses ≤ 2000 points, and SOR's cost grows with the count."""
    icp: ICPConfig = ICPConfig(tolerance_m=1e-4, max_iterations=8)
    """Warm-started from a constant-velocity prediction, 8 iterations to 0.1 mm suffice: 30 iterations to
    0.01 mm cost 1.8× the time and changed nothing measurable (correlation of y(t) with the true chest
    motion 0.933 vs 0.932 on a 20 cm/s, 2 m trial)."""
    roi: RoiSpec = RoiSpec()
    upper_body_m: float | None = 0.72
    """Register only the body this far below the top of the head (see :func:`pipeline.pointcloud.upper_body`):
    the chair, the floor and the lower legs do not sway with the person. None: the whole person."""
    roi_weight: float = 0.2
    """MICP weight of RoI points (the paper's 0.2; others 1)."""
    signed: bool = True
    """y(t) as the signed ICP − MICP difference (default) or eq. 4's difference of absolute values."""
    projection: str = "z"
    """Axis y(t) takes of the translations (pipeline/projection.py): ``z`` (the paper's), ``normal`` (the RoI
    surface's) or ``principal`` (of the ICP − MICP difference). z stays the default: on ``rig bench projection``
    (30 s trials at 2 m, yaw 0–60°, 0–0.2 m/s, 30 trials) no option beat it clearly. ``principal`` ties with z
    up to 30° and is better when the person is turned 45–60° (a further 18 trials there: median rate error
    1.83 vs 2.83 %, mean 3.11 vs 7.11 %, better in 12, worse in 4, waveform r 0.80 vs 0.62), but over all
    48 trials it is better in 23, short of the bench's "clear" (half the trials), and at 4 m (yaw 0 and 30°,
    8 trials) it fails: its axis lands 62–66° off the chest's, on noise across the line of sight (median
    error 33 vs 1.3 %, worse in 7 of 8). ``normal`` is worse than z at 2 m (the visible RoI surface of a
    turned person is mostly the torso's side)."""
    rate: respiration.RateConfig = respiration.RateConfig()
    relock: RelockConfig = RelockConfig()
    model: Any = None
    """ONNX model path or ModelSpec; None: the default model from `rig models build`."""
    truth_masks: bool = False
    """Use the simulator's instance masks instead of the model (isolates the later stages in benchmarks)."""
    reference_after_frames: int = 5
    """A person's reference (the paper's first frame) is the frame in which they have been seen this many
    times: the first sighting's mask is often incomplete."""
    min_track_share: float = 0.3
    """A target must be seen in this share of the frames to be reported (drops segmentation flukes)."""
    shape: ShapeConfig = ShapeConfig()
    """The head-and-shoulders check that keeps plants and coats from becoming targets."""
    recheck_frames: int = 30
    """A candidate that failed the shape check is checked again after this many of its frames."""
    baselines: bool = True

    def __post_init__(self) -> None:
        projection.check_projection(self.projection)


@dataclass
class TargetTrack:
    """Everything the pipeline keeps about one person."""

    track_id: int
    first_index: int
    first_bbox: tuple[int, int, int, int]
    reference: ReferenceCloud
    roi: np.ndarray
    weights: np.ndarray
    centroid: np.ndarray
    t_s: list[float] = field(default_factory=list)
    icp: list[np.ndarray] = field(default_factory=list)
    micp: list[np.ndarray] = field(default_factory=list)
    icp_rotation: list[np.ndarray] = field(default_factory=list)
    micp_rotation: list[np.ndarray] = field(default_factory=list)
    icp_fitness: list[float] = field(default_factory=list)
    micp_fitness: list[float] = field(default_factory=list)
    direct: list[float] = field(default_factory=list)
    reseeds: int = 0
    failed: int = 0
    """Frames whose registration failed even after re-seeding (skipped)."""
    last_icp: np.ndarray = field(default_factory=lambda: np.eye(4))
    last_micp: np.ndarray = field(default_factory=lambda: np.eye(4))
    before_icp: np.ndarray | None = None
    before_micp: np.ndarray | None = None

    def warm_starts(self) -> tuple[np.ndarray, np.ndarray]:
        """Initial transforms for the next frame: the last motion repeated (constant velocity)."""
        if self.before_icp is None or self.before_micp is None:
            return self.last_icp, self.last_micp
        return (constant_velocity_init(self.last_icp, self.before_icp),
                constant_velocity_init(self.last_micp, self.before_micp))

    def accept(self, pair: PairResult) -> None:
        self.before_icp, self.before_micp = self.last_icp, self.last_micp
        self.last_icp, self.last_micp = pair.icp.transform, pair.micp.transform


@dataclass
class TargetResult:
    id: int
    track_id: int
    bbox_px: tuple[int, int, int, int]
    frames: int
    reseeds: int
    failed_frames: int
    roi_points: int
    reference_points: int
    t_s: np.ndarray
    icp_translation: np.ndarray
    micp_translation: np.ndarray
    micp: respiration.RespirationEstimate
    micp_abs: respiration.RespirationEstimate
    icp_only: respiration.RespirationEstimate | None
    direct: respiration.RespirationEstimate | None
    tracked_share: float = 0.0
    """Share of the trial's analysed frames in which this person was registered (the rest: away, lost,
    not segmented)."""
    axes: dict[str, np.ndarray] = field(default_factory=dict)
    """Every projection's unit axis (camera frame), by name; ``micp`` used ``axes[config.projection]``."""
    icp_rotation: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    micp_rotation: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    """Per-frame rotations beside the translations (N × 3 × 3): with them a translation can be referred
    to a point other than the camera's optical centre (pipeline/projection.py)."""
    roi_centroid: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Centroid of the reference RoI points (camera frame of the reference frame)."""

    @property
    def respiration_rate_bpm(self) -> float:
        return self.micp.rate_bpm

    def summary(self) -> dict[str, Any]:
        def rate(e: respiration.RespirationEstimate | None) -> float | None:
            return None if e is None or not np.isfinite(e.rate_bpm) else round(e.rate_bpm, 3)

        return {
            "id": self.id,
            "bbox_px": list(self.bbox_px),
            "respiration_rate_bpm": rate(self.micp),
            "rate_series": [[round(t, 2), round(r, 3)] for t, r in self.micp.rate_series if np.isfinite(r)],
            "spectral_rate_bpm": None if not np.isfinite(self.micp.spectral_rate_bpm) else round(self.micp.spectral_rate_bpm, 3),
            "eq4_abs_rate_bpm": rate(self.micp_abs),
            "icp_only_rate_bpm": rate(self.icp_only),
            "direct_roi_rate_bpm": rate(self.direct),
            "frames": self.frames,
            "tracked_share": round(self.tracked_share, 4),
            "reseeds": self.reseeds,
            "failed_frames": self.failed_frames,
            "roi_points": self.roi_points,
            "reference_points": self.reference_points,
        }


@dataclass
class AnalysisResult:
    frames: int
    duration_s: float
    targets: list[TargetResult]
    frames_without_person: int
    stage_ms: dict[str, float]
    warnings: list[str] = field(default_factory=list)
    stage_cpu_ms: dict[str, float] = field(default_factory=dict)
    """CPU milliseconds per frame of each stage (its thread's CPU clock; not in ``to_json``)."""
    model_frames: int = 0
    """Frames the segmentation model ran on."""
    start_ns: int | None = None
    """The first frame's stamp (its ``log_time``): every ``t_s`` of the result counts from here, so
    outputs go back onto the recording's timeline as ``start_ns + t_s``. None when no frame was seen."""
    rejected: list[dict[str, Any]] = field(default_factory=list)
    """Candidates the model found that are not people (a plant, a coat): track, box, reason."""

    def to_json(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "start_ns": self.start_ns,
            "duration_s": round(self.duration_s, 3),
            "targets": [t.summary() for t in self.targets],
            "frames_without_person": self.frames_without_person,
            "stage_ms": {k: round(v, 3) for k, v in self.stage_ms.items()},
            "rejected": self.rejected,
            "warnings": self.warnings,
        }


class _StageTimer:
    """Wall-clock seconds per stage and, beside them, the CPU seconds of the thread that ran it.

    On a shared machine the wall clock counts the other processes too; the thread's CPU time does
    not, so the benchmark reports both. The CPU clock is read per thread, so the timer works from the
    segmentation thread and the main thread at once (each ``add`` pairs with that thread's start)."""

    def __init__(self) -> None:
        self.total: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._cpu_start = threading.local()

    def start(self) -> float:
        self._cpu_start.value = time.thread_time()
        return time.perf_counter()

    def add(self, stage: str, started: float) -> float:
        now, cpu = time.perf_counter(), time.thread_time()
        self.total[stage] = self.total.get(stage, 0.0) + (now - started)
        begun = getattr(self._cpu_start, "value", None)
        if begun is not None:
            self.cpu[stage] = self.cpu.get(stage, 0.0) + (cpu - begun)
        self._cpu_start.value = cpu
        return now


def box_iou(a: tuple[int, int, int, int] | list[int], b: tuple[int, int, int, int] | list[int]) -> float:
    """Intersection over union of two boxes (u0, v0, u1, v1), inclusive."""
    w = min(a[2], b[2]) - max(a[0], b[0]) + 1
    h = min(a[3], b[3]) - max(a[1], b[1]) + 1
    if w <= 0 or h <= 0:
        return 0.0
    area_a = (a[2] - a[0] + 1) * (a[3] - a[1] + 1)
    area_b = (b[2] - b[0] + 1) * (b[3] - b[1] + 1)
    return w * h / (area_a + area_b - w * h)


def target_in_box(targets: list[TargetResult], bbox: tuple[int, int, int, int] | None,
                  min_iou: float = 0.1) -> TargetResult | None:
    """The target whose first-frame box overlaps ``bbox`` best (e.g. the simulator's true person); None if none does."""
    if not targets or bbox is None:
        return None
    best = max(targets, key=lambda t: box_iou(t.bbox_px, bbox))
    return best if box_iou(best.bbox_px, bbox) > min_iou else None


def _relative_pose(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


class Analyzer:
    """Feed frames with :meth:`process`, then :meth:`result`. One instance per recording."""

    def __init__(self, config: PipelineConfig = PipelineConfig(), segmenter: Any = None) -> None:
        self.config = config
        if segmenter is None and not config.truth_masks:
            from pipeline.segmentation_model import PersonSegmenter

            segmenter = PersonSegmenter(config.model)
        self.segmenter = segmenter
        self.tracker = InstanceTracker()
        self.tracks: dict[int, TargetTrack] = {}
        self.timer = _StageTimer()
        self.frames = 0
        self.frames_without_person = 0
        self.first_stamp: int | None = None
        self.last_stamp: int | None = None
        self.warnings: list[str] = []
        self._probability: np.ndarray | None = None
        self._model_stamp: int | None = None
        self._last_parts: list[np.ndarray] = []
        self.model_runs = 0
        """Frames the segmentation model ran on (the others reused its probability)."""
        self._seen: dict[int, int] = {}
        self._rejected: dict[int, dict[str, Any]] = {}
        """Track id → why it is not a person, and the count of its sightings when that was judged."""

    # -- stage 1: who is where ----------------------------------------------------------------
    def segment(self, frame: DepthFrame) -> list[np.ndarray]:
        """Person masks of one frame, not yet tracked. Call it in frame order from one thread at a time (the
        pipeline runs it one frame ahead in a worker thread); it keeps the model's last probability.

        The model (and its CLAHE input) runs only when its last run is ``model_interval_s`` old; frames in
        between threshold that probability and split it on their *own* depth: the depth-edge cut, the
        depth band and the completion over the depth surface move the mask onto where the person is now
        (the base moves a person by about a pixel in 0.1 s). A frame whose people no longer overlap the
        previous frame's by ``reuse_min_iou``, or whose count of people changed, is segmented afresh. A
        gap in the frames (live analysis skipping) is older than the interval, so the model runs.

        Measured with ``model_interval_s=0.09`` (30 Hz): segmentation 5.3 → 1.8 ms of CPU a frame on the
        60 s bench trial, but ``rig bench accuracy --quick --rate 30`` moved MICP's median error from 0.83
        to 1.12 % (5 of 9 cells worse, at 4 m the most: 0.53 → 1.42 % at 20 cm/s, relocks 4 → 29 at
        10 cm/s), and on three people at 3 m the tracks fragmented until none was long enough to report.
        So the default runs the model on every frame (``model_interval_s=0``) and this is opt-in.
        """
        cfg = self.config.segmentation
        started = self.timer.start()
        if self.config.truth_masks:
            if frame.instances is None:
                raise RigError(f"frame {frame.index}: no simulator instance masks in this recording")
            labels = frame.instances
            parts = [(labels == k) & (frame.depth_m > 0) for k in np.unique(labels) if k != 0]
            parts = [p for p in parts if p.sum() >= cfg.min_pixels]
            self.timer.add("segment", started)
            return parts
        fresh = self._model_due(frame)
        if fresh:
            self._run_model(frame)
        started = self.timer.add("segment", started)
        parts = self._split(frame)
        if not fresh and self._moved_on(parts):
            started = self.timer.add("instances", started)
            self._run_model(frame)
            started = self.timer.add("segment", started)
            parts = self._split(frame)
        self.timer.add("instances", started)
        self._last_parts = parts
        return parts

    def _model_due(self, frame: DepthFrame) -> bool:
        cfg = self.config.segmentation
        if self._probability is None or self._model_stamp is None or self._probability.shape != frame.depth_m.shape:
            return True
        age_s = (frame.stamp_ns - self._model_stamp) * 1e-9
        return not 0 <= age_s < cfg.model_interval_s

    def _run_model(self, frame: DepthFrame) -> None:
        cfg = self.config.segmentation
        probability = segment_probability(frame.depth_m, self.segmenter, cfg)
        if self._probability is not None and self._probability.shape == probability.shape and cfg.temporal_weight < 1:
            probability = cfg.temporal_weight * probability + (1 - cfg.temporal_weight) * self._probability
        self._probability = probability
        self._model_stamp = frame.stamp_ns
        self.model_runs += 1

    def _split(self, frame: DepthFrame) -> list[np.ndarray]:
        cfg = self.config.segmentation
        assert self._probability is not None
        return split_instances(person_mask(self._probability, frame.depth_m, cfg), frame.depth_m, cfg,
                               self._probability, frame.intrinsics)

    def _moved_on(self, parts: list[np.ndarray]) -> bool:
        """Whether masks split from a reused probability no longer match the previous frame's people."""
        last = self._last_parts
        if len(parts) != len(last):
            return True
        boxes = [mask_box(p) for p in last]
        for part in parts:
            box = mask_box(part)
            if max((mask_iou(part, other, box, other_box) for other, other_box in zip(last, boxes)), default=0.0) \
                    < self.config.segmentation.reuse_min_iou:
                return True
        return False

    # -- stages 2–4 per person ----------------------------------------------------------------
    def _start_track(self, inst: PersonInstance, frame: DepthFrame) -> TargetTrack | None:
        points, pixels = person_cloud(frame.depth_m, inst.mask, frame.intrinsics, self.config.reference_cloud)
        if len(points) < 200:
            return None
        verdict = judge(points, top_visible=inst.bbox_px[1] > 2, config=self.config.shape)
        body = upper_body(points, self.config.upper_body_m)
        points, pixels = points[body], pixels[body]
        judged = self._rejected.get(inst.track_id)
        # Each check votes; a candidate becomes a target once its passes outnumber its failures, so one lucky
        # frame of a plant whose top looks narrow does not make it a person.
        tally = (judged["tally"] if judged else 0) + (1 if verdict.person else -1)
        if tally < 1:
            self._rejected[inst.track_id] = {
                "track_id": inst.track_id, "bbox_px": list(inst.bbox_px), "frame": frame.index,
                # A pass that leaves the tally below 1 follows a failure: that failure is still the reason.
                "reason": judged["reason"] if verdict.person else verdict.reason,
                "seen": self._seen[inst.track_id], "tally": tally}
            return None
        self._rejected.pop(inst.track_id, None)
        try:
            roi = select_roi(points, pixels, self.config.roi, frame.depth_m.shape)
        except RigError as exc:
            self.warnings.append(f"frame {frame.index}, person {inst.track_id}: {exc}")
            return None
        reference = ReferenceCloud(points, config=self.config.icp)
        return TargetTrack(
            track_id=inst.track_id, first_index=frame.index, first_bbox=inst.bbox_px, reference=reference,
            roi=roi, weights=roi_weights(roi, self.config.roi_weight), centroid=points.mean(axis=0),
        )

    def _lost(self, pair: PairResult, track: TargetTrack) -> bool:
        rc = self.config.relock
        fi, fm = pair.icp.fitness, pair.micp.fitness
        if min(fi, fm) < rc.min_fitness or min(fi, fm) < rc.fitness_ratio * max(fi, fm):
            return True
        return max(_relative_pose(pair.icp.transform, track.last_icp),
                   _relative_pose(pair.micp.transform, track.last_micp)) > rc.max_step_m

    def _register(self, track: TargetTrack, source: np.ndarray) -> PairResult | None:
        """ICP and MICP from the previous frame's transforms; re-seeded if that lost lock. None: frame unusable."""
        try:
            init_icp, init_micp = track.warm_starts()
            pair: PairResult | None = register_pair(track.reference, None, track.weights, source, init_icp, init_micp)
        except RigError:
            pair = None
        if pair is not None and not self._lost(pair, track):
            return pair
        # Re-seed both from the centroid offset: the base moves along z, so the centroid
        # shift is a start from which ICP converges again.
        seed = np.eye(4)
        seed[:3, 3] = track.centroid - source.mean(axis=0)
        try:
            retry = register_pair(track.reference, None, track.weights, source, seed, seed)
        except RigError:
            retry = None
        best = pair
        if retry is not None and (pair is None or min(retry.icp.fitness, retry.micp.fitness)
                                  > min(pair.icp.fitness, pair.micp.fitness)):
            track.reseeds += 1
            best = retry
        if best is None or self._lost_for_good(best):
            track.failed += 1
            return None
        return best

    def _lost_for_good(self, pair: PairResult) -> bool:
        rc = self.config.relock
        return min(pair.icp.fitness, pair.micp.fitness) < rc.min_fitness

    def process(self, frame: DepthFrame, parts: list[np.ndarray] | None = None) -> None:
        """Run the pipeline on one frame; ``parts`` are its masks if :meth:`segment` already ran."""
        if parts is None:
            parts = self.segment(frame)
        if self.first_stamp is None:
            self.first_stamp = frame.stamp_ns
        self.last_stamp = frame.stamp_ns
        self.frames += 1
        t_s = (frame.stamp_ns - self.first_stamp) * 1e-9
        started = self.timer.start()
        instances = self.tracker.update(parts, frame.depth_m, frame.intrinsics)
        self.timer.add("track", started)
        if not instances:
            self.frames_without_person += 1
            return
        for inst in instances:
            track = self.tracks.get(inst.track_id)
            self._seen[inst.track_id] = self._seen.get(inst.track_id, 0) + 1
            if track is None and self._seen[inst.track_id] < self.config.reference_after_frames:
                continue
            judged = self._rejected.get(inst.track_id)
            if track is None and judged is not None and self._seen[inst.track_id] - judged["seen"] < self.config.recheck_frames:
                continue
            if track is None:
                started = self.timer.start()
                new = self._start_track(inst, frame)
                self.timer.add("reference", started)
                if new is not None:
                    self.tracks[inst.track_id] = new
                    new.t_s.append(t_s)
                    new.icp.append(np.zeros(3))
                    new.micp.append(np.zeros(3))
                    new.icp_rotation.append(np.eye(3))
                    new.micp_rotation.append(np.eye(3))
                    new.icp_fitness.append(1.0)
                    new.micp_fitness.append(1.0)
                    new.direct.append(baselines.direct_roi_depth(new.reference, new.roi, new.reference.points)
                                      if self.config.baselines else float("nan"))
                continue
            started = self.timer.start()
            source, _ = person_cloud(frame.depth_m, inst.mask, frame.intrinsics, self.config.source_cloud)
            source = source[upper_body(source, self.config.upper_body_m)]
            started = self.timer.add("cloud", started)
            if len(source) < 50:
                continue
            pair = self._register(track, source)
            started = self.timer.add("register", started)
            if pair is None:
                continue
            track.accept(pair)
            track.t_s.append(t_s)
            track.icp.append(pair.icp.translation)
            track.micp.append(pair.micp.translation)
            track.icp_rotation.append(pair.icp.transform[:3, :3])
            track.micp_rotation.append(pair.micp.transform[:3, :3])
            track.icp_fitness.append(pair.icp.fitness)
            track.micp_fitness.append(pair.micp.fitness)
            if self.config.baselines:
                aligned = source @ pair.icp.transform[:3, :3].T + pair.icp.transform[:3, 3]
                track.direct.append(baselines.direct_roi_depth(track.reference, track.roi, aligned))
                self.timer.add("baselines", started)

    def _finish(self, track: TargetTrack) -> TargetResult:
        t = np.asarray(track.t_s)
        icp, micp = np.asarray(track.icp), np.asarray(track.micp)
        cfg = self.config
        roi_points, roi_normals = track.reference.points[track.roi], track.reference.normals[track.roi]
        centroid = roi_points.mean(axis=0)
        icp_r, micp_r = np.asarray(track.icp_rotation), np.asarray(track.micp_rotation)
        axes = {}
        for name in projection.PROJECTIONS:
            icp_n, micp_n = (projection.translations_for(name, tr, rot, centroid) for tr, rot in ((icp, icp_r), (micp, micp_r)))
            axes[name] = projection.projection_axis(name, t, icp_n, micp_n, roi_points, roi_normals, cfg.rate)
            if name == cfg.projection:
                icp_y, micp_y = projection.project(icp_n, axes[name]), projection.project(micp_n, axes[name])
        return TargetResult(
            id=-1, track_id=track.track_id, bbox_px=track.first_bbox, frames=len(t), reseeds=track.reseeds, failed_frames=track.failed,
            roi_points=int(track.roi.sum()), reference_points=len(track.reference),
            t_s=t, icp_translation=icp, micp_translation=micp,
            micp=respiration.estimate(t, respiration.eq4_signal(icp_y, micp_y, signed=cfg.signed), cfg.rate),
            micp_abs=respiration.estimate(t, respiration.eq4_signal(icp_y, micp_y, signed=not cfg.signed), cfg.rate),
            icp_only=respiration.estimate(t, baselines.icp_only_signal(icp[:, 2]), cfg.rate) if cfg.baselines else None,
            direct=respiration.estimate(t, np.asarray(track.direct), cfg.rate) if cfg.baselines else None,
            axes=axes, icp_rotation=icp_r, micp_rotation=micp_r, roi_centroid=centroid,
        )

    def result(self) -> AnalysisResult:
        duration = 0.0 if self.first_stamp is None else (self.last_stamp - self.first_stamp) * 1e-9
        keep = [tr for tr in self.tracks.values() if len(tr.t_s) >= max(10, self.config.min_track_share * self.frames)]
        results = [self._finish(tr) for tr in sorted(keep, key=lambda tr: tr.first_bbox[0])]
        for i, r in enumerate(results):
            r.id = i
            r.tracked_share = r.frames / max(self.frames, 1)
        rejected = [{k: v for k, v in r.items() if k not in ("seen", "tally")} for tid, r in sorted(self._rejected.items())
                    if tid not in self.tracks and self._seen.get(tid, 0) >= max(10, self.config.min_track_share * self.frames)]
        stage_ms = {k: v * 1e3 / max(self.frames, 1) for k, v in self.timer.total.items()}
        warnings = list(self.warnings)
        if self.frames_without_person:
            warnings.append(f"{self.frames_without_person} of {self.frames} frames had no person and were skipped")
        for r in rejected:
            warnings.append(f"not a person, not reported: the candidate at {tuple(r['bbox_px'])} (frame {r['frame']}): "
                            f"{r['reason']}")
        stage_cpu_ms = {k: v * 1e3 / max(self.frames, 1) for k, v in self.timer.cpu.items()}
        return AnalysisResult(self.frames, duration, results, self.frames_without_person, stage_ms, warnings,
                              start_ns=self.first_stamp, stage_cpu_ms=stage_cpu_ms, model_frames=self.model_runs,
                              rejected=rejected)


def analyze_frames(frames: Iterable[DepthFrame], config: PipelineConfig = PipelineConfig(), segmenter: Any = None,
                   progress: Any = None, parallel: bool = True) -> AnalysisResult:
    """Run the pipeline over ``frames``.

    With ``parallel``, a worker thread reads (decodes) frame k + 1 and segments
    it while the main thread builds the clouds of frame k and registers them
    (onnxruntime, OpenCV and the numba loops release the GIL): 55.6 vs 43.8
    frames/s serial on 2 cores with segmentation alone in the worker. Decoding
    moved there too (0.6 ms a frame): after the other speed-ups the two
    threads' shares are about equal (bench trial, CPU a frame: reading and
    segmentation 7.0 ms, clouds and registration 7.0). The clouds in the
    worker were measured too: better only when the model skips frames
    (``model_interval_s``). A segmentation
    *process* was no faster (44.4 frames/s): the frames' copies between
    processes cost what the second interpreter lock gains.
    """
    analyzer = Analyzer(config, segmenter)
    tick = progress or (lambda: None)
    if not parallel:
        for frame in frames:
            analyzer.process(frame)
            tick()
        return analyzer.result()
    source = iter(frames)

    def ahead() -> tuple[DepthFrame, list[np.ndarray]] | None:
        # Only this one worker thread advances the iterator, one call at a time.
        frame = next(source, None)
        return None if frame is None else (frame, analyzer.segment(frame))

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="segment") as threads:
        pending = threads.submit(ahead)
        while (item := pending.result()) is not None:
            pending = threads.submit(ahead)
            analyzer.process(*item)
            tick()
    return analyzer.result()


def frames_from(path: Path) -> tuple[Iterable[DepthFrame], int | None, Callable[[], list[str]]]:
    """Depth frames of an MCAP recording or a Stray Scanner folder, their count if known, and a function
    giving, once the frames were read, the notes on frames that could not be (a capture's missing PNGs)."""
    from rig import recording

    if path.is_dir():
        from rig.importers.strayscanner import iter_strayscanner_frames, read_capture

        capture = read_capture(path)

        def skipped() -> list[str]:
            if not capture.skipped:
                return []
            named = ", ".join(f"{s.frame_id:06d} ({s.reason})" for s in capture.skipped[:20])
            more = f" and {len(capture.skipped) - 20} more" if len(capture.skipped) > 20 else ""
            return [f"{len(capture.skipped)} of {len(capture.frame_ids)} frames could not be read and were "
                    f"left out: {named}{more}"]

        return iter_strayscanner_frames(capture), len(capture.frame_ids), skipped
    info = recording.read_info(path)
    return recording.iter_depth_frames(path), info.topics.get(topics.DEPTH), list

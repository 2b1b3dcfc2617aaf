"""The pipeline's speed measures change nothing they claim not to change (issue 11, item 3).

Each shortcut is held against the slow, obvious computation: the voxel-grid neighbours against a
k-d tree, SOR against Open3D's, the outlier certificate against true distances, the box-bounded
instance split against the whole-frame one, the pipelined run against the serial one; the one
approximation (the segmentation model on fewer frames) against the model on every frame.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from drivers.sim.scene import scene_for_trial
from drivers.sim.sensors import L515
from pipeline import grid_knn
from pipeline.analyze import Analyzer, PipelineConfig, analyze_frames
from pipeline.micp import ReferenceCloud
from pipeline.pointcloud import statistical_outlier_removal
from pipeline.segmentation import (SegmentationConfig, fill_dropouts, mask_iou, person_mask, segment_probability,
                                   split_instances)
from rig.bench.seated_person import person_at, render_seated_person
from rig.recording import DepthFrame
from rig.simulate import iter_simulated_frames

needs_numba = pytest.mark.skipif(not grid_knn.AVAILABLE, reason="the voxel grid needs numba")


@pytest.fixture(scope="module")
def person_points() -> np.ndarray:
    return render_seated_person(person_at(2.0), depth_noise_m=0.002, rng=np.random.default_rng(7)).points


@pytest.fixture(scope="module")
def segmenter():
    from pipeline.segmentation_model import PersonSegmenter

    return PersonSegmenter()


# ------------------------------------------------------------------ neighbours


@needs_numba
@pytest.mark.parametrize(("spread_m", "k"), [(0.003, 1), (0.003, 4), (0.05, 4), (0.0, 10), (0.0, 16)])
def test_voxel_grid_gives_the_exact_k_nearest(person_points, spread_m, k):
    rng = np.random.default_rng(int(spread_m * 1e4) + k)
    queries = person_points[rng.integers(0, len(person_points), 1500)] + rng.normal(0, spread_m, (1500, 3))
    indices, squared, unresolved = grid_knn.VoxelGrid(person_points, k).knn(queries, k)
    distances, expected = cKDTree(person_points).query(queries, k)
    assert not unresolved.any()
    np.testing.assert_allclose(np.sqrt(squared), distances.reshape(len(queries), k), rtol=0, atol=1e-12)
    assert (indices == expected.reshape(len(queries), k)).mean() > 0.999  # only exact ties may differ


@needs_numba
def test_voxel_grid_leaves_far_points_to_the_caller_or_answers_them_exactly(person_points):
    far = person_points[:50] + [0.8, 0.0, 0.3]
    grid = grid_knn.VoxelGrid(person_points, 4)
    _, _, unresolved = grid.knn(far, 4, max_shells=3)
    assert unresolved.all()
    _, squared, unresolved = grid.knn(far, 4)
    assert not unresolved.any()
    np.testing.assert_allclose(np.sqrt(squared), cKDTree(person_points).query(far, 4)[0], rtol=0, atol=1e-12)


def test_outlier_certificate_never_drops_a_correspondence(person_points):
    reference = ReferenceCloud(person_points)
    rng = np.random.default_rng(2)
    queries = person_points[rng.integers(0, len(person_points), 100_000)] + rng.normal(0, 0.06, (100_000, 3))
    queries = np.vstack([queries, person_points[:100] + [2.0, 0.0, 0.0]])  # beyond the table, too
    nearest = cKDTree(person_points).query(queries)[0]
    for gate in (0.02, 0.05, 0.15):
        far = reference._far.far(queries, gate)
        assert not (far & (nearest <= gate)).any()
        assert far[-100:].all() and far.mean() > 0.001  # it does certify something


def test_k_nearest_of_the_reference_is_exact_near_and_far(person_points):
    reference = ReferenceCloud(person_points)
    rng = np.random.default_rng(3)
    queries = np.vstack([person_points[::7] + rng.normal(0, 0.004, person_points[::7].shape),
                         person_points[:30] + [0.0, 0.0, 0.5]])
    indices, squared = reference.k_nearest(queries, 4)
    distances, _ = cKDTree(person_points).query(queries, 4)
    np.testing.assert_allclose(np.sqrt(squared), distances, rtol=0, atol=1e-12)


@pytest.mark.parametrize(("neighbours", "outliers"), [(10, 0), (10, 40), (16, 40)])
def test_sor_keeps_exactly_what_open3d_keeps(person_points, neighbours, outliers):
    rng = np.random.default_rng(neighbours + outliers)
    cloud = person_points[np.linspace(0, len(person_points) - 1, 2000).astype(int)]
    cloud = np.vstack([cloud, cloud[rng.integers(0, len(cloud), outliers)] + rng.normal(0, 0.05, (outliers, 3))])
    _, kept = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud)).remove_statistical_outlier(neighbours, 2.0)
    expected = np.zeros(len(cloud), bool)
    expected[np.asarray(kept)] = True
    keep = statistical_outlier_removal(cloud, neighbours, 2.0)
    np.testing.assert_array_equal(keep, expected)
    assert outliers == 0 or not keep[-outliers:].all()


# ------------------------------------------------------------- instance split


def _split_whole_frame(mask, depth_m, config, probability, intrinsics):
    """The instance split as it was written before the box-bounded version: the oracle."""

    def complete(part):
        vs, us = np.nonzero(part)
        h, w = vs.max() - vs.min() + 1, us.max() - us.min() + 1
        up, side, down = config.completion_grow
        v0, v1 = max(int(vs.min() - up * h), 0), min(int(vs.max() + down * h), part.shape[0] - 1)
        u0, u1 = max(int(us.min() - side * w), 0), min(int(us.max() + side * w), part.shape[1] - 1)
        window = (slice(v0, v1 + 1), slice(u0, u1 + 1))
        seed, depth = part[window], depth_m[window]
        median = float(np.median(depth[seed]))
        region = (depth > 0) & (np.abs(depth - median) < config.depth_band_m)
        d = np.where(region | seed, fill_dropouts(depth), 0.0).astype(np.float32)
        cut = region | seed
        cut[:, 1:] &= ~(np.abs(np.diff(d, axis=1)) > config.completion_step_m)
        cut[1:, :] &= ~(np.abs(np.diff(d, axis=0)) > config.completion_step_m)
        _, labels = cv2.connectedComponents(cut.astype(np.uint8), connectivity=8)
        touching = np.unique(labels[seed & cut])
        out = part.copy()
        out[window] |= np.isin(labels, touching[touching > 0]) & region
        return out

    d = np.where(mask, fill_dropouts(depth_m), 0.0).astype(np.float32)
    cut = mask.copy()
    cut[:, 1:] &= ~(np.abs(np.diff(d, axis=1)) > config.depth_edge_m)
    cut[1:, :] &= ~(np.abs(np.diff(d, axis=0)) > config.depth_edge_m)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(cut.astype(np.uint8), connectivity=4)
    parts = []
    for label in np.argsort(-stats[1:, cv2.CC_STAT_AREA]) + 1:
        area = stats[label, cv2.CC_STAT_AREA]
        if area < config.min_pixels or (parts and area < config.min_share_of_largest * parts[0].sum()):
            break
        part = (labels == label) & (depth_m > 0)
        if part.sum() < config.min_pixels:
            continue
        median = float(np.median(depth_m[part]))
        part &= depth_m < median + config.depth_band_m
        if float(probability[part].mean()) < config.min_mean_probability:
            continue
        part = complete(part)
        vs, us = np.nonzero(part)
        width = (us.max() - us.min() + 1) * median / intrinsics[0, 0]
        height = (vs.max() - vs.min() + 1) * median / intrinsics[1, 1]
        if config.width_m[0] <= width <= config.width_m[1] and config.height_m[0] <= height <= config.height_m[1]:
            parts.append(part)
    return parts


@pytest.mark.parametrize(("people", "distance_m", "t_s"), [(1, 2.0, 0.0), (2, 2.5, 3.0), (3, 3.0, 1.0), (1, 1.0, 2.0)])
def test_box_bounded_instance_split_equals_the_whole_frame_one(segmenter, people, distance_m, t_s):
    frame = scene_for_trial(distance_m, 0.2, people, seed=people).render(L515, t_s)
    depth = L515.to_raw(frame.depth_m).astype(np.float32) * np.float32(L515.depth_unit_m)
    cfg = SegmentationConfig()
    probability = segment_probability(depth, segmenter, cfg)
    mask = person_mask(probability, depth, cfg)
    ours = split_instances(mask, depth, cfg, probability, L515.intrinsics)
    oracle = _split_whole_frame(mask, depth, cfg, probability, L515.intrinsics)
    assert len(ours) == len(oracle) >= 1
    for a, b in zip(ours, oracle):
        np.testing.assert_array_equal(a, b)


def test_mask_iou_in_the_boxes_equals_the_whole_frame_count():
    rng = np.random.default_rng(4)
    for _ in range(50):
        a, b = np.zeros((60, 80), bool), np.zeros((60, 80), bool)
        for m in (a, b):
            v, u = rng.integers(0, 50), rng.integers(0, 70)
            m[v:v + rng.integers(1, 20), u:u + rng.integers(1, 20)] = True
        box = [(int(np.nonzero(m.any(0))[0][0]), int(np.nonzero(m.any(1))[0][0]), int(np.nonzero(m.any(0))[0][-1]),
                int(np.nonzero(m.any(1))[0][-1])) for m in (a, b)]
        assert mask_iou(a, b, box[0], box[1]) == pytest.approx(mask_iou(a, b), abs=1e-15)


# ------------------------------------------------------- model on fewer frames


class _CountingSegmenter:
    """A stand-in model that answers with the simulator's people (set before each frame) and counts its calls."""

    def __init__(self) -> None:
        self.calls = 0
        self.truth: np.ndarray | None = None

    def predict(self, rgb: np.ndarray) -> np.ndarray:
        self.calls += 1
        assert self.truth is not None and self.truth.shape == rgb.shape[:2]
        return (self.truth > 0).astype(np.float32)


def _segment_all(analyzer: Analyzer, frames: list[DepthFrame]) -> None:
    for frame in frames:
        analyzer.segmenter.truth = frame.instances
        analyzer.segment(frame)


def _frames(rate_hz: float, duration_s: float, people: int = 1, distance_m: float = 2.0) -> list[DepthFrame]:
    scene = scene_for_trial(distance_m, 0.2, people, rate_bpm=15.0, seed=9)
    return list(iter_simulated_frames(scene, L515, rate_hz, duration_s))


def test_the_model_runs_every_interval_and_after_a_gap():
    frames = _frames(30.0, 2.0)
    every_third = PipelineConfig(baselines=False, segmentation=SegmentationConfig(model_interval_s=0.09))
    analyzer = Analyzer(every_third, segmenter=_CountingSegmenter())
    _segment_all(analyzer, frames[:30])
    assert 10 <= analyzer.model_runs <= 11  # frames 0, 3, …, 27 (one more if a reused mask moved on)
    assert analyzer.segmenter.calls == analyzer.model_runs
    runs = analyzer.model_runs
    _segment_all(analyzer, frames[45:46])  # live analysis skipping 15 frames: the probability is 0.5 s old
    assert analyzer.model_runs == runs + 1
    every = Analyzer(PipelineConfig(baselines=False), segmenter=_CountingSegmenter())  # the default: every frame
    _segment_all(every, frames[:10])
    assert every.model_runs == 10
    ten_hz = Analyzer(every_third, segmenter=_CountingSegmenter())
    _segment_all(ten_hz, _frames(10.0, 1.0))
    assert ten_hz.model_runs == 10  # 0.1 s apart: every frame


def test_a_reused_probability_that_no_longer_fits_is_segmented_afresh():
    """A person who appears between model runs (the count changes) makes the model run on that frame."""
    frames = _frames(30.0, 0.2, people=2, distance_m=2.5)
    no_averaging = SegmentationConfig(temporal_weight=1.0, model_interval_s=0.09)  # else a new person needs two runs
    analyzer = Analyzer(PipelineConfig(baselines=False, segmentation=no_averaging), segmenter=_CountingSegmenter())
    first = frames[0].instances.copy()
    first[first == 2] = 0  # the model misses the second person on frame 0 …
    analyzer.segmenter.truth = first
    assert len(analyzer.segment(frames[0])) == 1
    analyzer.segmenter.truth = frames[1].instances  # … sees both on frame 1, which was due for reuse
    assert len(analyzer.segment(frames[1])) == 1 and analyzer.model_runs == 1  # same count: reused
    analyzer._last_parts = []  # pretend frame 1 had nobody: the count changes on frame 2
    analyzer.segmenter.truth = frames[2].instances
    assert len(analyzer.segment(frames[2])) == 2 and analyzer.model_runs == 2


@pytest.mark.slow
def test_model_on_every_third_frame_keeps_masks_and_rate(segmenter):
    """30 Hz, 20 cm/s at 2 m: the masks between model runs overlap the every-frame masks, the rate agrees."""
    frames = _frames(30.0, 30.0)
    results, masks = {}, {}
    for interval in (0.0, 0.09):
        analyzer = Analyzer(PipelineConfig(segmentation=SegmentationConfig(model_interval_s=interval)), segmenter)
        masks[interval] = []
        for frame in frames:
            parts = analyzer.segment(frame)
            masks[interval].append(max(parts, key=np.count_nonzero) if parts else None)
            analyzer.process(frame, parts)
        results[interval] = analyzer.result()
        if interval:
            assert analyzer.model_runs < 0.45 * len(frames)
    overlaps = [mask_iou(a, b) for a, b in zip(masks[0.0], masks[0.09]) if a is not None and b is not None]
    assert np.median(overlaps) > 0.98 and np.percentile(overlaps, 2) > 0.85
    (every,), (fewer,) = results[0.0].targets, results[0.09].targets
    assert abs(fewer.micp.rate_bpm - every.micp.rate_bpm) < 0.02 * every.micp.rate_bpm
    chest = scene_for_trial(2.0, 0.2, 1, rate_bpm=15.0, seed=9).people[0].breathing.chest(fewer.micp.t_s)
    assert np.corrcoef(fewer.micp.signal_m, chest - chest.mean())[0, 1] > 0.6


def test_pipelined_run_equals_the_serial_run():
    frames = _frames(30.0, 3.0, people=2, distance_m=2.5)
    config = PipelineConfig(truth_masks=True)
    serial = analyze_frames(frames, config, parallel=False)
    pipelined = analyze_frames(frames, config, parallel=True)
    assert len(serial.targets) == len(pipelined.targets) == 2
    for a, b in zip(serial.targets, pipelined.targets):
        np.testing.assert_array_equal(a.icp_translation, b.icp_translation)
        np.testing.assert_array_equal(a.micp_translation, b.micp_translation)


# -------------------------------------------------------------------- bench


def test_bench_speed_reports_a_row_per_scene(tmp_path):
    from pipeline.models.registry import default_model_path

    for built in default_model_path().parent.iterdir():  # $RIG_CACHE_DIR holds the models, …/bench the trials
        (tmp_path / built.name).symlink_to(built)
    run = subprocess.run([sys.executable, "-m", "rig.cli", "bench", "speed", "--duration", "1", "--people", "1", "3",
                          "--json"], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "RIG_CACHE_DIR": str(tmp_path)})
    assert run.returncode in (0, 1), run.stderr
    report = json.loads(run.stdout)
    rows = report["scenes"]
    assert [r["people"] for r in rows] == [1, 3] and report["fps"] == rows[0]["fps"]
    for row in rows:
        assert row["frames"] == 30 and row["fps"] > 0 and row["model_frames"] <= row["frames"]
        assert set(row["stages_cpu_ms"]) >= {"segment", "instances", "cloud", "register"}
        assert row["goal_met"] == (row["fps"] >= row["goal_fps"])
    assert run.returncode == (0 if all(r["goal_met"] for r in rows) else 1)


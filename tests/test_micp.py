"""Weighted point-to-plane ICP / MICP (pipeline.micp) on rendered seated-person clouds."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from pipeline import micp
from pipeline.micp import (
    ICPConfig,
    ReferenceCloud,
    RobustKernel,
    _NearestNeighbours,
    constant_velocity_init,
    register,
    register_pair,
    rigid_transform,
    roi_weights,
)
from rig.bench.seated_person import person_at, render_seated_person
from rig.errors import RigError

DISTANCE_M = 2.0


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos_angle = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, cos_angle))))


@pytest.fixture(scope="module")
def first_frame():
    return render_seated_person(person_at(DISTANCE_M), depth_noise_m=0.002, rng=np.random.default_rng(7))


@pytest.fixture(scope="module")
def reference(first_frame) -> ReferenceCloud:
    return ReferenceCloud(first_frame.points)


# ---------------------------------------------------------------- accuracy


@pytest.mark.parametrize(
    ("rotation_deg", "translation_m"),
    [
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.05)),
        ((2.0, 0.0, 0.0), (0.0, 0.03, -0.02)),
        ((0.0, -1.5, 1.0), (0.04, -0.01, 0.03)),
        ((0.8, 0.8, -2.0), (-0.03, 0.02, 0.0)),
    ],
)
def test_recovers_known_rigid_transform(reference, rotation_deg, translation_m):
    """Source = the reference points moved by inv(T): T comes back to well under 0.2 mm / 0.01 deg."""
    truth = rigid_transform(rotation_deg, translation_m)
    inverse = np.linalg.inv(truth)
    source = reference.points @ inverse[:3, :3].T + inverse[:3, 3]
    # A 2 degree turn about the camera swings a person at 2 m by 7 cm: widen the gate.
    result = register(reference, source, config=ICPConfig(max_correspondence_m=0.15))
    assert result.converged
    assert np.abs(result.translation - truth[:3, 3]).max() < 1e-6
    assert rotation_error_deg(result.transform, truth) < 1e-4


def test_recovers_known_rigid_transform_through_noise(reference):
    """With fresh 1 mm noise on the source the cloud still lands within 0.2 mm of where it belongs.

    Lateral translation alone is not the measure here: a turn about the camera
    and a sideways shift look alike on a person 2 m away, so noise trades one
    for the other; z, and the placement of the points, stay sharp.
    """
    truth = rigid_transform((0.0, -1.5, 1.0), (0.04, -0.01, 0.03))
    inverse = np.linalg.inv(truth)
    rng = np.random.default_rng(1)
    source = reference.points @ inverse[:3, :3].T + inverse[:3, 3] + rng.normal(0, 0.001, reference.points.shape)
    result = register(reference, source, config=ICPConfig(max_correspondence_m=0.15))
    assert abs(result.translation_z - truth[2, 3]) < 0.05e-3
    clean = reference.points @ inverse[:3, :3].T + inverse[:3, 3]
    misplacement = (clean @ result.transform[:3, :3].T + result.transform[:3, 3]) - reference.points
    assert np.sqrt(np.mean(np.sum(misplacement**2, axis=1))) < 0.2e-3


def test_device_moving_toward_person_gives_positive_translation_z(reference):
    """Sign convention: T maps the current frame into the reference; approach by d gives +d."""
    approach_m = 0.03
    frame = render_seated_person(person_at(DISTANCE_M - approach_m), rng=np.random.default_rng(2))
    result = register(reference, frame.points)
    assert result.translation_z == pytest.approx(approach_m, abs=0.5e-3)
    assert result.fitness > 0.95


@pytest.mark.parametrize("kernel", [None, RobustKernel("tukey", 0.02), RobustKernel("huber", 0.003)])
def test_all_weights_one_matches_open3d_point_to_plane(reference, kernel):
    """With w = 1 the solver is Open3D's TransformationEstimationPointToPlane (same NN gate, normals)."""
    truth = rigid_transform((0.5, -0.7, 0.3), (0.012, -0.008, 0.025))
    frame = render_seated_person(np.linalg.inv(truth) @ person_at(DISTANCE_M), rng=np.random.default_rng(3))
    config = ICPConfig(max_source_points=None, robust_kernel=kernel, tolerance_m=1e-9, max_iterations=100)
    ours = register(reference, frame.points, config=config)

    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(reference.points)))
    target.normals = o3d.utility.Vector3dVector(np.array(reference.normals))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(frame.points))
    losses = {"tukey": o3d.pipelines.registration.TukeyLoss, "huber": o3d.pipelines.registration.HuberLoss}
    estimation = (
        o3d.pipelines.registration.TransformationEstimationPointToPlane()
        if kernel is None
        else o3d.pipelines.registration.TransformationEstimationPointToPlane(losses[kernel.kind](kernel.scale_m))
    )
    theirs = o3d.pipelines.registration.registration_icp(
        source,
        target,
        config.max_correspondence_m,
        np.eye(4),
        estimation,
        o3d.pipelines.registration.ICPConvergenceCriteria(1e-12, 1e-12, 100),
    )
    assert np.abs(ours.translation - theirs.transformation[:3, 3]).max() < 10e-6
    assert rotation_error_deg(ours.transform, theirs.transformation) < 1e-3
    assert ours.fitness == pytest.approx(theirs.fitness, abs=1e-3)
    assert ours.inlier_rmse == pytest.approx(theirs.inlier_rmse, rel=1e-3)


# ---------------------------------------------------------------- MICP physics


def _chest_displaced(displacement_m: float) -> np.ndarray:
    """The person at the reference pose with the chest/abdomen RoI pushed along +z (away)."""
    return render_seated_person(person_at(DISTANCE_M), breathing_m=displacement_m, rng=np.random.default_rng(4)).points


def test_micp_suppresses_chest_motion_that_icp_follows(reference, first_frame):
    pair = register_pair(reference, None, roi_weights(first_frame.roi, 0.2), _chest_displaced(0.005))
    # Chest away from the camera: mapping it back pulls ICP's z negative.
    assert pair.icp.translation_z < -0.05 * 0.005
    assert abs(pair.micp.translation_z) < 0.35 * abs(pair.icp.translation_z)
    assert pair.z_difference_m < -0.05 * 0.005


def test_icp_micp_difference_is_monotone_in_chest_displacement(reference, first_frame):
    weights = roi_weights(first_frame.roi, 0.2)
    displacements = [0.0, 0.001, 0.002, 0.003, 0.004, 0.005]
    differences = [register_pair(reference, None, weights, _chest_displaced(d)).z_difference_m for d in displacements]
    assert all(later < earlier for earlier, later in zip(differences, differences[1:])), differences
    # And close to linear, as a small-signal response should be: every 1 mm step moves it alike.
    steps = np.diff(differences)
    assert np.all(np.abs(steps - steps.mean()) < 0.25 * abs(steps.mean())), steps


def test_register_pair_equals_two_separate_registrations(reference, first_frame):
    """Lockstep and the shared nearest-neighbour cache change nothing: two distinct optimisations."""
    weights = roi_weights(first_frame.roi, 0.2)
    source = _chest_displaced(0.004)
    init_icp = rigid_transform((0.1, 0.0, 0.0), (0.0, 0.0, 0.004))
    init_micp = rigid_transform((0.0, 0.1, 0.0), (0.001, 0.0, 0.0))
    pair = register_pair(reference, None, weights, source, init_icp, init_micp)
    icp_alone = register(reference, source, init_icp)
    micp_alone = register(reference.with_weights(weights), source, init_micp)
    np.testing.assert_allclose(pair.icp.transform, icp_alone.transform, atol=1e-12)
    np.testing.assert_allclose(pair.micp.transform, micp_alone.transform, atol=1e-12)
    assert pair.icp.iterations == icp_alone.iterations and pair.micp.iterations == micp_alone.iterations


def test_nearest_neighbour_cache_is_exact(reference):
    """The certified reuse returns the brute-force nearest neighbour after every small move."""
    tree = cKDTree(reference.points)
    rng = np.random.default_rng(5)
    points = reference.points[::3] + rng.normal(0, 0.003, reference.points[::3].shape)
    neighbours = _NearestNeighbours(reference, len(points))
    for step in range(8):
        points = points + rng.normal(0, 0.0005, 3) + rng.normal(0, 0.0002, points.shape)
        indices = neighbours.update(points)
        distances, _ = tree.query(points)
        np.testing.assert_allclose(np.linalg.norm(points - reference.points[indices], axis=1), distances, rtol=0, atol=1e-12)
    assert neighbours.queried < 8 * len(points)  # and it did save queries


@pytest.mark.parametrize("kernel_code", [micp._NO_KERNEL, micp._HUBER, micp._TUKEY])
def test_compiled_and_numpy_arithmetic_agree(reference, kernel_code):
    """The numba loops (used when numba is installed) compute exactly the numpy formulas."""
    rng = np.random.default_rng(6)
    source = reference.points[::2] + rng.normal(0, 0.004, reference.points[::2].shape)
    transform = rigid_transform((0.3, -0.2, 0.1), (0.003, -0.002, 0.004))
    moved = micp._move_numpy(source, transform)
    np.testing.assert_allclose(micp._move_loop(source, transform), moved, rtol=0, atol=1e-15)

    anchors = moved + rng.normal(0, 0.001, moved.shape)
    indices, squared = reference.k_nearest(anchors, 4)
    margin_sq = ((np.sqrt(squared[:, -1]) - np.sqrt(squared[:, 0])) / 2) ** 2
    index_loop, index_numpy = np.zeros(len(moved), np.int64), np.zeros(len(moved), np.int64)
    stale_loop = micp._nearest_candidate_loop(moved, anchors, margin_sq, indices, reference.points, index_loop)
    stale_numpy = micp._nearest_candidate_numpy(moved, anchors, margin_sq, indices, reference.points, index_numpy)
    np.testing.assert_array_equal(stale_loop, stale_numpy)
    assert 0 < stale_loop.sum() < len(moved)  # both branches exercised
    np.testing.assert_array_equal(index_loop[~stale_loop], index_numpy[~stale_numpy])

    matched = reference.k_nearest(moved, 1)[0][:, 0]
    weights_sq = np.where(rng.random(len(reference)) < 0.3, 0.04, 1.0)
    args = (moved, matched, reference.points, reference.normals, weights_sq, 0.005**2, kernel_code, 0.002)
    loop, numpy_ = micp._normal_equations_loop(*args), micp._normal_equations_numpy(*args)
    assert 0 < loop[2] < len(moved)  # some pairs beyond the 5 mm gate
    np.testing.assert_allclose(loop[0], numpy_[0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(loop[1], numpy_[1], rtol=1e-10, atol=1e-15)
    assert loop[2] == numpy_[2]
    assert loop[3] == pytest.approx(numpy_[3], rel=1e-12) and loop[4] == pytest.approx(numpy_[4], rel=1e-12)


def test_numpy_fallback_gives_the_same_registration(reference, first_frame, monkeypatch):
    """Without numba the module runs the numpy formulas; the registration must not change."""
    weights = roi_weights(first_frame.roi, 0.2)
    source = _chest_displaced(0.003)
    compiled = register_pair(reference, None, weights, source)
    monkeypatch.setattr(micp, "_move", micp._move_numpy)
    monkeypatch.setattr(micp, "_nearest_candidate", micp._nearest_candidate_numpy)
    monkeypatch.setattr(micp, "_normal_equations", micp._normal_equations_numpy)
    fallback = register_pair(reference, None, weights, source)
    np.testing.assert_allclose(fallback.icp.transform, compiled.icp.transform, atol=1e-9)
    np.testing.assert_allclose(fallback.micp.transform, compiled.micp.transform, atol=1e-9)


def test_constant_velocity_init_repeats_the_last_motion():
    before = rigid_transform((0.0, 0.2, 0.0), (0.0, 0.0, 0.010))
    previous = rigid_transform((0.0, 0.4, 0.0), (0.0, 0.0, 0.017))
    predicted = constant_velocity_init(previous, before)
    step = np.linalg.inv(before) @ previous
    np.testing.assert_allclose(np.linalg.inv(previous) @ predicted, step, atol=1e-12)


# ---------------------------------------------------------------- bad input


def test_all_zero_weights_raise(first_frame, reference):
    zeros = np.zeros(len(first_frame.points))
    with pytest.raises(RigError, match="all weights are 0"):
        ReferenceCloud(first_frame.points, weights=zeros)
    with pytest.raises(RigError, match="all weights are 0"):
        reference.with_weights(zeros)
    with pytest.raises(RigError, match="all weights are 0"):
        register_pair(reference, None, zeros, first_frame.points)


def test_zero_weight_over_the_whole_overlap_raises(reference):
    """Only the thighs (y > 0.3 m) carry weight; a source of head and chest meets none of them."""
    weights = np.where(reference.points[:, 1] > 0.3, 1.0, 0.0)
    source = reference.points[reference.points[:, 1] < 0.0]
    with pytest.raises(RigError, match="every matched reference point has weight 0"):
        register(reference.with_weights(weights), source)


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((5, 3)), "5 points, need at least"),
        (np.zeros((100, 2)), r"expected an \(N, 3\) array"),
        (np.where(np.arange(300)[:, None] == 17, np.nan, np.random.default_rng(0).random((300, 3))), "point 17 is not finite"),
    ],
)
def test_bad_source_points_raise(reference, points, message):
    with pytest.raises(RigError, match=message):
        register(reference, points)


def test_bad_reference_input_raises(first_frame):
    points = first_frame.points.copy()
    points[42, 2] = np.inf
    with pytest.raises(RigError, match="reference points: point 42 is not finite"):
        ReferenceCloud(points)
    with pytest.raises(RigError, match="weights: weight 3 is -1.0"):
        ReferenceCloud(first_frame.points, weights=np.r_[1.0, 1.0, 1.0, -1.0, np.ones(len(points) - 4)])
    with pytest.raises(RigError, match="normals: normal 0 is zero"):
        ReferenceCloud(first_frame.points, normals=np.zeros_like(first_frame.points))


def test_flat_wall_is_reported_as_degenerate():
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, 40), np.linspace(-0.5, 0.5, 40))
    wall = np.c_[u.ravel(), v.ravel(), np.full(u.size, 2.0)]
    with pytest.raises(RigError, match="unconstrained"):
        register(ReferenceCloud(wall), wall + [0.01, 0.0, 0.002])


def test_clouds_that_do_not_overlap_raise(reference):
    with pytest.raises(RigError, match="only 0 of"):
        register(reference, reference.points + [1.0, 0.0, 0.0])


def test_non_rigid_init_raises(reference):
    with pytest.raises(RigError, match="init: not a rigid transform"):
        register(reference, reference.points, init=np.diag([2.0, 1.0, 1.0, 1.0]))


def test_bad_config_raises():
    with pytest.raises(RigError, match="max_correspondence_m"):
        ICPConfig(max_correspondence_m=-1.0)
    with pytest.raises(RigError, match="robust_kernel.kind"):
        RobustKernel("cauchy", 0.01)  # type: ignore[arg-type]

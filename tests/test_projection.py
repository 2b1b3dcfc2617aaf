"""The projection axis of the ICP − MICP difference: recovered axes, their sign, and a clear error for a bad name."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import projection
from pipeline.analyze import PipelineConfig
from rig import cli
from rig.errors import RigError


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _tilted(deg_about_y: float, deg_about_x: float = 0.0) -> np.ndarray:
    """+z turned about y, then about x: an axis pointing away from the camera."""
    a, b = np.radians(deg_about_y), np.radians(deg_about_x)
    return _unit([np.sin(a) * np.cos(b), -np.sin(b), np.cos(a) * np.cos(b)])


def test_principal_axis_recovers_a_tilted_breathing_direction() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(0, 30, 0.1)
    axis = _tilted(50, 10)
    breathing = 0.002 * np.sin(2 * np.pi * 0.25 * t)
    drift = 0.01 * np.outer(t / 30, [0, 1, 0])  # slow drift, out of the breathing band: must not choose the axis
    difference = np.outer(breathing, axis) + drift + 1e-4 * rng.standard_normal((len(t), 3))
    found = projection.principal_axis(t, difference, line_of_sight=np.array([0.0, 0.0, 2.0]))
    assert projection.angle_deg(found, axis) < 2.0
    assert found @ axis > 0  # the sign of +z: away from the camera
    flipped = projection.principal_axis(t, -difference, line_of_sight=np.array([0.0, 0.0, 2.0]))
    assert np.allclose(flipped, found)  # the sign does not depend on the signal's


def test_plane_normal_of_a_tilted_patch_points_away_from_the_camera() -> None:
    rng = np.random.default_rng(2)
    normal = _tilted(40)
    u = _unit(np.cross(normal, [0.0, 1.0, 0.0]))
    v = np.cross(normal, u)
    centre = np.array([0.1, 0.0, 2.0])
    a, b = rng.uniform(-0.15, 0.15, (2, 500))
    points = centre + np.outer(a, u) + np.outer(b, v) + 0.001 * rng.standard_normal((500, 1)) * normal
    found = projection.plane_normal(points)
    assert projection.angle_deg(found, normal) < 1.0 and found @ centre > 0


def test_median_normal_ignores_a_minority_of_other_surfaces_and_either_sign() -> None:
    rng = np.random.default_rng(3)
    normal = _tilted(-30)
    points = np.array([0.0, 0.0, 2.0]) + 0.1 * rng.standard_normal((100, 3))
    chest = np.tile(normal, (75, 1)) * np.where(rng.random(75) < 0.5, 1, -1)[:, None]  # estimated either way round
    lap = np.tile(_unit([0.0, -1.0, 0.2]), (25, 1))  # thighs' tops: facing up
    found = projection.median_normal(np.vstack([chest, lap]), points)
    assert projection.angle_deg(found, normal) < 5.0 and found[2] > 0


def test_orient_gives_the_sign_of_z_and_never_leaves_it_to_chance() -> None:
    assert np.allclose(projection.orient([0, 0, -2]), [0, 0, 1])
    assert np.allclose(projection.orient([1, 0, 0.5], line_of_sight=[-1, 0, 0]), -_unit([1, 0, 0.5]))
    assert np.allclose(projection.orient([0, -1, 0]), [0, -1, 0])  # ⟂ the line of sight: kept, not flipped at random


def test_referring_to_a_point_removes_a_rotation_about_it() -> None:
    point = np.array([0.0, 0.0, 2.0])
    angle = np.radians(1.0)
    rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    translation = point - rotation @ point  # rotation about the point: the optical centre moves 35 mm
    assert np.linalg.norm(translation) > 0.03
    referred = projection.refer(translation[None], rotation[None], point)
    assert np.allclose(referred, 0.0, atol=1e-12)
    shift = projection.refer(np.array([[0.0, 0.0, 0.005]]), np.eye(3)[None], point)
    assert np.allclose(shift, [[0.0, 0.0, 0.005]])


def test_z_is_the_papers_projection_of_the_raw_translations() -> None:
    t = np.arange(0, 5, 0.1)
    icp = np.column_stack([t, 2 * t, 3 * t])
    rotations = np.tile(np.eye(3), (len(t), 1, 1))
    axis = projection.projection_axis("z", t, icp, icp * 0, np.ones((10, 3)), np.ones((10, 3)))
    assert np.array_equal(axis, [0, 0, 1])
    assert np.array_equal(projection.project(projection.translations_for("z", icp, rotations, np.ones(3)), axis), icp[:, 2])
    assert PipelineConfig().projection == "z"


def test_an_unknown_projection_is_one_clear_error(tmp_path, capsys) -> None:
    with pytest.raises(RigError, match="projection 'bogus': expected one of z, normal, principal"):
        PipelineConfig(projection="bogus")
    path = tmp_path / "trial.mcap"
    path.write_bytes(b"")
    assert cli.main(["analyze", str(path), "--projection", "bogus"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["rig: error: projection 'bogus': expected one of z, normal, principal"]

"""A synthetic seated person for the ICP/MICP solver's benchmark and tests: ellipsoids, ray-cast.

``drivers/sim/`` already models a seated person (``people.py``: a mesh body whose torso deforms with
irregular breathing and sways, rendered by the scene renderer with the L515's noise, flying pixels
and dropouts). This second, much simpler body is kept on purpose, for what the solver's bench and
tests need and the scene does not give: a closed-form ray cast in milliseconds, an exact chest/abdomen
RoI label on every point, breathing as one known displacement of the RoI's front surface, and plain
Gaussian depth noise from a caller's seed. Its numbers are those the solver's tests were written
against; do not tune them toward the scene's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.micp import rigid_transform

# Ellipsoids of a seated person in body coordinates (camera convention: x right,
# y down, z away from the camera; origin at the sternum, metres): centre, semi-axes.
_BODY_PARTS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "chest": ((0.0, -0.05, 0.0), (0.17, 0.25, 0.11)),
    "abdomen": ((0.0, 0.18, 0.01), (0.15, 0.14, 0.11)),
    "head": ((0.0, -0.45, 0.02), (0.09, 0.11, 0.10)),
    "neck": ((0.0, -0.32, 0.03), (0.05, 0.06, 0.05)),
    "left_upper_arm": ((-0.21, -0.05, 0.02), (0.05, 0.20, 0.05)),
    "right_upper_arm": ((0.21, -0.05, 0.02), (0.05, 0.20, 0.05)),
    "left_forearm": ((-0.15, 0.27, -0.12), (0.045, 0.045, 0.15)),
    "right_forearm": ((0.15, 0.27, -0.12), (0.045, 0.045, 0.15)),
    "left_thigh": ((-0.10, 0.36, -0.20), (0.075, 0.07, 0.24)),
    "right_thigh": ((0.10, 0.36, -0.20), (0.075, 0.07, 0.24)),
}
# The RoI: the front of chest and abdomen within this box (body coordinates).
_ROI_X_M = 0.12
_ROI_Y_M = (-0.20, 0.26)
# L515 depth at 320x240: 70 x 55 degree field of view.
_L515_320x240 = (320, 240, 160.0 / math.tan(math.radians(35.0)), 120.0 / math.tan(math.radians(27.5)))


@dataclass(frozen=True)
class SyntheticFrame:
    """One rendered depth frame of the seated person, as a camera-frame cloud."""

    points: np.ndarray  # (N, 3) camera frame, metres
    roi: np.ndarray  # (N,) bool: point lies on the chest/abdomen RoI


def _roi_bump(body_points: np.ndarray) -> np.ndarray:
    """Smooth 0..1 window over the RoI (1 in its middle, 0 at and beyond its edge)."""
    x, y = body_points[:, 0], body_points[:, 1]
    y_mid, y_half = (_ROI_Y_M[0] + _ROI_Y_M[1]) / 2, (_ROI_Y_M[1] - _ROI_Y_M[0]) / 2
    u, v = np.clip(np.abs(x) / _ROI_X_M, 0, 1), np.clip(np.abs(y - y_mid) / y_half, 0, 1)
    front = body_points[:, 2] < 0.02  # chest/abdomen front surface, not the arms behind
    return np.cos(u * math.pi / 2) ** 2 * np.cos(v * math.pi / 2) ** 2 * front


def render_seated_person(
    body_to_camera: np.ndarray,
    breathing_m: float = 0.0,
    depth_noise_m: float = 0.002,
    rng: np.random.Generator | None = None,
) -> SyntheticFrame:
    """Ray-cast the seated person as a 320x240 L515 depth frame would sample it.

    ``body_to_camera`` places the body (4x4); ``breathing_m`` moves the RoI's
    front surface along the body's z (negative = toward a camera in front) with
    a smooth window; noise is added along each pixel's ray.
    """
    width, height, fx, fy = _L515_320x240
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.stack([(u.ravel() - width / 2) / fx, (v.ravel() - height / 2) / fy, np.ones(u.size)], axis=1)
    rotation, offset = body_to_camera[:3, :3], body_to_camera[:3, 3]
    origin_body = -rotation.T @ offset
    rays_body = rays @ rotation  # each ray expressed in body axes
    depth = np.full(len(rays), np.inf)
    for centre, axes in _BODY_PARTS.values():
        o = (origin_body - np.asarray(centre)) / np.asarray(axes)
        d = rays_body / np.asarray(axes)
        a, b, c = np.einsum("ij,ij->i", d, d), d @ o, o @ o - 1.0
        disc = b * b - a * c
        hit = disc > 0
        s = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0.0))) / a, np.inf)
        depth = np.minimum(depth, np.where(s > 0, s, np.inf))
    hit = np.isfinite(depth)
    rng = np.random.default_rng(0) if rng is None else rng
    depth = depth[hit] + rng.normal(0.0, depth_noise_m, hit.sum())
    camera_points = rays[hit] * depth[:, None]
    body_points = (camera_points - offset) @ rotation
    bump = _roi_bump(body_points)
    body_points[:, 2] += breathing_m * bump
    return SyntheticFrame(points=body_points @ rotation.T + offset, roi=bump > 0.05)


def person_at(distance_m: float) -> np.ndarray:
    """Body-to-camera pose of a person seated facing the camera at ``distance_m``."""
    return rigid_transform((0.0, 0.0, 0.0), (0.0, 0.0, distance_m))

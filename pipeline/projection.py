"""Which axis the ICP − MICP translation difference is projected onto (paper II.E, eq. 4).

The paper projects onto the camera's z axis and names the choice of axis as
future work: a person turned away from the camera breathes along their own
forward direction, of which z sees only the cosine. Two alternatives:

* ``normal``: the unit normal of the chest/abdomen surface, the direction
  the chest wall moves in: the median of the reference cloud's per-point
  normals over the RoI. Not a least-squares plane fit (:func:`plane_normal`):
  the RoI band also holds the tops of the thighs and bits of the forearms,
  which reach 0.4 m towards the camera, and tilted the fitted plane 25–40°
  from the true chest normal of a person facing the camera (median: 4°);
* ``principal``: the principal axis of the ICP − MICP difference itself over
  the trial, band-passed to the breathing band first so that slow drifts of
  the registration (and the base's motion that leaks into it) do not choose
  the axis.

A translation is the displacement of the camera's optical centre, 2 m or more
from the person, so a rotation difference of 1 mrad between ICP and MICP moves
it by 2 mm across the line of sight, a breath's size. Along z that lever does
not act (the person lies along z), which is why the paper's form works; along
any other axis it does, so ``normal`` and ``principal`` project the difference
referred to the RoI's centroid, ``R c + t − c`` (:func:`refer`), not the raw
translations. (Measured on one 30 s trial at 2 m, 0.2 m/s: the true chest
axis on raw translations correlated 0.44 with the true motion at 60° yaw, on
referred ones 0.89.)

Every axis is a unit vector in the camera frame with the sign of +z: it points
away from the camera (its dot product with the line of sight to the RoI is
positive), so y(t) keeps the sign of the paper's z form whatever the option.

Measured (``rig bench projection``, 2 m, L515, segmentation model): up to 30°
of yaw the three agree (rate errors within ±0.5 pp); at 45–60° the
principal axis (5–20° from the true chest direction) beats z, whose error
reached 24–64 % in single 60° trials; the median normal does not, because
at 45° and beyond the automatic RoI's visible surface is mostly the side of
the torso (its normal 55–73° from the chest's). At 4 m the principal axis
fails (it follows the registration noise across the line of sight, 62–66°
from the chest's direction; median error 33 vs 1.3 % for z), so z stays the
default (``PipelineConfig.projection`` has the numbers).
"""

from __future__ import annotations

import numpy as np

from pipeline import respiration
from rig.errors import RigError

PROJECTIONS = ("z", "normal", "principal")
"""The options of ``PipelineConfig.projection``; ``z`` is the paper's."""

Z_AXIS = np.array([0.0, 0.0, 1.0])


def check_projection(name: str) -> str:
    """``name`` if it is a known projection, else one clear error line."""
    if name not in PROJECTIONS:
        raise RigError(f"projection {name!r}: expected one of {', '.join(PROJECTIONS)}")
    return name


def orient(axis: np.ndarray, line_of_sight: np.ndarray = Z_AXIS) -> np.ndarray:
    """``axis`` as a unit vector pointing away from the camera (positive along ``line_of_sight``).

    An axis perpendicular to the line of sight is oriented by +z instead, so the sign is never left to
    the eigen-solver."""
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    along = float(axis @ np.asarray(line_of_sight, float))
    if abs(along) < 1e-9:
        along = float(axis[2])
    return -axis if along < 0 else axis


def plane_normal(points: np.ndarray) -> np.ndarray:
    """Unit normal of the least-squares plane through ``points`` (camera frame), oriented away from the camera.

    The plane fit is a PCA: the normal is the axis of least variance of the centred points."""
    points = np.asarray(points, float)
    if len(points) < 3:
        raise RigError(f"surface normal: need ≥ 3 points, got {len(points)}")
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    return orient(vt[-1], centroid)


def median_normal(normals: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The surface's direction from per-point unit ``normals`` at ``points``: their component-wise median once each
    is turned away from the camera, so a minority of other surfaces (thighs, forearms) does not tilt it."""
    normals, points = np.asarray(normals, float), np.asarray(points, float)
    if len(normals) < 1:
        raise RigError("surface normal: no RoI points")
    centroid = points.mean(axis=0)
    away = np.where((normals @ centroid < 0)[:, None], -normals, normals)
    return orient(np.median(away, axis=0), centroid)


def refer(translations: np.ndarray, rotations: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Per-frame translations (N × 3) of transforms ``x → R x + t`` referred to ``point``: ``R p + t − p``, the
    displacement the transform gives ``point`` instead of the optical centre (what a rotation adds there)."""
    point = np.asarray(point, float)
    return np.einsum("nij,j->ni", np.asarray(rotations, float), point) + np.asarray(translations, float) - point


def principal_axis(t_s: np.ndarray, difference: np.ndarray, line_of_sight: np.ndarray = Z_AXIS,
                   rate: respiration.RateConfig = respiration.RateConfig()) -> np.ndarray:
    """Principal axis of the per-frame 3-D difference ``difference`` (N × 3, ICP − MICP) in the breathing band.

    Each component is put on the uniform grid and band-passed as y(t) would be, then the axis of largest
    variance is taken; with too few frames to filter, +z (the paper's axis)."""
    difference = np.asarray(difference, float)
    columns = [respiration.to_uniform_grid(t_s, difference[:, k], rate.fs_hz)[1] for k in range(3)]
    if len(columns[0]) < 16:
        return Z_AXIS.copy()
    band = np.stack([respiration.bandpass(c, rate.fs_hz, rate.band_hz) for c in columns], axis=1)
    _, s, vt = np.linalg.svd(band - band.mean(axis=0), full_matrices=False)
    if s[0] <= 0:
        return Z_AXIS.copy()
    return orient(vt[0], line_of_sight)


def projection_axis(name: str, t_s: np.ndarray, icp: np.ndarray, micp: np.ndarray, roi_points: np.ndarray,
                    roi_normals: np.ndarray, rate: respiration.RateConfig = respiration.RateConfig()) -> np.ndarray:
    """The unit axis of projection ``name`` for one target, from its per-frame ICP and MICP translations
    (N × 3, as :func:`translations_for` gives them for ``name``) and its reference RoI points and normals
    (camera frame of the reference frame)."""
    check_projection(name)
    if name == "z":
        return Z_AXIS.copy()
    if name == "normal":
        return median_normal(roi_normals, roi_points)
    line_of_sight = np.asarray(roi_points, float).mean(axis=0)
    return principal_axis(t_s, np.asarray(icp, float) - np.asarray(micp, float), line_of_sight, rate)


def translations_for(name: str, translations: np.ndarray, rotations: np.ndarray, roi_centroid: np.ndarray) -> np.ndarray:
    """The translations projection ``name`` takes: the raw ones for ``z`` (the paper's), referred to the RoI
    centroid for the others (see the module docstring)."""
    check_projection(name)
    return np.asarray(translations, float) if name == "z" else refer(translations, rotations, roi_centroid)


def project(translations: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Per-frame translations (N × 3) along the unit ``axis``: the quantity eq. 4 takes of z."""
    return np.asarray(translations, float) @ np.asarray(axis, float)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two axes, ignoring sign (0–90°)."""
    cos = abs(float(np.asarray(a, float) @ np.asarray(b, float))) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(min(cos, 1.0))))

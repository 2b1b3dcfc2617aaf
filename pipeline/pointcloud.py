"""Person mask + intrinsics → a clean person point cloud (paper II.B).

Back-projection through the pinhole model gives the person's points in the
camera frame; statistical outlier removal (SOR) then drops the flying pixels
and background that survive the mask, as the paper does with Open3D's SOR.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from pipeline import grid_knn
from pipeline.segmentation import bounds

if grid_knn.AVAILABLE:
    import numba


@dataclass(frozen=True)
class CloudConfig:
    sor_neighbours: int = 16
    sor_std_ratio: float = 2.0
    voxel_m: float = 0.0
    """Voxel size for down-sampling before SOR (0: keep every pixel)."""
    max_points: int = 6000
    """Even subsample (every k-th pixel in image order) before SOR: cost stays bounded when a person fills the view."""


def backproject(depth_m: np.ndarray, mask: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N, 3) of the masked pixels with depth, and their pixel indices (N, 2) as (v, u).

    Only the mask's bounding box is scanned (the same pixels in the same raster order as the whole frame).
    """
    box = bounds(mask)
    if box is None:
        return np.zeros((0, 3)), np.zeros((0, 2), np.int64)
    inside = (slice(box[0], box[1] + 1), slice(box[2], box[3] + 1))
    vs, us = np.nonzero(mask[inside] & (depth_m[inside] > 0))
    vs, us = vs + box[0], us + box[2]
    z = depth_m[vs, us].astype(np.float64)
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    points = np.stack([(us - cx) * z / fx, (vs - cy) * z / fy, z], axis=1)
    return points, np.stack([vs, us], axis=1)


def statistical_outlier_removal(points: np.ndarray, neighbours: int, std_ratio: float) -> np.ndarray:
    """Boolean keep-mask: points whose mean neighbour distance is within ``std_ratio`` σ of the mean.

    Open3D's ``remove_statistical_outlier``, to the bit: the ``neighbours`` nearest of each point (itself
    included), their mean distance, kept if positive and below the cloud's mean plus ``std_ratio`` sample
    standard deviations. With numba the neighbours come from :class:`pipeline.grid_knn.VoxelGrid` and the
    sums run in Open3D's order: 2.2 → 1.2 ms of CPU for a 2000-point source cloud, and no TBB team
    competing with the segmentation thread; without numba, Open3D itself.
    """
    if len(points) <= neighbours:
        return np.ones(len(points), bool)
    if grid_knn.AVAILABLE:
        _, squared, _ = grid_knn.VoxelGrid(points, neighbours).knn(points, neighbours)
        return _sor_keep(squared, std_ratio)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, kept = cloud.remove_statistical_outlier(nb_neighbors=neighbours, std_ratio=std_ratio)
    keep = np.zeros(len(points), bool)
    keep[np.asarray(kept, dtype=np.int64)] = True
    return keep


def _sor_keep_loop(squared: np.ndarray, std_ratio: float) -> np.ndarray:
    """Open3D's SOR statistics over the (N, k) squared neighbour distances, summed in its order."""
    n, k = squared.shape
    mean_distance = np.empty(n)
    for i in range(n):
        total = 0.0
        for j in range(k):
            total += math.sqrt(squared[i, j])
        mean_distance[i] = total / k
    cloud_mean = 0.0
    for i in range(n):
        if mean_distance[i] > 0:
            cloud_mean += mean_distance[i]
    cloud_mean /= n
    sq_sum = 0.0
    for i in range(n):
        if mean_distance[i] > 0:
            sq_sum += (mean_distance[i] - cloud_mean) * (mean_distance[i] - cloud_mean)
    threshold = cloud_mean + std_ratio * math.sqrt(sq_sum / (n - 1))
    keep = np.empty(n, np.bool_)
    for i in range(n):
        keep[i] = mean_distance[i] > 0 and mean_distance[i] < threshold
    return keep


_sor_keep = numba.njit(cache=True, nogil=True)(_sor_keep_loop) if grid_knn.AVAILABLE else _sor_keep_loop


def person_cloud(depth_m: np.ndarray, mask: np.ndarray, intrinsics: np.ndarray,
                 config: CloudConfig = CloudConfig()) -> tuple[np.ndarray, np.ndarray]:
    """The SOR-cleaned person cloud and the (v, u) pixel of each point."""
    points, pixels = backproject(depth_m, mask, intrinsics)
    if config.max_points and len(points) > config.max_points:
        pick = np.linspace(0, len(points) - 1, config.max_points).astype(np.int64)
        points, pixels = points[pick], pixels[pick]
    if config.voxel_m > 0 and len(points):
        _, first = np.unique(np.floor(points / config.voxel_m).astype(np.int64), axis=0, return_index=True)
        first.sort()
        points, pixels = points[first], pixels[first]
    keep = statistical_outlier_removal(points, config.sor_neighbours, config.sor_std_ratio)
    return points[keep], pixels[keep]


def upper_body(points: np.ndarray, extent_m: float | None) -> np.ndarray:
    """Which points of a person cloud (camera frame, y down) lie within ``extent_m`` below its top: the body
    above the seat.

    A seated person's mask takes in the chair's seat and legs and the floor at their feet (a third of the
    mask's pixels at 2 m on the simulated grid), and their lower legs stay on the floor when they sway. Those
    points do not move with the body, so when it sways fore and aft by a couple of centimetres ICP and MICP
    weigh them differently and their difference picks up the sway: on a 3 m trial with 2.5 cm of sway at
    0.11 Hz, 8.9 bpm measured for 21.6. Without them, 21.3. A seated adult's head top is 0.8–0.9 m above the
    seat; 0.72 m keeps head, shoulders, arms, chest, abdomen and the lap, and drops the seat and below.
    ``None`` keeps every point (the paper's whole-person cloud).
    """
    if extent_m is None or not len(points):
        return np.ones(len(points), bool)
    top = np.percentile(points[:, 1], 0.5)
    return points[:, 1] < top + extent_m

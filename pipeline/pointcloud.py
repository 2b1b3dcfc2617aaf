"""Person mask + intrinsics → a clean person point cloud (paper II.B).

Back-projection through the pinhole model gives the person's points in the
camera frame; statistical outlier removal (SOR) then drops the flying pixels
and background that survive the mask, as the paper does with Open3D's SOR.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from pipeline.segmentation import bounds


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
    """Boolean keep-mask: points whose mean neighbour distance is within ``std_ratio`` σ of the mean."""
    if len(points) <= neighbours:
        return np.ones(len(points), bool)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, kept = cloud.remove_statistical_outlier(nb_neighbors=neighbours, std_ratio=std_ratio)
    keep = np.zeros(len(points), bool)
    keep[np.asarray(kept, dtype=np.int64)] = True
    return keep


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

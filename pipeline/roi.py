"""The region of interest (RoI): the chest and abdomen points of the first frame (paper II.D).

The paper selects the RoI by hand on the first depth frame. The rig accepts
the same (a rectangle in pixels, or a mask image) and also derives one
automatically from the person's cloud: a metric band below the head, across
the torso, that leaves out the arms, the head and the lap.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rig.errors import RigError


@dataclass(frozen=True)
class AutoRoiConfig:
    below_head_top_m: tuple[float, float] = (0.30, 0.68)
    """Vertical band (metres below the top of the head) covering chest and abdomen."""
    half_width_m: float = 0.12
    """Half the band's width across the torso; arms hang further out."""


@dataclass(frozen=True)
class RoiSpec:
    """How the RoI is chosen: ``auto``, ``rect`` (u0, v0, u1, v1 on the first frame) or a mask file."""

    kind: str = "auto"
    rect: tuple[int, int, int, int] | None = None
    mask_path: Path | None = None
    auto: AutoRoiConfig = AutoRoiConfig()

    @classmethod
    def parse(cls, text: str | None) -> "RoiSpec":
        """``auto`` | ``u0,v0,u1,v1`` | a path to a mask image (non-zero = RoI)."""
        if text is None or text == "auto":
            return cls()
        parts = text.split(",")
        if len(parts) == 4:
            try:
                u0, v0, u1, v1 = (int(p) for p in parts)
            except ValueError as exc:
                raise RigError(f"--roi {text!r}: expected integers u0,v0,u1,v1") from exc
            if u1 <= u0 or v1 <= v0:
                raise RigError(f"--roi {text!r}: need u1 > u0 and v1 > v0")
            return cls(kind="rect", rect=(u0, v0, u1, v1))
        path = Path(text)
        if not path.exists():
            raise RigError(f"--roi {text!r}: not 'auto', not u0,v0,u1,v1 and no such mask file")
        return cls(kind="mask", mask_path=path)


def auto_roi(points: np.ndarray, config: AutoRoiConfig = AutoRoiConfig()) -> np.ndarray:
    """Chest/abdomen band of a person cloud in the camera frame (y down): boolean per point."""
    y_top = np.percentile(points[:, 1], 0.5)
    lo, hi = y_top + config.below_head_top_m[0], y_top + config.below_head_top_m[1]
    band = (points[:, 1] >= lo) & (points[:, 1] <= hi)
    if band.sum() < 10:
        return band
    x_mid = np.median(points[band, 0])
    return band & (np.abs(points[:, 0] - x_mid) <= config.half_width_m)


def roi_from_pixels(pixels_vu: np.ndarray, spec: RoiSpec, image_shape: tuple[int, int]) -> np.ndarray:
    """RoI membership of points given by their (v, u) pixels on the first frame."""
    if spec.kind == "rect":
        u0, v0, u1, v1 = spec.rect  # type: ignore[misc]
        v, u = pixels_vu[:, 0], pixels_vu[:, 1]
        return (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)
    mask = cv2.imread(str(spec.mask_path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise RigError(f"{spec.mask_path}: cannot read RoI mask image")
    if mask.shape != image_shape:
        raise RigError(f"{spec.mask_path}: RoI mask is {mask.shape[1]}×{mask.shape[0]}, frames are "
                       f"{image_shape[1]}×{image_shape[0]}")
    return mask[pixels_vu[:, 0], pixels_vu[:, 1]] > 0


def select_roi(points: np.ndarray, pixels_vu: np.ndarray, spec: RoiSpec, image_shape: tuple[int, int]) -> np.ndarray:
    """Boolean RoI membership of the reference cloud's points."""
    roi = auto_roi(points, spec.auto) if spec.kind == "auto" else roi_from_pixels(pixels_vu, spec, image_shape)
    if roi.sum() < 10:
        raise RigError(f"RoI ({spec.kind}) holds {int(roi.sum())} points of the person's first frame; need ≥ 10")
    return roi

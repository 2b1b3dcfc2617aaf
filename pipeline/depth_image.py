"""Depth image → an image an RGB segmentation model can read (paper II.B).

RGB person-segmentation models fail on raw depth because the depth gradient
between a person and the background differs hugely from top to bottom: the
feet almost merge with the floor. Contrast-limited adaptive histogram
equalisation (CLAHE) evens the local contrast out, which the paper found to be
the decisive factor for segmentation quality.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class EnhanceConfig:
    near_percentile: float = 1.0
    far_percentile: float = 99.0
    clip_limit: float = 2.0
    tile_grid: int = 8
    invert: bool = True
    """Near = bright, as a lit person in front of a darker room."""


def depth_to_8bit(depth_m: np.ndarray, config: EnhanceConfig = EnhanceConfig()) -> np.ndarray:
    """Map valid depth linearly onto 1..255 between robust near/far percentiles; no return → 0."""
    valid = depth_m > 0
    if not valid.any():
        return np.zeros(depth_m.shape, np.uint8)
    values = depth_m[valid][:: max(int(valid.sum() // 20000), 1)]
    near, far = np.percentile(values, [config.near_percentile, config.far_percentile])
    scale = 254.0 / max(far - near, 1e-3)
    level = np.clip((depth_m - near) * scale, 0, 254)
    if config.invert:
        level = 254 - level
    return np.where(valid, level + 1, 0).astype(np.uint8)


def clahe(image8: np.ndarray, config: EnhanceConfig = EnhanceConfig()) -> np.ndarray:
    """Contrast-limited adaptive histogram equalisation of an 8-bit image."""
    op = cv2.createCLAHE(clipLimit=config.clip_limit, tileGridSize=(config.tile_grid, config.tile_grid))
    return op.apply(image8)


def to_model_input(image8: np.ndarray) -> np.ndarray:
    """Grey 8-bit → float32 RGB in [0, 1] (H, W, 3), what the RGB model expects."""
    grey = image8.astype(np.float32) * (1.0 / 255.0)
    return np.repeat(grey[:, :, None], 3, axis=2)


def enhanced_depth(depth_m: np.ndarray, config: EnhanceConfig = EnhanceConfig(), use_clahe: bool = True) -> np.ndarray:
    """The whole II.B preprocessing: 8-bit depth, then CLAHE (or raw, for the paper's ablation)."""
    image8 = depth_to_8bit(depth_m, config)
    return clahe(image8, config) if use_clahe else image8

"""Is this cloud a seated person? A metric check of the head and shoulders, for rejecting look-alikes.

The segmentation model, fed depth, fires on things shaped roughly like people: a bush on a planter, a coat
hung over a chair. Their metric size passes (a coat on a chair is a seated person's height), but the
outline at the top does not: a person has a head, at most ``max_head_width_m`` across, on shoulders at
least ``min_shoulder_ratio`` times wider. Measured on the simulated grid's reference clouds: people
(facing or turned 60°, 1–4 m) 0.10–0.13 m heads on 0.23–0.44 m shoulders; a plant 0.17–0.41 m at its
top; a coat 0.45 m. A plant whose top happens to be narrow still passes (the 0.17 m one did): the check
removes most look-alikes, not all. Where the top of the person is outside the image (close to the device), the check
cannot see a head and says so instead of rejecting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ShapeConfig:
    head_band_m: float = 0.12
    """The top of the cloud taken as the head (its upper half)."""
    shoulder_band_m: tuple[float, float] = (0.30, 0.45)
    """Below the top of the head: shoulders and upper chest."""
    max_head_width_m: float = 0.18
    """A head seen from the front is about 0.15 m across, from the side (its length) about 0.19 at its widest
    and less over its top 0.12 m; plants measured 0.17–0.41 (0.20 admitted a plant at 4 m)."""
    min_shoulder_ratio: float = 1.4
    """Shoulders are 2–4× a head's width facing the device, about 1.8× turned 60° (measured), less sideways."""
    min_points: int = 10


@dataclass(frozen=True)
class ShapeVerdict:
    person: bool
    head_width_m: float | None
    shoulder_width_m: float | None
    reason: str = ""


def _width(points: np.ndarray, rows: np.ndarray, min_points: int) -> float | None:
    """Width across (camera x, 5–95th percentile) of the points in ``rows``."""
    if int(rows.sum()) < min_points:
        return None
    x = points[rows, 0]
    return float(np.percentile(x, 95) - np.percentile(x, 5))


def judge(points: np.ndarray, top_visible: bool, config: ShapeConfig = ShapeConfig()) -> ShapeVerdict:
    """Whether a camera-frame cloud (y down) has a person's head and shoulders."""
    if not top_visible:
        return ShapeVerdict(True, None, None, "top of the person outside the image: head not checked")
    y = points[:, 1]
    top = float(np.percentile(y, 1))
    head = _width(points, y < top + config.head_band_m, config.min_points)
    lo, hi = config.shoulder_band_m
    shoulders = _width(points, (y >= top + lo) & (y < top + hi), config.min_points)
    if head is None or shoulders is None:
        return ShapeVerdict(False, head, shoulders, "too few points for a head and shoulders")
    if head > config.max_head_width_m:
        return ShapeVerdict(False, head, shoulders,
                            f"no head: {head:.2f} m wide at the top (a head is ≤ {config.max_head_width_m:.2f})")
    if shoulders < config.min_shoulder_ratio * head:
        return ShapeVerdict(False, head, shoulders,
                            f"no shoulders: {shoulders:.2f} m below a {head:.2f} m top "
                            f"(need ≥ {config.min_shoulder_ratio:g}×)")
    return ShapeVerdict(True, head, shoulders)

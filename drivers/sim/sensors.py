"""Depth-sensor models: geometry (intrinsics), units, range and error behaviour.

The renderer gives ideal depth; :meth:`SensorModel.corrupt` turns it into what
the device would deliver: range-dependent noise, flying pixels on depth edges,
dropouts at grazing angles and far away, quantisation to the depth unit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np


@dataclass(frozen=True)
class SensorModel:
    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_unit_m: float
    rate_hz: float
    min_range_m: float
    max_range_m: float
    noise_a_m: float
    """Depth noise σ(z) = a + b·z + c·z²: constant term (m)."""
    noise_b: float
    noise_c: float
    dropout_base: float
    """Share of valid pixels that return nothing anyway."""
    flying_pixel_prob: float
    """Share of depth-edge pixels that take a value between foreground and background."""
    reliable_range_m: float
    """Past this range the sensor's output degrades fast (the iPhone's ~5 m)."""
    smooth_noise_m: float = 0.0
    """σ of spatially smooth error (fused depth such as ARKit's)."""

    @property
    def intrinsics(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def at_resolution(self, width: int, height: int) -> "SensorModel":
        """The same sensor at another resolution (the L515 also streams 640×480 and 1024×768)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def noise_sigma_m(self, z: np.ndarray) -> np.ndarray:
        return self.noise_a_m + self.noise_b * z + self.noise_c * z * z

    def corrupt(self, depth_m: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Apply the error model to an ideal depth image (0 = no return)."""
        z = depth_m.astype(np.float32)
        valid = (z >= self.min_range_m) & (z <= self.max_range_m)
        z = np.where(valid, z, 0.0)
        z = _flying_pixels(z, self.flying_pixel_prob, rng)
        valid = z > 0
        noisy = z + rng.standard_normal(z.shape).astype(np.float32) * self.noise_sigma_m(z)
        if self.smooth_noise_m > 0:
            noisy += _smooth_field(z.shape, rng) * self.smooth_noise_m * np.maximum(z, 1.0)
        far = np.clip((z - self.reliable_range_m) / 1.0, 0.0, None)
        if far.any():  # past the reliable range: gross errors, not just more noise
            noisy += far * rng.standard_normal(z.shape).astype(np.float32) * 0.15
        p_drop = self.dropout_base + 0.6 * np.clip(0.2 - np.abs(cos_incidence), 0, None) / 0.2
        p_drop = p_drop + np.clip(far, 0, 1) * 0.5 + 0.02 * np.clip(z / self.max_range_m, 0, 1)
        drop = rng.random(z.shape) < p_drop
        out = np.where(valid & ~drop & (noisy > 0), noisy, 0.0)
        return (np.round(out / self.depth_unit_m) * self.depth_unit_m).astype(np.float32)

    def to_raw(self, depth_m: np.ndarray) -> np.ndarray:
        """Depth in metres → the device's uint16 depth units."""
        return np.clip(np.round(depth_m / self.depth_unit_m), 0, 65535).astype(np.uint16)


def _flying_pixels(z: np.ndarray, prob: float, rng: np.random.Generator) -> np.ndarray:
    """Mix foreground and background depth on edges, as a ToF pixel straddling an edge does."""
    if prob <= 0:
        return z
    zmax = cv2.dilate(z, np.ones((3, 3), np.uint8))
    zmin = cv2.erode(np.where(z > 0, z, np.float32(1e4)), np.ones((3, 3), np.uint8))
    edge = (z > 0) & (zmax - zmin > 0.1) & (zmin < 1e3)
    fly = edge & (rng.random(z.shape) < prob)
    mix = rng.random(z.shape).astype(np.float32)
    return np.where(fly, zmin + mix * (zmax - zmin), z).astype(np.float32)


def _smooth_field(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    coarse = rng.standard_normal((max(shape[0] // 24, 2), max(shape[1] // 24, 2))).astype(np.float32)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def _pinhole(width: int, height: int, hfov_deg: float, vfov_deg: float) -> dict[str, float]:
    return {
        "width": width,
        "height": height,
        "fx": (width / 2) / np.tan(np.deg2rad(hfov_deg / 2)),
        "fy": (height / 2) / np.tan(np.deg2rad(vfov_deg / 2)),
        "cx": (width - 1) / 2,
        "cy": (height - 1) / 2,
    }


# Intel RealSense L515: 70°×55° FoV, 0.25 mm depth unit, 0.25–9 m; datasheet temporal
# noise ≈ 2.5 mm at 1 m growing with range.
L515 = SensorModel(
    name="l515",
    **_pinhole(320, 240, 70.0, 55.0),
    depth_unit_m=0.00025,
    rate_hz=30.0,
    min_range_m=0.25,
    max_range_m=9.0,
    noise_a_m=0.0005,
    noise_b=0.0010,
    noise_c=0.0004,
    dropout_base=0.005,
    flying_pixel_prob=0.35,
    reliable_range_m=9.0,
)

# iPhone 13 Pro Max LiDAR via ARKit scene depth: 256×192, millimetres, fused (spatially
# smooth errors), noisier than the L515 and unreliable past ~5 m.
IPHONE_13_PRO_MAX = SensorModel(
    name="iphone13promax",
    **_pinhole(256, 192, 67.0, 52.0),
    depth_unit_m=0.001,
    rate_hz=30.0,
    min_range_m=0.2,
    max_range_m=7.0,
    noise_a_m=0.0015,
    noise_b=0.0015,
    noise_c=0.0008,
    dropout_base=0.01,
    flying_pixel_prob=0.5,
    reliable_range_m=5.0,
    smooth_noise_m=0.0015,
)

SENSORS: dict[str, SensorModel] = {s.name: s for s in (L515, IPHONE_13_PRO_MAX)}
SENSORS["iphone"] = IPHONE_13_PRO_MAX

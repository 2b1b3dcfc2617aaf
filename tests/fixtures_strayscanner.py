"""Synthetic Stray Scanner captures rendered by the project's scene simulator.

The folder is written the way the app writes it (strayrobots/scanner,
``DatasetEncoder.swift`` / ``OdometryEncoder.swift``): depth PNGs in mm,
confidence PNGs, the *colour* camera matrix, and odometry as the app derives it
from ARKit's ``camera.transform`` — translation as is, rotation right-multiplied
by 180° about x. The ARKit transform itself is the scene pose re-expressed in
ARKit's conventions (world y up, camera OpenGL), computed here independently of
the importer so that a convention mistake on either side shows up.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from drivers.sim.scene import scene_for_trial
from drivers.sim.sensors import IPHONE_13_PRO_MAX

COLOR_W, COLOR_H = 1920, 1440
UPTIME_START_NS = 86_400_123_456_789  # a day of uptime: large enough that float64 seconds lose digits
RATE_HZ = 30.0
IMU_RATE_HZ = 100.0

# OpenCV camera (x right, y down, z forward) <-> OpenGL camera (y up, z backward); also the
# rig's y-down world <-> ARKit's y-up world. Both are 180° about x.
_X180 = np.diag([1.0, -1.0, -1.0])


@dataclass
class SyntheticCapture:
    folder: Path
    frame_ids: list[int]
    stamps_ns: list[int]
    """What the importer must produce from the timestamp column."""
    scene_times_s: list[float]
    depth_mm: list[np.ndarray]
    confidence: list[np.ndarray]
    world_from_device: list[np.ndarray]
    """The scene's poses (rig convention): what the importer must give back."""
    intrinsics_depth: np.ndarray
    imu_rows: int = 0
    odometry_lines: list[str] = field(default_factory=list)


def seconds_text(ns: int) -> str:
    """Exact decimal seconds for a nanosecond count (what the CSV column holds)."""
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def arkit_transform(world_from_device: np.ndarray) -> np.ndarray:
    """The ARKit ``camera.transform`` (y-up world, OpenGL camera) of a rig-convention pose."""
    out = np.eye(4)
    out[:3, :3] = _X180 @ world_from_device[:3, :3] @ _X180
    out[:3, 3] = _X180 @ world_from_device[:3, 3]
    return out


def odometry_line(stamp_ns: int, frame_id: int, arkit: np.ndarray) -> str:
    """One odometry.csv line exactly as OdometryEncoder.swift forms it (q = q_WA * q_AC, q_AC = 180° about x)."""
    q_wa = Rotation.from_matrix(arkit[:3, :3])
    q_ac = Rotation.from_quat([1.0, 0.0, 0.0, 0.0])
    qx, qy, qz, qw = (float(v) for v in (q_wa * q_ac).as_quat())
    x, y, z = (float(v) for v in arkit[:3, 3])
    return (f"{seconds_text(stamp_ns)}, {frame_id:06d}, {x!r}, {y!r}, {z!r}, "
            f"{qx!r}, {qy!r}, {qz!r}, {qw!r}")


def synthetic_confidence(depth_mm: np.ndarray) -> np.ndarray:
    """ARKit-like confidence: low on depth edges and holes, medium far away, high elsewhere."""
    z = depth_mm.astype(np.float32) / 1000.0
    edge = cv2.morphologyEx(z, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0.08
    conf = np.full(z.shape, 2, np.uint8)
    conf[z > 3.0] = 1
    conf[edge | (z == 0)] = 0
    return conf


def write_capture(folder: Path, n_frames: int = 12, with_imu: bool = True, with_confidence: bool = True,
                  seed: int = 1) -> SyntheticCapture:
    """Render ``n_frames`` at 30 Hz of one person breathing at 2 m, the device moving at 0.1 m/s."""
    sensor = IPHONE_13_PRO_MAX
    scene = scene_for_trial(distance_m=2, speed_m_s=0.1, people=1, rate_bpm=15, seed=seed)
    (folder / "depth").mkdir(parents=True)
    if with_confidence:
        (folder / "confidence").mkdir()
    k = sensor.intrinsics
    sx, sy = COLOR_W / sensor.width, COLOR_H / sensor.height
    k_color = np.array([[k[0, 0] * sx, 0.0, k[0, 2] * sx], [0.0, k[1, 1] * sy, k[1, 2] * sy], [0.0, 0.0, 1.0]])
    (folder / "camera_matrix.csv").write_text("\n".join(", ".join(repr(float(v)) for v in row) for row in k_color))
    out = SyntheticCapture(folder, [], [], [], [], [], [], k.copy())
    lines = ["timestamp, frame, x, y, z, qx, qy, qz, qw"]
    for i in range(n_frames):
        stamp = UPTIME_START_NS + i * 1_000_000_000 // int(RATE_HZ)
        t = (stamp - UPTIME_START_NS) / 1e9
        frame = scene.render(sensor, t)
        depth_mm = sensor.to_raw(frame.depth_m)
        conf = synthetic_confidence(depth_mm)
        cv2.imwrite(str(folder / "depth" / f"{i:06d}.png"), depth_mm)
        if with_confidence:
            cv2.imwrite(str(folder / "confidence" / f"{i:06d}.png"), conf)
        lines.append(odometry_line(stamp, i, arkit_transform(frame.world_from_device)))
        out.frame_ids.append(i)
        out.stamps_ns.append(stamp)
        out.scene_times_s.append(t)
        out.depth_mm.append(depth_mm)
        out.confidence.append(conf)
        out.world_from_device.append(frame.world_from_device.copy())
    (folder / "odometry.csv").write_text("\n".join(lines) + "\n")
    out.odometry_lines = lines
    if with_imu:
        out.imu_rows = _write_imu(folder / "imu.csv", out.stamps_ns[-1] - UPTIME_START_NS, seed)
    return out


def _write_imu(path: Path, span_ns: int, seed: int) -> int:
    """CoreMotion-like samples at 100 Hz over the capture: gravity along −y plus a little noise."""
    rng = np.random.default_rng(seed)
    rows = ["timestamp, a_x, a_y, a_z, alpha_x, alpha_y, alpha_z"]
    n = int(span_ns * IMU_RATE_HZ / 1e9) + 1
    for i in range(n):
        stamp = UPTIME_START_NS - 3_000_000 + i * 10_000_000
        a = np.array([0.0, -9.81, 0.0]) + rng.normal(0, 0.02, 3)
        w = rng.normal(0, 0.01, 3)
        rows.append(", ".join([seconds_text(stamp), *(repr(float(v)) for v in (*a, *w))]))
    path.write_text("\n".join(rows) + "\n")
    return n

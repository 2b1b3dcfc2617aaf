"""Stray Scanner captures (iPhone LiDAR, the paper's second sensor): read them, or import them to MCAP.

The Stray Scanner app (github.com/strayrobots/scanner; reference reader
github.com/kekeblom/StrayVisualizer) exports one folder per capture::

    depth/NNNNNN.png       uint16 millimetres, 256×192 (ARKit scene depth)
    confidence/NNNNNN.png  uint8 ARConfidenceLevel: 0 low, 1 medium, 2 high
    camera_matrix.csv      3×3 K of the 1920×1440 *colour* image, 3 comma-separated lines
    odometry.csv           header ``timestamp, frame, x, y, z, qx, qy, qz, qw`` (newer app
                           versions append columns, which are ignored)
    imu.csv                header ``timestamp, a_x, a_y, a_z, alpha_x, alpha_y, alpha_z``
    rgb.mp4                colour video: never read (the rig keeps colour off)

Times. ``timestamp`` is ``ARFrame.timestamp`` / ``CMDeviceMotion.timestamp``: seconds
of device uptime, one clock for depth and IMU. It is parsed exactly (decimal
text → integer ns) and used as the stamp unchanged, so relative times are
preserved to the nanosecond; it is *not* a host or UNIX timeline.

Poses. ``odometry.csv`` holds ARKit's ``camera.transform`` (world from camera).
ARKit's camera frame is x right, y up, z backward (OpenGL); its world frame is
gravity-aligned with y up and the origin where the session started. The app
already right-multiplies the rotation by 180° about x (``q_AC`` in its
``OdometryEncoder.swift``), so the file's quaternion is world-from-*OpenCV*-camera
(x right, y down, z forward) while x, y, z is the camera centre in ARKit's world.
The rig's world is OpenCV-like too (x right, y down, z forward, see
:mod:`drivers.sim.motion`), so one 180° turn about x of the world remains:
``world_from_device = FLIP_YZ @ T_file``, which equals ``FLIP_YZ @ T_arkit @ FLIP_YZ``
in terms of ARKit's raw transform. Gravity stays exactly along the rig's +y.

Intrinsics. ``camera_matrix.csv`` is for the colour image; the depth map covers
the same field of view at the depth PNG's size, so fx, cx scale by W/1920 and
fy, cy by H/1440 (as the reference reader does).
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from google.protobuf.timestamp_pb2 import Timestamp
from scipy.spatial.transform import Rotation

from rig import recording
from rig.errors import RigError
from rig.format import FORMAT_VERSION, FRAME_LIDAR, META_CONFIDENCE_LEVELS, schemas, topics
from rig.format.messages import RawImage
from rig.progress import progress_bar
from rig.version import software_version

log = logging.getLogger(__name__)

COLOR_SIZE = (1920, 1440)
"""(width, height) of the colour image that camera_matrix.csv describes (ARKit's default video format)."""
DEPTH_UNIT_M = 0.001
SENSOR_NAME = "iphone13promax"
NOMINAL_RATE_HZ = 60.0
"""ARKit's frame rate: the time base used only when a capture has no odometry.csv."""
QUATERNION_NORM_TOLERANCE = 1e-3
"""Stray writes float32 unit quaternions; a norm further from 1 than this is a damaged line."""

ODOMETRY_COLUMNS = ("timestamp", "frame", "x", "y", "z", "qx", "qy", "qz", "qw")
IMU_COLUMNS = ("timestamp", "a_x", "a_y", "a_z", "alpha_x", "alpha_y", "alpha_z")

FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])
"""180° about x: turns ARKit's y-up world into the rig's y-down, z-forward world (its own inverse)."""

_FRAME_FILE = re.compile(r"^(\d+)\.png$")


# -- the capture --------------------------------------------------------------------------------
@dataclass
class SkippedFrame:
    """A frame left out while iterating: its number, the file at fault and why."""

    frame_id: int
    path: Path
    reason: str


@dataclass
class StrayCapture:
    """A validated Stray Scanner folder: what frames exist and how to place them in time and space."""

    folder: Path
    frame_ids: list[int]
    """Frame numbers in capture order (those of odometry.csv, else of depth/)."""
    timestamps_s: np.ndarray
    """float64 (N,) device uptime, s (for display; the exact values are ``stamps_ns``)."""
    stamps_ns: np.ndarray
    """int64 (N,) device uptime, ns, parsed exactly from the CSV text."""
    intrinsics_depth: np.ndarray
    """3×3 K scaled from the colour image to the depth size."""
    depth_size: tuple[int, int]
    """(width, height) of the depth PNGs."""
    poses: np.ndarray | None
    """(N, 4, 4) world-from-device in the rig's convention (module docstring); None without odometry.csv."""
    has_confidence: bool
    has_imu: bool
    time_base: str
    skipped: list[SkippedFrame] = field(default_factory=list)
    """Frames the latest iteration skipped (missing or corrupt PNGs)."""

    def depth_path(self, frame_id: int) -> Path:
        return self.folder / "depth" / f"{frame_id:06d}.png"

    def confidence_path(self, frame_id: int) -> Path:
        return self.folder / "confidence" / f"{frame_id:06d}.png"

    @property
    def duration_s(self) -> float:
        return float(self.stamps_ns[-1] - self.stamps_ns[0]) / 1e9 if len(self.stamps_ns) else 0.0


@dataclass
class ImuSamples:
    stamps_ns: np.ndarray
    """int64 (M,) device uptime, ns."""
    values: np.ndarray
    """float64 (M, 6): a_x, a_y, a_z (m/s²), alpha_x, alpha_y, alpha_z (rad/s)."""


@dataclass
class ImportSummary:
    source: Path
    output: Path
    frames: int
    skipped: int
    width: int
    height: int
    duration_s: float
    imu_samples: int
    has_poses: bool
    has_confidence: bool


# -- CSV parsing --------------------------------------------------------------------------------
def _read_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8-sig").splitlines()  # -sig: tolerate a BOM from Windows tools
    except UnicodeDecodeError as exc:
        raise RigError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from exc
    except OSError as exc:
        raise RigError(f"{path}: cannot read: {exc.strerror}") from exc


def _number(text: str, path: Path, line_no: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise RigError(f"{path}: line {line_no}, column '{column}': {text!r} is not a number") from None
    if not math.isfinite(value):
        raise RigError(f"{path}: line {line_no}, column '{column}': {text!r} is not a finite number")
    return value


def _seconds_to_ns(text: str, path: Path, line_no: int) -> int:
    """Exact decimal seconds → integer ns (float64 would lose sub-µs digits of a large uptime)."""
    try:
        seconds = Decimal(text)
    except InvalidOperation:
        raise RigError(f"{path}: line {line_no}, column 'timestamp': {text!r} is not a number") from None
    if not seconds.is_finite():
        raise RigError(f"{path}: line {line_no}, column 'timestamp': {text!r} is not a finite number")
    return int((seconds * 1_000_000_000).to_integral_value())


def _csv_table(path: Path, required: tuple[str, ...]) -> tuple[dict[str, int], list[tuple[int, list[str]]]]:
    """Header → column index of each required name, and the non-blank data rows with their line numbers."""
    lines = _read_lines(path)
    if not lines or not lines[0].strip():
        raise RigError(f"{path}: line 1: empty, expected the header {', '.join(required)}")
    header = [name.strip().lower() for name in lines[0].split(",")]
    missing = [name for name in required if name not in header]
    if missing:
        raise RigError(f"{path}: line 1: missing column(s) {', '.join(missing)} (header is {lines[0].strip()!r})")
    index = {name: header.index(name) for name in required}
    rows = []
    for line_no, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) <= max(index.values()):
            raise RigError(f"{path}: line {line_no}: {len(fields)} fields, expected at least "
                           f"{max(index.values()) + 1} ({', '.join(required)})")
        rows.append((line_no, fields))
    return index, rows


def read_camera_matrix(path: Path) -> np.ndarray:
    """The 3×3 colour intrinsics, checked to be a pinhole matrix (naming the line at fault)."""
    lines = [(n, line) for n, line in enumerate(_read_lines(path), start=1) if line.strip()]
    if len(lines) != 3:
        raise RigError(f"{path}: {len(lines)} non-blank lines, expected 3 rows of a 3×3 matrix")
    rows = []
    for line_no, line in lines:
        fields = [f.strip() for f in line.split(",")]
        if len(fields) != 3:
            raise RigError(f"{path}: line {line_no}: expected 3 comma-separated numbers, got {line.strip()!r}")
        rows.append([_number(f, path, line_no, f"{j + 1}") for j, f in enumerate(fields)])
    k = np.array(rows)
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise RigError(f"{path}: line {lines[0][0] if k[0, 0] <= 0 else lines[1][0]}: focal length must be > 0")
    if not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[1, 0] != 0:
        bad = lines[2][0] if not np.allclose(k[2], [0.0, 0.0, 1.0]) else lines[1][0]
        raise RigError(f"{path}: line {bad}: not a pinhole camera matrix (expected rows fx 0 cx / 0 fy cy / 0 0 1)")
    return k


def scale_intrinsics(k_color: np.ndarray, depth_size: tuple[int, int],
                     color_size: tuple[int, int] = COLOR_SIZE) -> np.ndarray:
    """Colour K → depth K: same field of view, fewer pixels (fx, cx by W ratio; fy, cy by H ratio)."""
    sx, sy = depth_size[0] / color_size[0], depth_size[1] / color_size[1]
    k = np.array(k_color, float)
    k[0, :] *= sx
    k[1, :] *= sy
    return k


@dataclass
class _Odometry:
    frame_ids: list[int]
    stamps_ns: np.ndarray
    poses: np.ndarray
    lines: list[int]
    """The CSV line of each frame, for error messages."""


def read_odometry(path: Path) -> _Odometry:
    """Frame numbers, exact stamps and rig-convention poses from odometry.csv (module docstring)."""
    index, rows = _csv_table(path, ODOMETRY_COLUMNS)
    if not rows:
        raise RigError(f"{path}: no poses after the header")
    frame_ids, stamps, poses, lines = [], [], [], []
    for line_no, fields in rows:
        stamp = _seconds_to_ns(fields[index["timestamp"]], path, line_no)
        frame_text = fields[index["frame"]]
        if not frame_text.isdigit():
            raise RigError(f"{path}: line {line_no}, column 'frame': {frame_text!r} is not a frame number")
        frame_id = int(frame_text)
        if frame_ids and frame_id <= frame_ids[-1]:
            raise RigError(f"{path}: line {line_no}, column 'frame': {frame_id} does not follow {frame_ids[-1]}")
        if stamps and stamp <= stamps[-1]:
            raise RigError(f"{path}: line {line_no}, column 'timestamp': {fields[index['timestamp']]} "
                           f"is not after the previous line's")
        v = {c: _number(fields[index[c]], path, line_no, c) for c in ODOMETRY_COLUMNS[2:]}
        quaternion = np.array([v["qx"], v["qy"], v["qz"], v["qw"]])
        norm = float(np.linalg.norm(quaternion))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise RigError(f"{path}: line {line_no}, columns 'qx'..'qw': quaternion norm {norm:.4f}, expected 1")
        file_pose = np.eye(4)
        file_pose[:3, :3] = Rotation.from_quat(quaternion / norm).as_matrix()  # scalar-last, as Stray writes
        file_pose[:3, 3] = [v["x"], v["y"], v["z"]]
        frame_ids.append(frame_id)
        stamps.append(stamp)
        poses.append(FLIP_YZ @ file_pose)
        lines.append(line_no)
    return _Odometry(frame_ids, np.array(stamps, np.int64), np.array(poses), lines)


def read_imu(capture: StrayCapture) -> ImuSamples:
    """imu.csv, validated (line and column named); empty when the capture has none."""
    path = capture.folder / "imu.csv"
    if not capture.has_imu:
        return ImuSamples(np.zeros(0, np.int64), np.zeros((0, 6)))
    index, rows = _csv_table(path, IMU_COLUMNS)
    stamps = [_seconds_to_ns(fields[index["timestamp"]], path, n) for n, fields in rows]
    for (line_no, fields), before, stamp in zip(rows[1:], stamps, stamps[1:]):
        if stamp < before:
            raise RigError(f"{path}: line {line_no}, column 'timestamp': {fields[index['timestamp']]} "
                           f"is before the previous line's")
    values = [[_number(fields[index[c]], path, n, c) for c in IMU_COLUMNS[1:]] for n, fields in rows]
    return ImuSamples(np.array(stamps, np.int64), np.array(values, float).reshape(-1, 6))


# -- PNGs ---------------------------------------------------------------------------------------
def _decode_png(path: Path) -> np.ndarray | None:
    """The image as stored (bit depth kept), or None when the file is missing, empty or corrupt."""
    try:
        data = np.fromfile(path, np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)


def _frame_numbers(folder: Path) -> list[int]:
    """Numbers of the NNNNNN.png files in ``folder``, sorted; other names are ignored."""
    numbers = []
    for entry in folder.iterdir():
        match = _FRAME_FILE.match(entry.name)
        if match:
            numbers.append(int(match.group(1)))
    return sorted(numbers)


def _warn_gaps(depth_dir: Path, numbers: list[int]) -> None:
    missing = numbers[-1] - numbers[0] + 1 - len(numbers)
    if missing:
        first = next(a for a, b in zip(numbers, numbers[1:]) if b != a + 1) + 1
        log.warning("%s: %d frame number(s) missing between %06d and %06d (first missing: %06d.png)",
                    depth_dir, missing, numbers[0], numbers[-1], first)


def _depth_size(capture_folder: Path, frame_ids: list[int]) -> tuple[int, int]:
    """(width, height) of the first readable depth PNG, which must be single-channel uint16."""
    for frame_id in frame_ids:
        path = capture_folder / "depth" / f"{frame_id:06d}.png"
        image = _decode_png(path)
        if image is None:
            continue
        _check_depth_image(image, path)
        return image.shape[1], image.shape[0]
    raise RigError(f"{capture_folder / 'depth'}: none of the {len(frame_ids)} depth PNGs can be read")


def _check_depth_image(image: np.ndarray, path: Path) -> None:
    if image.dtype != np.uint16 or image.ndim != 2:
        channels = 1 if image.ndim == 2 else image.shape[2]
        raise RigError(f"{path}: depth PNG is {image.dtype} with {channels} channel(s), "
                       f"expected 16-bit single-channel millimetres")


# -- reading a capture --------------------------------------------------------------------------
def read_capture(folder: str | Path, color_size: tuple[int, int] = COLOR_SIZE) -> StrayCapture:
    """Validate a Stray Scanner folder and read its metadata; bad input is a one-line RigError."""
    folder = Path(folder)
    if not folder.exists():
        raise RigError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise RigError(f"{folder}: not a folder (expected a Stray Scanner capture folder)")
    depth_dir, camera_matrix_path = folder / "depth", folder / "camera_matrix.csv"
    if not depth_dir.is_dir():
        raise RigError(f"{folder}: not a Stray Scanner capture (no depth/ folder)")
    if not camera_matrix_path.is_file():
        raise RigError(f"{folder}: not a Stray Scanner capture (no camera_matrix.csv)")
    k_color = read_camera_matrix(camera_matrix_path)
    pngs = _frame_numbers(depth_dir)
    if not pngs:
        raise RigError(f"{depth_dir}: no depth PNGs (expected NNNNNN.png)")
    _warn_gaps(depth_dir, pngs)

    odometry_path = folder / "odometry.csv"
    if odometry_path.is_file():
        odometry = read_odometry(odometry_path)
        _check_frames_have_depth(odometry, set(pngs), odometry_path, depth_dir)
        frame_ids, stamps_ns, poses = odometry.frame_ids, odometry.stamps_ns, odometry.poses
        time_base = "device uptime (ARFrame.timestamp from odometry.csv)"
    else:
        log.warning("%s: no odometry.csv: no poses, times assumed at %g Hz", folder, NOMINAL_RATE_HZ)
        frame_ids, poses = pngs, None
        stamps_ns = np.array([round(i * 1e9 / NOMINAL_RATE_HZ) for i in pngs], np.int64)
        time_base = f"frame number / {NOMINAL_RATE_HZ:g} Hz (no odometry.csv)"

    depth_size = _depth_size(folder, frame_ids)
    confidence_dir = folder / "confidence"
    return StrayCapture(
        folder=folder, frame_ids=list(frame_ids), timestamps_s=stamps_ns / 1e9, stamps_ns=stamps_ns,
        intrinsics_depth=scale_intrinsics(k_color, depth_size, color_size), depth_size=depth_size, poses=poses,
        has_confidence=confidence_dir.is_dir() and bool(_frame_numbers(confidence_dir)),
        has_imu=(folder / "imu.csv").is_file(), time_base=time_base,
    )


def _check_frames_have_depth(odometry: _Odometry, pngs: set[int], odometry_path: Path, depth_dir: Path) -> None:
    """Poses without a depth PNG are skipped when the frames are read (field captures lose frames; they are
    counted and named then); PNGs without a pose have no time and are dropped (warning)."""
    lost = [frame_id for frame_id in odometry.frame_ids if frame_id not in pngs]
    if lost:
        log.warning("%s: %d frame(s) of odometry.csv have no depth PNG (first %06d.png); they are skipped",
                    depth_dir, len(lost), lost[0])
    unlisted = pngs - set(odometry.frame_ids)
    if unlisted:
        log.warning("%s: %d depth PNG(s) not in odometry.csv (first %06d) are left out: they have no timestamp",
                    depth_dir, len(unlisted), min(unlisted))


# -- iterating frames ---------------------------------------------------------------------------
@dataclass
class _LoadedFrame:
    position: int
    """Index into the capture's frame_ids."""
    depth_mm: np.ndarray
    """uint16 (H, W), pixels below the confidence threshold zeroed."""
    confidence: np.ndarray | None


def _load_frame(capture: StrayCapture, position: int, min_confidence: int) -> _LoadedFrame | SkippedFrame:
    """One frame's depth (filtered by confidence) or, when a PNG is missing or corrupt, why it is skipped."""
    frame_id = capture.frame_ids[position]
    depth_path = capture.depth_path(frame_id)
    depth = _decode_png(depth_path)
    if depth is None:
        return SkippedFrame(frame_id, depth_path, "missing or corrupt depth PNG")
    _check_depth_image(depth, depth_path)
    if (depth.shape[1], depth.shape[0]) != capture.depth_size:
        raise RigError(f"{depth_path}: depth PNG is {depth.shape[1]}×{depth.shape[0]}, "
                       f"the capture's first is {capture.depth_size[0]}×{capture.depth_size[1]}")
    confidence = None
    if capture.has_confidence:
        confidence_path = capture.confidence_path(frame_id)
        confidence = _decode_png(confidence_path)
        if confidence is None:
            return SkippedFrame(frame_id, confidence_path, "missing or corrupt confidence PNG")
        if confidence.dtype != np.uint8 or confidence.shape != depth.shape:
            raise RigError(f"{confidence_path}: confidence PNG is {confidence.dtype} {confidence.shape}, "
                           f"expected uint8 {depth.shape}")
        if min_confidence > 0:
            depth = np.where(confidence >= min_confidence, depth, 0).astype(np.uint16)
    return _LoadedFrame(position, depth, confidence)


def _check_min_confidence(min_confidence: int) -> None:
    if min_confidence not in (0, 1, 2):
        raise RigError(f"--min-confidence {min_confidence}: expected 0, 1 or 2 (ARKit confidence levels)")


def _iter_loaded(capture: StrayCapture, min_confidence: int) -> Iterator[_LoadedFrame]:
    """Loaded frames in capture order; skipped ones are logged and recorded on ``capture.skipped``."""
    _check_min_confidence(min_confidence)
    capture.skipped.clear()
    for position in range(len(capture.frame_ids)):
        loaded = _load_frame(capture, position, min_confidence)
        if isinstance(loaded, SkippedFrame):
            log.warning("%s: %s, frame %06d skipped", loaded.path, loaded.reason, loaded.frame_id)
            capture.skipped.append(loaded)
            continue
        yield loaded


def iter_strayscanner_frames(capture: StrayCapture, min_confidence: int = 1) -> Iterator[recording.DepthFrame]:
    """The capture as the pipeline's depth frames (metres, exact uptime stamps, intrinsics, rig-convention pose).

    Pixels with confidence below ``min_confidence`` become 0 (no return), as in
    the reference reader. Frames whose PNG is missing or corrupt are skipped
    with a warning and listed on ``capture.skipped``; ``index`` counts the
    frames yielded, as :func:`rig.recording.iter_depth_frames` does.
    """
    for index, loaded in enumerate(_iter_loaded(capture, min_confidence)):
        p = loaded.position
        yield recording.DepthFrame(
            index=index, stamp_ns=int(capture.stamps_ns[p]),
            depth_m=loaded.depth_mm.astype(np.float32) * np.float32(DEPTH_UNIT_M),
            intrinsics=capture.intrinsics_depth.copy(),
            world_from_device=None if capture.poses is None else capture.poses[p].copy(),
        )


# -- import to MCAP -----------------------------------------------------------------------------
def _write_confidence(writer: recording.RecordingWriter, confidence: np.ndarray, stamp_ns: int) -> None:
    """ARKit confidence as mono8 (values 0/1/2, not scaled, so a reader gets the levels back)."""
    h, w = confidence.shape
    stamp = Timestamp(seconds=stamp_ns // 1_000_000_000, nanos=stamp_ns % 1_000_000_000)
    msg = RawImage(timestamp=stamp, frame_id=FRAME_LIDAR, width=w, height=h,
                   encoding="mono8", step=w, data=np.ascontiguousarray(confidence, np.uint8).tobytes())
    writer.write_proto(topics.CONFIDENCE, msg, stamp_ns, stamp_ns,
                       metadata={META_CONFIDENCE_LEVELS: "0 low, 1 medium, 2 high (ARConfidenceLevel)"})


def _write_imu_until(writer: recording.RecordingWriter, imu: ImuSamples, start: int, until_ns: int | None) -> int:
    """IMU samples from ``start`` up to and including ``until_ns`` (all if None); returns the next index."""
    end = len(imu.stamps_ns) if until_ns is None else int(np.searchsorted(imu.stamps_ns, until_ns, side="right"))
    for i in range(start, end):
        stamp = int(imu.stamps_ns[i])
        payload = {"t_s": stamp / 1e9, **dict(zip(IMU_COLUMNS[1:], imu.values[i].tolist()))}
        writer.write_json(topics.IMU, payload, stamp, schema=schemas.STRAYSCANNER_IMU)
    return max(end, start)


@dataclass
class _Written:
    frames: int = 0
    first_ns: int = 0
    last_ns: int = 0


def _write_streams(writer: recording.RecordingWriter, capture: StrayCapture, imu: ImuSamples, min_confidence: int,
                   show_progress: bool) -> _Written:
    """Depth, calibration (once), pose and confidence per frame, IMU interleaved in time order."""
    width, height = capture.depth_size
    written, imu_next, advanced = _Written(), 0, 0
    with progress_bar(f"importing {capture.folder.name}", len(capture.frame_ids), enabled=show_progress) as advance:
        for loaded in _iter_loaded(capture, min_confidence):
            stamp = int(capture.stamps_ns[loaded.position])
            imu_next = _write_imu_until(writer, imu, imu_next, stamp)
            if written.frames == 0:
                writer.write_calibration(capture.intrinsics_depth, width, height, stamp)
                written.first_ns = stamp
            if capture.poses is not None:
                writer.write_pose(capture.poses[loaded.position], stamp)
            if loaded.confidence is not None:
                _write_confidence(writer, loaded.confidence, stamp)
            writer.write_depth(loaded.depth_mm, DEPTH_UNIT_M, stamp, stamp, sensor=SENSOR_NAME)
            written.frames += 1
            written.last_ns = stamp
            advance(loaded.position + 1 - advanced)  # skipped frames count as done too
            advanced = loaded.position + 1
        _write_imu_until(writer, imu, imu_next, None)
    return written


def _trial_metadata(capture: StrayCapture, written: _Written, min_confidence: int,
                    participant: str | None) -> dict[str, Any]:
    trial: dict[str, Any] = {
        "protocol": "import", "source": "strayscanner", "sensor": SENSOR_NAME, "folder": capture.folder.resolve().name,
        "frames": written.frames, "skipped_frames": len(capture.skipped),
        "skipped": [f"{s.frame_id:06d}: {s.reason}" for s in capture.skipped[:100]],
        "duration_s": (written.last_ns - written.first_ns) / 1e9, "min_confidence": min_confidence,
        "time_base": capture.time_base, "has_poses": capture.poses is not None,
        "pose_convention": "rig world (x right, y down, z forward) = ARKit world turned 180° about x",
    }
    if participant is not None:
        trial["participant"] = participant
    return trial


def import_strayscanner(folder: str | Path, output: str | Path, participant: str | None = None,
                        min_confidence: int = 1, show_progress: bool = True, force: bool = False) -> ImportSummary:
    """Convert a Stray Scanner capture to the rig's MCAP recording (depth, calibration, poses, confidence, IMU).

    Everything that can be checked up front is (folder, CSVs, IMU, the participant's pseudonym, the
    output) before the output is created; it is written under a temporary name and renamed when
    complete, so a failed import never leaves a plausible-looking recording behind. Missing or
    corrupt PNGs are skipped, counted and named (``trial.skipped`` metadata).
    """
    from rig.archive import validate_pseudonym
    from rig.outputs import atomic_output, check_output

    _check_min_confidence(min_confidence)
    if participant is not None:
        validate_pseudonym(participant)
    output = Path(output)
    check_output(output, [folder], force)
    capture = read_capture(folder)
    imu = read_imu(capture)
    with atomic_output(output, [folder], force) as partial:
        with recording.RecordingWriter(partial) as writer:
            written = _write_streams(writer, capture, imu, min_confidence, show_progress)
            if written.frames == 0:
                raise RigError(f"{capture.folder}: every depth frame was unreadable ({len(capture.skipped)} skipped)")
            writer.add_metadata("trial", _trial_metadata(capture, written, min_confidence, participant))
            writer.add_metadata("software", {"lidar_rig": software_version(),
                                             "format_version": FORMAT_VERSION})
    return ImportSummary(capture.folder, output, written.frames, len(capture.skipped), *capture.depth_size,
                         (written.last_ns - written.first_ns) / 1e9, len(imu.stamps_ns), capture.poses is not None,
                         capture.has_confidence)


def cli_import_strayscanner(args: Any) -> int:
    """``rig import strayscanner DIR -o FILE.mcap [--min-confidence N] [--participant ID]``."""
    folder = Path(args.folder)
    output = Path(args.output) if args.output else folder.resolve().parent / f"{folder.resolve().name}.mcap"
    s = import_strayscanner(folder, output, participant=args.participant, min_confidence=args.min_confidence,
                            force=args.force)
    print(f"{s.source} -> {s.output}: {s.frames} depth frames {s.width}x{s.height} over {s.duration_s:.2f} s "
          f"({s.skipped} skipped), {s.imu_samples} IMU samples, poses {'yes' if s.has_poses else 'no'}, "
          f"confidence {'yes' if s.has_confidence else 'no'}")
    if args.json:
        from dataclasses import asdict

        from rig import strict_json

        strict_json.emit(asdict(s), default=str)
    return 0


__all__ = [
    "StrayCapture", "SkippedFrame", "ImportSummary", "ImuSamples", "read_capture", "read_imu", "read_odometry",
    "read_camera_matrix", "scale_intrinsics", "iter_strayscanner_frames", "import_strayscanner",
    "cli_import_strayscanner", "FLIP_YZ",
]

"""RealSense ``.bag`` files (realsense-viewer recordings) through the L515 driver, and their import to MCAP.

Playback goes through ``rs.config.enable_device_from_file`` with real-time
playback off, so every recorded frame comes out, at the consumer's pace, with
the frame numbers, timestamps and metadata the camera wrote.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from drivers.l515.driver import L515, L515Config, L515DepthFrame, StreamState
from rig.errors import RigError

SECONDS_TO_NS = 1_000_000_000


@dataclass
class BagImportSummary:
    source: Path
    output: Path
    frames: int
    dropped: int
    width: int
    height: int
    timestamp_domain: str


def _bag_config(path: Path, color: bool = False) -> L515Config:
    """Stream the depth mode the bag holds (and its colour mode, if asked for)."""
    import pyrealsense2 as rs

    try:
        dev = rs.context().load_device(str(path))
    except RuntimeError as exc:
        raise RigError(f"{path}: not a readable RealSense .bag ({exc})") from exc
    modes: dict[rs.stream, tuple[int, int, int]] = {}
    for sensor in dev.query_sensors():
        for p in sensor.get_stream_profiles():
            if p.stream_type() in (rs.stream.depth, rs.stream.color):
                v = p.as_video_stream_profile()
                modes.setdefault(p.stream_type(), (v.width(), v.height(), p.fps()))
    del dev
    if rs.stream.depth not in modes:
        raise RigError(f"{path}: the .bag holds no depth stream")
    if color and rs.stream.color not in modes:
        raise RigError(f"{path}: colour asked for but the .bag holds no colour stream")
    w, h, fps = modes[rs.stream.depth]
    try:
        cfg = L515Config(width=w, height=h, fps=fps)
    except RigError as exc:
        raise RigError(f"{path}: not an L515 depth recording ({exc})") from exc
    if color:
        cfg.color, (cfg.color_width, cfg.color_height, _) = True, modes[rs.stream.color]
    return cfg


def iter_bag_frames(path: str | Path, color: bool = False) -> Iterator[L515DepthFrame]:
    """Every depth frame of a .bag in recorded order (with aligned colour if asked for);
    a bad file is a one-line RigError."""
    path = Path(path)
    if not path.is_file():
        raise RigError(f"{path}: no such RealSense .bag file")
    cam = L515.from_bag(path, _bag_config(path, color))
    cam.open()
    cam.start()
    try:
        yield from cam.frames()
        if cam.state is StreamState.LOST:
            raise RigError(f"{path}: playback failed ({cam.loss_reason})")
    finally:
        cam.stop()


def import_bag(path: str | Path, output: str | Path, force: bool = False) -> BagImportSummary:
    """Convert a .bag's depth stream to the rig's MCAP recording (depth + calibration).

    The output is checked first (never the input, never an existing file unless ``force``), written
    under a temporary name and renamed only when complete: a failed import leaves nothing behind.
    """
    from rig.outputs import atomic_output, check_output
    from rig.recording import RecordingWriter

    path, output = Path(path), Path(output)
    check_output(output, [path], force)
    if not path.is_file():
        raise RigError(f"{path}: no such RealSense .bag file")
    frames = dropped = 0
    first: L515DepthFrame | None = None
    with atomic_output(output, [path], force) as partial, RecordingWriter(partial) as writer:
        for frame in iter_bag_frames(path):
            if first is None:
                first = frame
                writer.add_metadata("source", {
                    "kind": "realsense-bag", "file": path.name, "timestamp_domain": frame.timestamp_domain,
                    "time_base": "device timestamps of the bag (not a host timeline)",
                })
            stamp_ns = int(round(frame.device_timestamp_s * SECONDS_TO_NS))
            if frames == 0 or frame.intrinsics != first.intrinsics:
                writer.write_calibration(frame.intrinsics.matrix, frame.intrinsics.width, frame.intrinsics.height,
                                         stamp_ns, distortion=list(frame.intrinsics.coeffs))
            writer.write_depth(frame.depth, frame.depth_unit_m, stamp_ns, stamp_ns, sensor="l515")
            frames += 1
            dropped += frame.dropped_before
        if first is None:
            raise RigError(f"{path}: the .bag holds no depth frames")
    return BagImportSummary(path, output, frames, dropped, first.intrinsics.width, first.intrinsics.height,
                            first.timestamp_domain)


def cli_import_realsense(args: object) -> int:
    """``rig import realsense FILE.bag -o FILE.mcap``."""
    src = Path(getattr(args, "file"))
    out = Path(getattr(args, "output") or src.with_suffix(".mcap"))
    summary = import_bag(src, out, force=bool(getattr(args, "force", False)))
    print(f"{summary.source} -> {summary.output}: {summary.frames} depth frames "
          f"{summary.width}x{summary.height} ({summary.dropped} dropped in the recording, "
          f"timestamps {summary.timestamp_domain})")
    if getattr(args, "json", False):
        from dataclasses import asdict

        from rig import strict_json

        strict_json.emit(asdict(summary), default=str)
    return 0


__all__ = ["iter_bag_frames", "import_bag", "BagImportSummary", "cli_import_realsense"]

"""Stray Scanner import: conventions, exact round trips and one-line errors for bad folders.

Captures are rendered by the scene simulator and written as the app writes them
(tests/fixtures_strayscanner.py); the importer must give back the scene's
depth, intrinsics, poses and times.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from fixtures_strayscanner import COLOR_H, COLOR_W, SyntheticCapture, write_capture
from mcap.reader import make_reader

from rig import cli, recording
from rig.errors import RigError
from rig.format.topics import CONFIDENCE as TOPIC_CONFIDENCE
from rig.format.topics import IMU as TOPIC_IMU
from rig.importers.strayscanner import (
    import_strayscanner,
    iter_strayscanner_frames,
    read_capture,
    scale_intrinsics,
)

N_FRAMES = 12


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> SyntheticCapture:
    return write_capture(tmp_path_factory.mktemp("stray") / "capture", n_frames=N_FRAMES)


@pytest.fixture
def capture_copy(pristine: SyntheticCapture, tmp_path: Path) -> Path:
    """A private copy to damage."""
    return Path(shutil.copytree(pristine.folder, tmp_path / "capture"))


def _rig_error(folder: Path) -> str:
    with pytest.raises(RigError) as info:
        capture = read_capture(folder)
        list(iter_strayscanner_frames(capture))
    message = str(info.value)
    assert "\n" not in message
    return message


# -- reading ------------------------------------------------------------------------------------
def test_capture_metadata_matches_the_scene(pristine: SyntheticCapture) -> None:
    capture = read_capture(pristine.folder)
    assert capture.frame_ids == pristine.frame_ids
    assert capture.depth_size == (256, 192)
    assert capture.has_confidence and capture.has_imu
    np.testing.assert_array_equal(capture.stamps_ns, pristine.stamps_ns)  # exact, though uptime is ~1e5 s
    np.testing.assert_allclose(capture.intrinsics_depth, pristine.intrinsics_depth, rtol=1e-12)
    assert capture.poses is not None
    np.testing.assert_allclose(capture.poses, np.array(pristine.world_from_device), atol=1e-12)
    # The device really moves in these captures, so the pose check is not vacuous.
    assert np.ptp(capture.poses[:, 2, 3]) > 0.01
    relative_s = (capture.stamps_ns - capture.stamps_ns[0]) / 1e9
    np.testing.assert_allclose(relative_s, pristine.scene_times_s, atol=1e-9)


def test_intrinsics_scale_from_colour_to_depth_size() -> None:
    k_color = np.array([[1450.0, 0.0, 960.0], [0.0, 1460.0, 720.0], [0.0, 0.0, 1.0]])
    k = scale_intrinsics(k_color, (256, 192), (COLOR_W, COLOR_H))
    np.testing.assert_allclose(k, [[1450.0 * 256 / 1920, 0, 128.0], [0, 1460.0 * 192 / 1440, 96.0], [0, 0, 1]])


def test_pose_conventions_on_hand_written_lines(capture_copy: Path) -> None:
    """The file's quaternion already has the app's 180°-about-x camera flip; the world is ARKit's (y up)."""
    h = np.sqrt(0.5)
    (capture_copy / "odometry.csv").write_text(
        "timestamp, frame, x, y, z, qx, qy, qz, qw\n"
        "10.0, 000000, 0, 0, 0, 1, 0, 0, 0\n"  # ARKit identity: looking along ARKit −z, level
        "10.1, 000001, 0, 0.5, -1, 1, 0, 0, 0\n"  # raised 0.5 m, moved 1 m along the view direction
        f"10.2, 000002, 0, 0, 0, {h}, 0, {-h}, 0\n"  # turned 90° left (about ARKit's up axis)
    )
    poses = read_capture(capture_copy).poses
    assert poses is not None
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(poses[1][:3, 3], [0.0, -0.5, 1.0], atol=1e-12)  # up is −y, forward is +z
    # Looking left (−x), camera y still down (+y), camera x (right) now forward (+z).
    np.testing.assert_allclose(poses[2][:3, :3], [[0, 0, -1], [0, 1, 0], [1, 0, 0]], atol=1e-12)


def test_frames_are_metres_with_confidence_filter(pristine: SyntheticCapture) -> None:
    capture = read_capture(pristine.folder)
    everything = list(iter_strayscanner_frames(capture, min_confidence=0))
    assert [f.index for f in everything] == list(range(N_FRAMES))
    for frame, mm in zip(everything, pristine.depth_mm):
        assert frame.depth_m.dtype == np.float32
        np.testing.assert_array_equal(np.round(frame.depth_m * 1000).astype(np.uint16), mm)
    confident = list(iter_strayscanner_frames(capture, min_confidence=2))
    for frame, mm, conf in zip(confident, pristine.depth_mm, pristine.confidence):
        expected = np.where(conf >= 2, mm, 0)
        np.testing.assert_array_equal(np.round(frame.depth_m * 1000).astype(np.uint16), expected)
        assert ((conf < 2) & (mm > 0)).any()  # the filter had something to remove
    assert [f.stamp_ns for f in confident] == pristine.stamps_ns
    assert capture.skipped == []


# -- import -------------------------------------------------------------------------------------
def test_import_round_trips_depth_calibration_poses_and_times(pristine: SyntheticCapture, tmp_path: Path) -> None:
    out = tmp_path / "imported.mcap"
    summary = import_strayscanner(pristine.folder, out, participant="P07", min_confidence=0, show_progress=False)
    assert (summary.frames, summary.skipped, summary.width, summary.height) == (N_FRAMES, 0, 256, 192)
    assert summary.imu_samples == pristine.imu_rows
    frames = list(recording.iter_depth_frames(out))
    assert len(frames) == N_FRAMES
    for frame, mm, pose, stamp in zip(frames, pristine.depth_mm, pristine.world_from_device, pristine.stamps_ns):
        np.testing.assert_array_equal(np.round(frame.depth_m * 1000).astype(np.uint16), mm)
        np.testing.assert_allclose(frame.intrinsics, pristine.intrinsics_depth, rtol=1e-12)
        np.testing.assert_allclose(frame.world_from_device, pose, atol=1e-9)
        assert frame.stamp_ns == stamp
    info = recording.read_info(out)
    assert info.depth_unit_m == 0.001
    assert info.topics[TOPIC_IMU] == pristine.imu_rows and info.topics[TOPIC_CONFIDENCE] == N_FRAMES
    trial = info.metadata["trial"]
    assert (trial["protocol"], trial["source"], trial["sensor"]) == ("import", "strayscanner", "iphone13promax")
    assert (trial["folder"], trial["frames"], trial["participant"]) == ("capture", N_FRAMES, "P07")
    assert trial["duration_s"] == pytest.approx((pristine.stamps_ns[-1] - pristine.stamps_ns[0]) / 1e9)
    assert "lidar_rig" in info.metadata["software"]


def test_imported_confidence_and_imu_are_readable(pristine: SyntheticCapture, tmp_path: Path) -> None:
    out = tmp_path / "imported.mcap"
    import_strayscanner(pristine.folder, out, show_progress=False)
    confidence, imu = [], []
    with open(out, "rb") as stream:
        reader = make_reader(stream, decoder_factories=recording.decoders())
        for _s, channel, message, decoded in reader.iter_decoded_messages(topics=[TOPIC_CONFIDENCE, TOPIC_IMU]):
            if channel.topic == TOPIC_CONFIDENCE:
                assert decoded.encoding == "mono8"
                confidence.append(np.frombuffer(decoded.data, np.uint8).reshape(decoded.height, decoded.width))
            else:
                imu.append((message.log_time, decoded))
    for got, want in zip(confidence, pristine.confidence, strict=True):
        np.testing.assert_array_equal(got, want)
    assert len(imu) == pristine.imu_rows
    assert all(abs(d["a_y"] + 9.81) < 0.2 and d["t_s"] == pytest.approx(t / 1e9) for t, d in imu)


def test_pipeline_iterator_equals_reading_the_import(pristine: SyntheticCapture, tmp_path: Path) -> None:
    out = tmp_path / "imported.mcap"
    import_strayscanner(pristine.folder, out, show_progress=False)  # default min_confidence=1 on both sides
    direct = list(iter_strayscanner_frames(read_capture(pristine.folder)))
    via_mcap = list(recording.iter_depth_frames(out))
    assert len(direct) == len(via_mcap) == N_FRAMES
    for a, b in zip(direct, via_mcap):
        assert (a.index, a.stamp_ns) == (b.index, b.stamp_ns)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        np.testing.assert_array_equal(a.intrinsics, b.intrinsics)
        np.testing.assert_allclose(a.world_from_device, b.world_from_device, atol=1e-12)


def test_cli_import_prints_one_summary_line(pristine: SyntheticCapture, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli.mcap"
    assert cli.main(["import", "strayscanner", str(pristine.folder), "-o", str(out), "--min-confidence", "2"]) == 0
    printed = capsys.readouterr().out.strip()
    assert "\n" not in printed and f"{N_FRAMES} depth frames 256x192" in printed
    assert recording.read_info(out).metadata["trial"]["min_confidence"] == 2


def test_cli_bad_folder_is_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "empty").mkdir()
    assert cli.main(["import", "strayscanner", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "not a Stray Scanner capture" in err and "Traceback" not in err


# -- damaged frames -----------------------------------------------------------------------------
def test_corrupt_png_mid_capture_is_skipped_and_counted(capture_copy: Path, tmp_path: Path,
                                                        caplog: pytest.LogCaptureFixture) -> None:
    bad = capture_copy / "depth" / "000005.png"
    bad.write_bytes(bad.read_bytes()[:200])  # truncated mid-IDAT, as a broken copy leaves it
    capture = read_capture(capture_copy)
    with caplog.at_level(logging.WARNING):
        frames = list(iter_strayscanner_frames(capture))
    assert len(frames) == N_FRAMES - 1 and 5 not in [f.index for f in frames[:5]]
    assert [s.frame_id for s in capture.skipped] == [5] and capture.skipped[0].path == bad
    assert any(str(bad) in r.getMessage() for r in caplog.records)
    summary = import_strayscanner(capture_copy, tmp_path / "out.mcap", show_progress=False)
    assert (summary.frames, summary.skipped) == (N_FRAMES - 1, 1)
    assert recording.read_info(tmp_path / "out.mcap").metadata["trial"]["skipped_frames"] == 1


def test_corrupt_confidence_png_skips_the_frame(capture_copy: Path) -> None:
    (capture_copy / "confidence" / "000003.png").write_bytes(b"not a png")
    capture = read_capture(capture_copy)
    assert len(list(iter_strayscanner_frames(capture))) == N_FRAMES - 1
    assert [(s.frame_id, s.path.parent.name) for s in capture.skipped] == [(3, "confidence")]


def test_gap_in_png_numbering_is_a_warning(capture_copy: Path, caplog: pytest.LogCaptureFixture) -> None:
    (capture_copy / "depth" / "000004.png").unlink()
    lines = (capture_copy / "odometry.csv").read_text().splitlines()
    (capture_copy / "odometry.csv").write_text("\n".join(l for l in lines if ", 000004," not in l) + "\n")
    with caplog.at_level(logging.WARNING):
        capture = read_capture(capture_copy)
    assert 4 not in capture.frame_ids and len(capture.frame_ids) == N_FRAMES - 1
    assert any("missing" in r.getMessage() and "000004.png" in r.getMessage() for r in caplog.records)


def test_without_odometry_frames_have_no_pose(capture_copy: Path, caplog: pytest.LogCaptureFixture) -> None:
    (capture_copy / "odometry.csv").unlink()
    with caplog.at_level(logging.WARNING):
        capture = read_capture(capture_copy)
    assert capture.poses is None and any("odometry.csv" in r.getMessage() for r in caplog.records)
    frames = list(iter_strayscanner_frames(capture))
    assert len(frames) == N_FRAMES and frames[0].world_from_device is None
    assert frames[1].stamp_ns - frames[0].stamp_ns == round(1e9 / 60)


# -- bad input: one-line RigErrors naming the file and line/field --------------------------------
def test_not_a_folder(tmp_path: Path) -> None:
    path = tmp_path / "capture.zip"
    path.write_bytes(b"PK")
    assert _rig_error(path) == f"{path}: not a folder (expected a Stray Scanner capture folder)"
    assert str(tmp_path / "nope") in _rig_error(tmp_path / "nope")


@pytest.mark.parametrize("remove, named", [
    ("depth", "no depth/ folder"), ("camera_matrix.csv", "no camera_matrix.csv"),
])
def test_not_a_stray_scanner_capture(capture_copy: Path, remove: str, named: str) -> None:
    target = capture_copy / remove
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    message = _rig_error(capture_copy)
    assert message.startswith(str(capture_copy)) and "not a Stray Scanner capture" in message and named in message


@pytest.mark.parametrize("text, message", [
    ("1450.0, 0.0, 960.0\n0.0, 1460.0\n0.0, 0.0, 1.0\n",
     "line 2: expected 3 comma-separated numbers, got '0.0, 1460.0'"),
    ("1450.0, 0.0, 960.0\n0.0, 1460.0, 720.0\n0.0, abc, 1.0\n", "line 3, column '2': 'abc' is not a number"),
    ("1450.0, 0.0, 960.0\n0.0, 1460.0, 720.0\n", "2 non-blank lines, expected 3 rows of a 3×3 matrix"),
    ("1450.0, 0.0, 960.0\n0.0, 1460.0, 720.0\n0.0, 0.0, 0.0\n",
     "line 3: not a pinhole camera matrix (expected rows fx 0 cx / 0 fy cy / 0 0 1)"),
])
def test_malformed_camera_matrix(capture_copy: Path, text: str, message: str) -> None:
    path = capture_copy / "camera_matrix.csv"
    path.write_text(text)
    assert _rig_error(capture_copy) == f"{path}: {message}"


def test_odometry_missing_column(capture_copy: Path) -> None:
    path = capture_copy / "odometry.csv"
    lines = path.read_text().splitlines()
    lines[0] = "timestamp, frame, x, y, z, qx, qy, qz"
    path.write_text("\n".join(lines))
    message = _rig_error(capture_copy)
    assert message.startswith(f"{path}: line 1: missing column(s) qw")


@pytest.mark.parametrize("line_index, column, value", [(4, 3, "1.2.3"), (2, 0, "soon"), (7, 8, "nan")])
def test_odometry_bad_number(capture_copy: Path, line_index: int, column: int, value: str) -> None:
    path = capture_copy / "odometry.csv"
    lines = path.read_text().splitlines()
    fields = lines[line_index].split(", ")
    fields[column] = value
    lines[line_index] = ", ".join(fields)
    path.write_text("\n".join(lines))
    name = ("timestamp", "frame", "x", "y", "z", "qx", "qy", "qz", "qw")[column]
    message = _rig_error(capture_copy)
    assert message.startswith(f"{path}: line {line_index + 1}, column '{name}': '{value}' is not a")


def test_a_run_of_missing_frames_and_a_corrupt_png_are_analysed_around_counted_and_named(
        capture_copy: Path, tmp_path: Path) -> None:
    """Field captures lose frames: what is there is imported and analysed; the gaps are named."""
    for frame in (4, 5, 6):
        (capture_copy / "depth" / f"{frame:06d}.png").unlink()
    (capture_copy / "depth" / "000009.png").write_bytes(b"\x89PNG truncated")
    total = len(read_capture(capture_copy).frame_ids)
    summary = import_strayscanner(capture_copy, tmp_path / "out.mcap", show_progress=False)
    assert summary.skipped == 4 and summary.frames == total - 4
    trial = recording.read_info(tmp_path / "out.mcap").metadata["trial"]
    assert trial["skipped_frames"] == 4
    assert [s.split(":")[0] for s in trial["skipped"]] == ["000004", "000005", "000006", "000009"]
    from pipeline.analyze import frames_from

    frames, count, notes = frames_from(capture_copy)
    assert count == total and sum(1 for _ in frames) == total - 4
    (note,) = notes()
    assert note.startswith(f"4 of {total} frames") and "000004" in note and "000009" in note


def test_odometry_damaged_quaternion_and_time_order(capture_copy: Path) -> None:
    path = capture_copy / "odometry.csv"
    original = path.read_text().splitlines()
    lines = list(original)
    lines[3] = ", ".join(lines[3].split(", ")[:5] + ["0.5", "0", "0", "0"])
    path.write_text("\n".join(lines))
    assert _rig_error(capture_copy).startswith(f"{path}: line 4, columns 'qx'..'qw': quaternion norm 0.5000")
    lines = list(original)
    lines[3], lines[4] = lines[4], lines[3]
    path.write_text("\n".join(lines))
    assert _rig_error(capture_copy).startswith(f"{path}: line 5, column 'frame': 2 does not follow 3")


def test_eight_bit_depth_png_is_an_error_naming_it(capture_copy: Path) -> None:
    import cv2

    png = capture_copy / "depth" / "000000.png"
    cv2.imwrite(str(png), np.zeros((192, 256), np.uint8))
    expected = f"{png}: depth PNG is uint8 with 1 channel(s), expected 16-bit single-channel millimetres"
    assert _rig_error(capture_copy) == expected


def test_bad_imu_lines_name_line_and_column(capture_copy: Path, tmp_path: Path) -> None:
    path = capture_copy / "imu.csv"
    original = path.read_text().splitlines()
    lines = list(original)
    lines[6] = lines[6].rsplit(",", 1)[0] + ", x"
    path.write_text("\n".join(lines))
    with pytest.raises(RigError, match=rf"^{path}: line 7, column 'alpha_z': 'x' is not a number$"):
        import_strayscanner(capture_copy, tmp_path / "out.mcap", show_progress=False)
    lines = list(original)
    lines[3], lines[4] = lines[4], lines[3]
    path.write_text("\n".join(lines))
    with pytest.raises(RigError, match=rf"^{path}: line 5, column 'timestamp': .* is before the previous line's$"):
        import_strayscanner(capture_copy, tmp_path / "out.mcap", show_progress=False)
    assert not (tmp_path / "out.mcap").exists()


def test_bad_png_mid_import_leaves_no_partial_recording(capture_copy: Path, tmp_path: Path) -> None:
    import cv2

    png = capture_copy / "depth" / "000007.png"
    cv2.imwrite(str(png), np.zeros((192, 256, 3), np.uint16))  # 16-bit but three channels
    out = tmp_path / "out.mcap"
    with pytest.raises(RigError, match=rf"^{png}: depth PNG is uint16 with 3 channel\(s\)"):
        import_strayscanner(capture_copy, out, show_progress=False)
    assert not out.exists()

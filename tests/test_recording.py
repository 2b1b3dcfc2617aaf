"""The MCAP recording format: round trips, and a clear one-line error for every bad file."""

import numpy as np
import pytest

from rig import recording
from rig.errors import RigError
from rig.format import topics
from rig.simulate import SimulatedTrial, simulate_to_mcap


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "sim.mcap"
    simulate_to_mcap(SimulatedTrial(duration_s=1.0, rate_hz=10, seed=2), path, start_ns=1_000_000_000,
                     show_progress=False)
    return path


def test_simulated_recording_has_foxglove_topics_and_trial_metadata(short_recording):
    info = recording.read_info(short_recording)
    assert info.topics[topics.DEPTH] == 10
    assert info.topics[topics.TF] == 10 and info.topics[topics.TRUTH] == 10
    assert info.depth_unit_m == pytest.approx(0.00025)
    trial = info.metadata["trial"]
    assert trial["sensor"] == "l515" and trial["speed_m_s"] == 0.2 and len(trial["truth_mean_rate_bpm"]) == 1
    assert "software" in info.metadata


def test_depth_frames_read_back_with_intrinsics_pose_and_truth(short_recording):
    frames = list(recording.iter_depth_frames(short_recording))
    assert [f.index for f in frames] == list(range(10))
    assert frames[1].stamp_ns - frames[0].stamp_ns == 100_000_000
    f = frames[3]
    assert f.depth_m.shape == (240, 320) and f.depth_m.dtype == np.float32
    assert f.intrinsics[0, 0] == pytest.approx(228.5, abs=0.5)
    assert f.truth[0]["pseudonym"] == "S01" and f.instances.shape == (240, 320)
    assert f.world_from_device[2, 3] < 0  # the base backs away first


def test_depth_and_pose_round_trip_exactly(tmp_path):
    path = tmp_path / "rt.mcap"
    rng = np.random.default_rng(0)
    raw = rng.integers(0, 40000, (48, 64), dtype=np.uint16)
    angle = 0.3
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    pose[:3, 3] = [0.1, -0.2, 0.3]
    k = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    with recording.RecordingWriter(path) as w:
        w.write_calibration(k, 64, 48, 5)
        w.write_pose(pose, 5)
        w.write_depth(raw, 0.001, 5, device_time_ns=6)
    (frame,) = recording.iter_depth_frames(path)
    assert np.array_equal(np.round(frame.depth_m / 0.001).astype(np.uint16), raw)
    assert np.allclose(frame.world_from_device, pose, atol=1e-9)
    assert np.allclose(frame.intrinsics, k)


def test_bad_files_give_one_line_errors(tmp_path, short_recording):
    with pytest.raises(RigError, match="no such file"):
        recording.read_info(tmp_path / "missing.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    with pytest.raises(RigError, match="not an MCAP file"):
        recording.read_info(junk)
    empty = tmp_path / "nodepth.mcap"
    with recording.RecordingWriter(empty) as w:
        w.write_json("/other", {"a": 1}, 1)
    with pytest.raises(RigError, match="no depth frames"):
        list(recording.iter_depth_frames(empty))
    truncated = tmp_path / "killed.mcap"
    truncated.write_bytes(short_recording.read_bytes()[: short_recording.stat().st_size // 2])
    with pytest.raises(RigError) as err:
        recording.read_info(truncated)
    assert "\n" not in str(err.value) and "killed.mcap" in str(err.value)

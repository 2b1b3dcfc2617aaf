"""LiDAR-vs-UWB scoring on simulated recordings whose radar frames come from the same scene."""

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from rig import recording
from rig.archive import Archive
from rig.cli import main
from rig.errors import RigError
from rig.format import topics
from rig.format.messages import UwbBasebandFrame
from rig.score import (add_simulated_uwb, associate_targets, bland_altman, lagged_correlation,
                       read_uwb_stream, score_recording)
from rig.simulate import SimulatedTrial, simulate_to_mcap

START_NS = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def lidar_only(tmp_path_factory) -> Path:
    """30 s, base at 20 cm/s over 50 cm, person at 2 m breathing ~15 bpm; depth only."""
    trial = SimulatedTrial(speed_m_s=0.2, distance_m=2.0, duration_s=30.0, rate_hz=10.0, seed=3, rate_bpm=15.0)
    return simulate_to_mcap(trial, tmp_path_factory.mktemp("score") / "lidar.mcap", start_ns=START_NS,
                            show_progress=False)


@pytest.fixture(scope="module")
def with_uwb(lidar_only) -> Path:
    return add_simulated_uwb(lidar_only, lidar_only.with_name("trial.mcap"))


def test_lidar_agrees_with_uwb_on_the_same_scene(with_uwb, tmp_path, capsys):
    """Archived, scored through the CLI: JSON on stdout, beside the file, and in the catalog."""
    root = tmp_path / "rec"
    with Archive(root) as arch:
        session = arch.create_session("P03", "seated")
        trial = arch.add_trial(session.id, with_uwb)
        archived = arch.trial_path(trial)
    assert main(["score", str(archived), "--json", "--truth-masks", "--root", str(root)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["association"] == "single" and len(report["pairs"]) == 1
    pair = report["pairs"][0]
    assert pair["windows"] >= 4
    assert pair["rate_error_bpm"] < 1.0
    assert abs(pair["lidar_rate_bpm"] - pair["uwb_rate_bpm"]) < 1.0
    assert pair["waveform_r"] > 0.5
    assert abs(pair["lag_s"]) <= 0.3
    assert pair["loa_low_bpm"] <= pair["bias_bpm"] <= pair["loa_high_bpm"]
    assert pair["uwb_range_m"] == pytest.approx(1.28, abs=0.1)  # chest to the radar beside the camera
    assert json.loads(archived.with_name("trial.score.json").read_text())["pairs"][0] == pair
    with Archive(root) as arch:
        stored = arch.trial(trial.id).scores
    assert stored["pairs"][0]["rate_error_bpm"] == pair["rate_error_bpm"]
    assert "lidar_window_bpm" not in stored["pairs"][0]  # series stay in the .score.json


def test_uwb_far_from_the_lidar_in_time_is_refused(lidar_only):
    shifted = add_simulated_uwb(lidar_only, lidar_only.with_name("shifted.mcap"), shift_s=100.0)
    with pytest.raises(RigError, match=r"shifted\.mcap: LiDAR and UWB streams do not overlap in time"):
        score_recording(shifted)


def test_too_short_an_overlap_is_refused(lidar_only):
    shifted = add_simulated_uwb(lidar_only, lidar_only.with_name("partial.mcap"), shift_s=15.0)
    with pytest.raises(RigError, match=r"overlap for only 1[45]\.\d s"):
        score_recording(shifted)


def test_a_recording_without_uwb_is_refused(lidar_only, capsys):
    with pytest.raises(RigError, match=r"lidar\.mcap: no UWB frames \(topic /uwb/baseband"):
        score_recording(lidar_only)
    assert main(["score", str(lidar_only)]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def _uwb_fields(k: int, iq: np.ndarray) -> dict:
    return dict(frame_counter=k, range_offset_m=0.4, bin_length_m=0.05, carrier_hz=7.29e9, sampling_hz=2.9e9,
                i=iq.real.tolist(), q=iq.imag.tolist(), device_time_us=1000 * k)


def test_protobuf_frames_read_back(tmp_path):
    rng = np.random.default_rng(0)
    iq = (rng.standard_normal((4, 6)) + 1j * rng.standard_normal((4, 6))).astype(np.complex64)
    with recording.RecordingWriter(tmp_path / "uwb.mcap") as writer:
        for k in range(4):
            writer.write_proto(topics.UWB_BASEBAND, UwbBasebandFrame(**_uwb_fields(k, iq[k])), START_NS + k * 58_000_000)
    stream = read_uwb_stream(tmp_path / "uwb.mcap")
    np.testing.assert_array_equal(stream.baseband, iq)
    assert stream.log_time_ns[1] - stream.log_time_ns[0] == 58_000_000
    assert stream.range_m[1] == pytest.approx(0.45, abs=1e-6) and stream.carrier_hz == pytest.approx(7.29e9)
    assert stream.device_time_us.tolist() == [0, 1000, 2000, 3000]


def test_json_uwb_frames_are_refused_naming_file_and_topic(tmp_path):
    """The UWB simulator wrote JSON before it wrote the recorder's protobuf; such files are refused in one line."""
    path = tmp_path / "old.mcap"
    with recording.RecordingWriter(path) as writer:
        writer.write_json(topics.UWB_BASEBAND, _uwb_fields(0, np.ones(3, np.complex64)), START_NS,
                          schema={"title": "lidar_rig.UwbBasebandFrame", "type": "object"})
    with pytest.raises(RigError, match=r"old\.mcap: /uwb/baseband is json 'lidar_rig.UwbBasebandFrame', not protobuf") as err:
        read_uwb_stream(path)
    assert "\n" not in str(err.value)


def test_simulated_uwb_is_the_recorders_protobuf(with_uwb):
    with open(with_uwb, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        (channel,) = [c for c in summary.channels.values() if c.topic == topics.UWB_BASEBAND]
        assert channel.message_encoding == "protobuf"
        assert summary.schemas[channel.schema_id].name == UwbBasebandFrame.DESCRIPTOR.full_name


def test_a_bad_uwb_frame_is_named(tmp_path):
    path = tmp_path / "bad.mcap"
    with recording.RecordingWriter(path) as writer:
        good = UwbBasebandFrame(range_offset_m=0.4, bin_length_m=0.05, carrier_hz=7.29e9, i=[0.1, 0.2], q=[0.0, 0.1])
        writer.write_proto(topics.UWB_BASEBAND, good, START_NS)
        writer.write_proto(topics.UWB_BASEBAND, UwbBasebandFrame(range_offset_m=0.4, bin_length_m=0.05,
                                                                 carrier_hz=7.29e9, i=[0.1, 0.2], q=[0.0]), START_NS + 1)
    with pytest.raises(RigError, match=r"bad\.mcap: /uwb/baseband frame 1: field 'i' has 2 values and 'q' 1"):
        read_uwb_stream(path)


def test_lagged_correlation_finds_a_known_delay():
    fs = 10.0
    t = np.arange(0, 60, 1 / fs)
    rng = np.random.default_rng(1)
    uwb = np.sin(2 * np.pi * 0.25 * t + 0.3 * np.sin(2 * np.pi * 0.03 * t)) + 0.05 * rng.standard_normal(t.size)
    lidar = np.interp(t - 0.73, t, uwb)  # LiDAR runs 0.73 s late
    r, lag, r0 = lagged_correlation(lidar, uwb, fs, max_lag_s=2.0)
    assert lag == pytest.approx(0.73, abs=0.05) and r > 0.95 and r0 < r


def test_bland_altman_limits():
    bias, low, high = bland_altman(np.array([15.0, 16.0, 14.0, 15.5]), np.array([15.0, 15.0, 15.0, 15.0]))
    diff = np.array([0.0, 1.0, -1.0, 0.5])
    assert bias == pytest.approx(diff.mean())
    assert high - bias == pytest.approx(1.96 * diff.std(ddof=1)) and bias - low == pytest.approx(high - bias)


def test_several_people_are_paired_by_predicted_radar_range_or_else_by_order():
    radar = np.array([-1.0, 0.0, 1.0])
    left, right = np.array([-0.5, 0.0, 2.5]), np.array([0.5, 0.0, 2.5])  # left is nearer the radar
    pairs, rule = associate_targets([left, right], [1.6, 2.25], radar)
    assert rule == "radar-range" and pairs == [(0, 0), (1, 1)]
    pairs, _ = associate_targets([right, left], [1.6, 2.25], radar)
    assert pairs == [(0, 1), (1, 0)]
    assert associate_targets([left, right], [1.6, 2.25], None) == ([(0, 0), (1, 1)], "order")
    assert associate_targets([left, None, right], [1.6], radar)[0] == [(0, 0)]

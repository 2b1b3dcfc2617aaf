"""Pipeline outputs share the recording's time base, so one Foxglove layout shows both."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.reader import make_reader

from rig import cli, recording
from rig.format import META_DEPTH_UNIT, topics
from rig.format.messages import RawImage
from rig.simulate import SimulatedTrial, simulate_to_mcap


def _log_times(path: Path) -> dict[str, list[int]]:
    times: dict[str, list[int]] = {}
    with path.open("rb") as stream:
        for _schema, channel, message in make_reader(stream).iter_messages(log_time_order=True):
            times.setdefault(channel.topic, []).append(message.log_time)
    return times


@pytest.fixture(scope="module")
def trial(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("outputs") / "trial.mcap"
    simulate_to_mcap(SimulatedTrial(duration_s=12.0, rate_hz=10, seed=4, rate_bpm=18.0), path, show_progress=False)
    return path


def test_analyze_outputs_are_stamped_on_the_depth_frames_log_times(trial: Path, tmp_path: Path) -> None:
    out = tmp_path / "trial.pipeline.mcap"
    assert cli.main(["analyze", str(trial), "--json", "--truth-masks", "--outputs", str(out)]) == 0
    depth = _log_times(trial)[topics.DEPTH]
    written = _log_times(out)
    translation = written[topics.pipeline_output(0, "translation")]
    # Per-frame outputs land on exactly the frames' own log_time, not on seconds since 1970.
    assert set(translation) <= set(depth) and len(translation) >= 0.9 * len(depth)
    respiration = np.asarray(written[topics.pipeline_output(0, "respiration")])
    assert depth[0] <= respiration.min() and respiration.max() <= depth[-1] + 100_000_000
    meta = recording.read_info(out).metadata["analysis"]
    assert meta["start_ns"] == depth[0] and meta["source"] == trial.name


def test_analyze_outputs_refuse_an_existing_file_before_analysing(trial: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "kept.mcap"
    out.write_bytes(b"keep")
    assert cli.main(["analyze", str(trial), "--outputs", str(out)]) == 2
    assert "exists; give another output path, or --force" in capsys.readouterr().err
    assert out.read_bytes() == b"keep"


def test_depth_frames_take_the_resynced_log_time_not_the_header_stamp(tmp_path: Path) -> None:
    """``rig resync`` moves only ``log_time``: the pipeline must follow it, or LiDAR and UWB drift apart."""
    retimed = tmp_path / "retimed.mcap"
    header, moved = 1_000_000_000, 1_250_000_000
    with recording.RecordingWriter(retimed) as writer:
        writer.write_calibration(np.diag([500.0, 500.0, 1.0]), 8, 6, moved)
        # A depth message as resync leaves it: the header keeps the recorded stamp, log_time moved.
        image = RawImage(timestamp=Timestamp(seconds=1), frame_id="lidar", width=8, height=6, encoding="16UC1",
                         step=16, data=np.full((6, 8), 2000, "<u2").tobytes())
        writer.write_proto(topics.DEPTH, image, moved, header, metadata={META_DEPTH_UNIT: "0.001"})
    (frame,) = list(recording.iter_depth_frames(retimed))
    assert frame.stamp_ns == moved


def test_analyze_json_is_strict(trial: Path, capsys) -> None:
    assert cli.main(["analyze", str(trial), "--json", "--truth-masks"]) == 0
    out = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"invalid JSON constant {c}"))
    assert out["start_ns"] == _log_times(trial)[topics.DEPTH][0]

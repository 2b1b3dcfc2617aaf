"""Timestamps checked against truth: the simulated device set's truth channel and the end-to-end error.

One simulated session (all three simulators, the L515's render worker, the recorder: the
``rig record --sim`` path) is recorded until enough of every stream is on its way to disk,
counted by the readers, not by a wall-clock window; then every recorded device message is
matched to its true capture time on ``/sim/capture`` and the L515's clock fit is checked
for the spurious resets and the ±1000 ppm drift it used to show.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from drivers.l515.driver import Intrinsics, L515DepthFrame
from protocols.api import Person, TrialConditions
from rig.clock import resync
from rig.clock.e2e import GOAL_P99_MS, EndToEndResult, StreamError, log_time_errors, read_capture_truth
from rig.format import topics
from rig.record.recover import read_sync_records
from rig.record.resync import resync_file
from rig.record.session import RecordingSession, SessionConfig
from rig.sim_device_set import L515_CLOCK, SimulatedDeviceSet
from rig.strict_json import dumps

WANT = {"l515": 240, "x4m05": 136, "robot_base": 160}
"""Messages per reader before stopping (~8 s of each stream: the online clocks' first seconds are in the p99)."""
WAIT_LIMIT_S = 60.0
"""Only a bound for a broken rig: the wait ends as soon as the counts are reached."""


def _counts(session: RecordingSession) -> dict[str, int]:
    assert session.l515 is not None and session.x4m05 is not None and session.robot is not None
    return {"l515": session.l515.clock.stats.messages, "x4m05": session.x4m05.clock.stats.messages,
            "robot_base": session.robot.telemetry}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    folder = tmp_path_factory.mktemp("sync-truth")
    path = folder / "trial.mcap"
    conditions = TrialConditions(name="free-running", people=(Person("S01", 2.0),), distance_m=2.0)
    session = RecordingSession(SimulatedDeviceSet(), SessionConfig(output=path, conditions=conditions, planned_s=30.0))
    tick = threading.Event()  # never set: its wait is only the poll interval between two looks at the counters
    try:
        session.start()
        waited = 0.0
        while any(_counts(session)[k] < n for k, n in WANT.items()) and session.failure() is None:
            assert waited < WAIT_LIMIT_S, f"streams stalled at {_counts(session)}"
            tick.wait(0.05)
            waited += 0.05
        failure = session.failure()
        online_segments = len(session.l515.clock.sync.segments)  # type: ignore[union-attr]
        session.request_stop("enough frames")
    finally:
        summary = session.close()
    assert failure is None, failure
    resynced = folder / "trial.resynced.mcap"
    resync_file(path, resynced)
    return {"path": path, "resynced": resynced, "summary": summary, "online_segments": online_segments}


def test_every_recorded_device_message_has_its_true_capture_time(recorded) -> None:
    path: Path = recorded["path"]  # type: ignore[assignment]
    truth = read_capture_truth(path)
    errors = log_time_errors(path, truth)
    for topic in topics.CAPTURE_TRUTH_TOPICS:
        assert errors[topic].unmatched == 0, topic
        assert errors[topic].errors_s.size >= 80, topic
    # keyed per device too: frame number, radar frame counter, telemetry device time
    keys: dict[str, set[int]] = {t: set() for t in topics.CAPTURE_TRUTH_TOPICS}
    with open(path, "rb") as f:
        for _s, _c, m in make_reader(f).iter_messages(topics=[topics.SIM_CAPTURE]):
            p = json.loads(m.data)
            assert m.publish_time == p["device_time_ns"] and m.log_time == p["true_time_ns"]
            keys[p["topic"]].add(p.get("frame_number", p.get("frame_counter", p.get("device_time_us"))))
    assert all(len(k) == len(set(k)) and k for k in keys.values())


def test_breathing_truth_per_depth_frame_for_the_report(recorded) -> None:
    path: Path = recorded["path"]  # type: ignore[assignment]
    depth_publish: set[int] = set()
    truth: list[tuple[int, dict]] = []
    with open(path, "rb") as f:
        for _s, c, m in make_reader(f).iter_messages(topics=[topics.DEPTH, topics.TRUTH]):
            if c.topic == topics.DEPTH:
                depth_publish.add(m.publish_time)
            else:
                truth.append((m.publish_time, json.loads(m.data)))
    assert depth_publish <= {p for p, _ in truth}
    chest = [t["people"][0]["chest_mm"] for _, t in truth]
    rates = {round(t["people"][0]["rate_bpm"], 3) for _, t in truth}
    assert truth[0][1]["people"][0]["pseudonym"] == "S01"
    assert np.ptp(chest) > 1.0  # the person breathes (6 mm peak to peak in the scene)
    assert all(0 < r < 60 for r in rates)
    numbers = [t["frame_number"] for _, t in truth]
    assert numbers == sorted(numbers)


def test_every_streams_log_time_is_within_1_ms_of_truth_after_resync(recorded) -> None:
    """After the whole trial is refitted the stamps are the data's alone: the 1 ms goal holds on any machine."""
    path: Path = recorded["resynced"]  # type: ignore[assignment]
    for topic, err in log_time_errors(path, read_capture_truth(path)).items():
        p99 = err.stats_ms()["p99_ms"]
        assert p99 is not None and p99 <= GOAL_P99_MS, (topic, err.stats_ms())


def test_online_log_times_are_right_to_a_millisecond_at_the_median(recorded) -> None:
    """Online, the first seconds' fit depends on how the host scheduled the first deliveries; the median is the
    clock model's, the tail the machine's. The online p99 goal is measured by ``rig bench sync --end-to-end``."""
    path: Path = recorded["path"]  # type: ignore[assignment]
    for topic, err in log_time_errors(path, read_capture_truth(path)).items():
        p50 = err.stats_ms()["p50_ms"]
        assert p50 is not None and p50 <= GOAL_P99_MS, (topic, err.stats_ms())


def test_the_l515_clock_fit_has_no_spurious_resets_on_a_clean_run(recorded) -> None:
    assert recorded["online_segments"] == 1
    sync = resync(read_sync_records(recorded["path"])["l515"])  # type: ignore[arg-type]
    assert [s.reason for s in sync.segments] == ["start"]
    assert sync.rejected == 0
    # the simulated camera drifts +30 ppm; the bug clamped the fit at ±1000 ppm
    assert abs(sync.segments[0].drift_ppm - L515_CLOCK["drift_ppm"]) < 200.0


def test_the_score_says_why_the_lidar_lags_the_uwb(recorded) -> None:
    from rig.recording import RecordingInfo, read_info
    from rig.score.chain import lag_note

    note = lag_note(read_info(recorded["path"]))  # type: ignore[arg-type]
    assert "abdomen moves 0.25 s after the chest" in note  # the scene's BreathingConfig.abdomen_lag_s
    lab = lag_note(RecordingInfo(path=recorded["path"]))  # type: ignore[arg-type]
    assert "chest" in lab and "simulated" not in lab


def _frame(device_s: float, metadata: dict[str, int]) -> L515DepthFrame:
    return L515DepthFrame(depth=np.zeros((2, 2), np.uint16), depth_unit_m=0.00025,
                          intrinsics=Intrinsics(2, 2, 1.0, 1.0, 0.5, 0.5, "none", (0.0,) * 5),
                          device_timestamp_s=device_s, host_receive_ns=0, frame_number=0,
                          timestamp_domain="hardware_clock", metadata=metadata)


def test_the_driver_tells_capture_from_readout_whichever_stamp_get_timestamp_is() -> None:
    capture_us, readout_us = 5_000_000, 5_030_000
    md = {"sensor_timestamp": capture_us, "frame_timestamp": readout_us}
    as_capture = _frame(5.0, md)  # the simulator: get_timestamp() = sensor_timestamp
    as_readout = _frame(5.03, md)  # a camera whose get_timestamp() is frame_timestamp
    for f in (as_capture, as_readout):
        assert f.capture_timestamp_s == pytest.approx(5.0, abs=1e-9)
        assert f.readout_timestamp_s == pytest.approx(5.03, abs=1e-9)
    wrapped = _frame(4294.967 + 0.010, {"sensor_timestamp": 2**32 - 20_000, "frame_timestamp": 10_000})
    assert wrapped.readout_timestamp_s - wrapped.capture_timestamp_s == pytest.approx(0.030, abs=1e-6)
    for md in ({}, {"sensor_timestamp": 1}, {"sensor_timestamp": 9_000_000, "frame_timestamp": 1_000_000}):
        plain = _frame(7.0, md)  # no usable pair (or an implausible 2^32-8 s lag): the one stamp it has
        assert plain.capture_timestamp_s == plain.readout_timestamp_s == 7.0


def test_end_to_end_json_is_strict_when_a_stream_is_empty() -> None:
    empty = StreamError(topics.DEPTH, np.array([]), unmatched=3)
    result = EndToEndResult(seconds=1.0, online={topics.DEPTH: empty}, resynced={topics.DEPTH: empty},
                            clocks={"l515": {"drift_ppm": float("nan")}})
    parsed = json.loads(dumps(result.to_json()), parse_constant=lambda c: pytest.fail(f"non-strict {c}"))
    assert parsed["streams"][topics.DEPTH]["online"]["p99_ms"] is None
    assert parsed["clocks"]["l515"]["drift_ppm"] is None

"""The trial recorder end to end: three simulators behind their real transports → one MCAP.

One 4 s session (L515 software device through librealsense, X4M05 emulator on a
pty through pyserial, robot base over bleak/bumble) is recorded once and every
stream is read back; a second session runs in a subprocess and is killed with
SIGKILL to show that ``rig recover`` keeps all but the last second.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from rig import cli
from rig.errors import RigError
from rig.format.topics import EVENTS as TOPIC_EVENTS
from rig.format.topics import STATS as TOPIC_STATS
from rig.record.recorder import Recorder, RecorderConfig
from rig.record.recover import read_sync_records, recover, scan
from rig.record.free_running import FreeRunning, record_free_running
from rig.sim_device_set import SimulatedDeviceSet, SimulatedWorld
from rig.recording import decoders, iter_depth_frames, read_info

REPO = Path(__file__).resolve().parents[1]
DURATION_S = 4.0


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("record") / "trial.mcap"
    wall_start = time.time_ns()
    summary, interrupted = record_free_running(SimulatedDeviceSet(), FreeRunning(output=path, duration_s=DURATION_S))
    assert interrupted is None
    return path, summary, wall_start, time.time_ns()


def _messages(path: Path, topic: str) -> list:
    with open(path, "rb") as f:
        return list(make_reader(f, decoder_factories=decoders()).iter_decoded_messages(topics=[topic]))


def test_every_stream_is_recorded_and_nothing_dropped(session) -> None:
    path, summary, _, _ = session
    assert summary.error is None
    assert summary.dropped == {}
    info = read_info(path)
    for topic in ("/lidar/depth", "/lidar/calibration", "/tf", "/uwb/baseband", "/robot/telemetry", "/robot/command",
                  "/clock/l515", "/clock/x4m05", "/clock/robot_base", TOPIC_STATS, TOPIC_EVENTS):
        assert info.topics.get(topic, 0) > 0, topic
    # the radar runs at 17 Hz and the base reports at 20 Hz regardless of the renderer's speed
    assert info.topics["/uwb/baseband"] >= 17 * (DURATION_S - 1)
    assert info.topics["/robot/telemetry"] >= 20 * (DURATION_S - 1)
    assert info.topics["/lidar/depth"] >= 2 * DURATION_S  # the scene renderer limits this on 2 cores
    assert {"trial", "devices", "software", "recorder", "scene"} <= set(info.metadata)
    assert info.metadata["devices"]["l515"]["serial"] == "f0000001"
    assert info.metadata["trial"]["participants"] == ["S01"]
    assert info.metadata["recorder"]["stop_reason"] == "duration reached"


def test_depth_reads_back_with_host_log_time_and_device_publish_time(session) -> None:
    path, _, wall_start, wall_end = session
    frames = list(iter_depth_frames(path, with_truth=False))
    assert frames and frames[0].depth_m.shape == (240, 320)
    valid = frames[0].depth_m[frames[0].depth_m > 0]
    assert 0.5 < float(np.median(valid)) < 6.0  # a room seen from 2 m
    stamps = [f.stamp_ns for f in frames]
    assert wall_start < stamps[0] and stamps[-1] < wall_end
    raw = _messages(path, "/lidar/depth")
    # publish_time is the camera's own clock (offset 37.25 s, not the host's epoch time)
    assert all(abs(m.message.publish_time - 37.25e9) < 1e11 for m in raw)
    assert all(m.message.log_time == m.decoded_message.timestamp.seconds * 10**9 + m.decoded_message.timestamp.nanos
               for m in raw)


def test_uwb_frames_decode_with_mcap_protobuf_and_a_fresh_descriptor_pool(session) -> None:
    path, _, _, _ = session
    frames = _messages(path, "/uwb/baseband")
    first = frames[0].decoded_message
    assert first.DESCRIPTOR.full_name == "lidar_rig.UwbBasebandFrame"
    assert len(first.i) == len(first.q) > 50 and first.carrier_hz == pytest.approx(7.29e9)
    counters = [m.decoded_message.frame_counter for m in frames]
    assert counters == sorted(counters) and len(set(counters)) == len(counters)
    # Foxglove decodes from the schema alone: the FileDescriptorSet must be complete without our module
    fds = descriptor_pb2.FileDescriptorSet.FromString(frames[0].schema.data)
    pool = descriptor_pool.DescriptorPool()
    for file in fds.file:
        pool.Add(file)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("lidar_rig.UwbBasebandFrame"))
    again = cls.FromString(frames[0].message.data)
    assert list(again.i) == list(first.i) and again.device_time_us == first.device_time_us > 0


def test_telemetry_pose_events_and_clock_samples_read_back(session) -> None:
    path, _, _, _ = session
    telemetry = _messages(path, "/robot/telemetry")
    assert telemetry[0].decoded_message["state"] in ("IDLE", "MOVING")
    assert [m.decoded_message["device_time_us"] for m in telemetry] == sorted(
        m.decoded_message["device_time_us"] for m in telemetry)
    commands = [m.decoded_message for m in _messages(path, "/robot/command")]
    assert commands[-1]["command"] == "stop" and commands[-1]["ok"]
    events = [m.decoded_message.message for m in _messages(path, TOPIC_EVENTS)]
    assert events[0].startswith("trial start") and events[-1].startswith("trial stop")
    stats = [m.decoded_message for m in _messages(path, TOPIC_STATS)]
    assert len(stats) >= DURATION_S - 1 and "dropped" in stats[-1] and "l515" in stats[-1]["devices"]
    records = read_sync_records(path)
    assert set(records) == {"l515", "x4m05", "robot_base"}
    assert records["x4m05"].config.source == "probes" and len(records["x4m05"].samples) >= 16


def test_inspect_lists_the_topics(session, capsys: pytest.CaptureFixture[str]) -> None:
    path, _, _, _ = session
    assert cli.main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    for topic in ("/lidar/depth", "/uwb/baseband", "/robot/telemetry", "/tf", "/clock/x4m05", "/rig/stats"):
        assert topic in out
    assert "free-running" in out


def _holds_more_than(path: Path, counts: dict[str, int]) -> bool:
    """Whether the complete records of a file still being written hold more than ``counts`` messages per topic."""
    if not path.is_file():
        return False
    topics = scan(path).topics
    return all(topic in topics and topics[topic].count > n for topic, n in counts.items())


def test_sigkill_mid_trial_then_recover_keeps_all_but_the_last_second(tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "record", "--sim", "--duration", "60", "-o", str(path)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    streaming, stderr_lines = threading.Event(), []

    def read_stderr() -> None:  # drains the pipe to the end, so the recorder never blocks on it
        for line in proc.stderr:  # type: ignore[union-attr]
            stderr_lines.append(line)
            if "all devices streaming" in line:
                streaming.set()

    threading.Thread(target=read_stderr, daemon=True).start()
    try:
        assert streaming.wait(120), "".join(stderr_lines)
        # Kill once the file holds what the assertions below need (more than a second of radar and
        # telemetry, some depth), however slowly a loaded machine got there.
        wanted = {"/uwb/baseband": 17, "/robot/telemetry": 20, "/lidar/depth": 0}
        deadline = time.monotonic() + 120
        while not _holds_more_than(path, wanted):
            assert proc.poll() is None and time.monotonic() < deadline, "".join(stderr_lines)
            time.sleep(0.2)
        killed_ns = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    with pytest.raises(RigError, match="rig recover"):
        read_info(path)
    out = tmp_path / "recovered.mcap"
    assert cli.main(["recover", str(path), "-o", str(out)]) == 0
    assert "kept" in capsys.readouterr().out
    info = read_info(out)  # a summary again: seekable, indexed
    assert info.topics["/uwb/baseband"] > 17 and info.topics["/robot/telemetry"] > 20
    for topic in ("/uwb/baseband", "/robot/telemetry", "/lidar/depth"):
        last = max(m.message.log_time for m in _messages(out, topic))
        assert killed_ns - last <= 1.0e9, f"{topic}: lost {(killed_ns - last) / 1e9:.2f} s"


def test_unwritable_folder_is_a_one_line_error_before_any_device_starts(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str],
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    built: list[str] = []

    def no_simulator(*_args, **_kwargs):
        built.append("simulated world")
        raise AssertionError("a simulator was built before the destination was checked")

    monkeypatch.setattr(SimulatedWorld, "running", no_simulator)
    for target in (blocker / "sub" / "x.mcap", Path("/proc/lidar-rig-test/x.mcap")):
        assert cli.main(["record", "--sim", "--duration", "1", "-o", str(target)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("rig: error: ") and "\n" not in err and "Traceback" not in err
        assert "folder" in err
        assert built == []  # refused before any simulator was built


def test_not_enough_free_space_is_refused_before_the_trial(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path / "x.mcap", RecorderConfig(expected_bytes_per_s=1e15), expected_duration_s=600)
    with pytest.raises(RigError, match="MB free"):
        recorder.start()


def test_a_full_queue_drops_and_counts_without_blocking_the_reader(tmp_path: Path) -> None:
    path = tmp_path / "q.mcap"
    recorder = Recorder(path, RecorderConfig(queue_size=4)).start()
    stream = recorder.stream("device")
    writer_stuck, disk_free, writer_free = threading.Event(), threading.Event(), threading.Event()

    def slow_disk(w) -> None:
        writer_stuck.set()
        disk_free.wait(30.0)
        writer_free.set()
        w.write_json("/test/slow", {"k": -1}, recorder.now_ns())

    assert stream.put("/test/slow", recorder.now_ns(), slow_disk)
    assert writer_stuck.wait(30.0)  # the writer took the item off the queue and is stuck in slow_disk
    accepted = [stream.put("/test/data", recorder.now_ns(),
                           lambda w, k=k: w.write_json("/test/data", {"k": k}, recorder.now_ns())) for k in range(10)]
    assert not writer_free.is_set()  # every put returned while the writer was stuck: none waited for it
    assert accepted == [True] * 4 + [False] * 6
    disk_free.set()
    summary = recorder.close()
    assert summary.dropped == {"/test/data": 6}
    assert summary.messages["/test/data"] == 4
    info = read_info(path)
    assert json.loads(json.dumps(info.metadata["recorder"]["dropped"])) == {"/test/data": 6}


def test_attach_file_and_missing_attachment(tmp_path: Path) -> None:
    script = tmp_path / "protocol.yaml"
    script.write_text("phases: [rest, move]\n")
    path = tmp_path / "a.mcap"
    with Recorder(path) as recorder:
        recorder.attach_file(script)
        with pytest.raises(RigError, match="nope.json: cannot attach"):
            recorder.attach_file(tmp_path / "nope.json")
    with open(path, "rb") as f:
        attachments = list(make_reader(f).iter_attachments())
    assert [(a.name, a.media_type, a.data) for a in attachments] == [("protocol.yaml", "application/yaml",
                                                                       script.read_bytes())]


def test_recover_of_a_closed_file_keeps_everything_and_of_garbage_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "ok.mcap"
    with Recorder(path) as recorder:
        for k in range(5):
            recorder.stream("d").put("/n", recorder.now_ns(), lambda w, k=k: w.write_json("/n", {"k": k}, recorder.now_ns()))
    result = recover(path, tmp_path / "copy.mcap")
    assert result.complete and result.topics["/n"].count == 5
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap at all")
    with pytest.raises(RigError, match="bad magic at byte 0"):
        recover(bad, tmp_path / "out.mcap")
    os.unlink(path)


def test_resync_refits_the_clocks_and_only_moves_device_stamped_log_times(session, tmp_path: Path) -> None:
    from rig.record.resync import resync_file

    path = session[0]
    result = resync_file(path, tmp_path / "resynced.mcap")
    before = {t: [m.message.log_time for m in _messages(path, t)] for t in ("/uwb/baseband", "/robot/telemetry", "/rig/events")}
    after = {t: [m.message.log_time for m in _messages(result.output, t)] for t in before}
    assert result.moved.get("/uwb/baseband", 0) > 0 and result.moved.get("/robot/telemetry", 0) > 0
    # a refit over the whole trial stays close to the online mapping (tens of ms would mean a broken fit)
    for device in ("x4m05", "robot_base"):
        assert result.shift_ms[device]["median"] < 5.0
    assert len(after["/uwb/baseband"]) == len(before["/uwb/baseband"])
    assert after["/rig/events"] == before["/rig/events"]  # host-stamped messages keep their time
    with pytest.raises(RigError, match="output must differ"):
        resync_file(path, path)

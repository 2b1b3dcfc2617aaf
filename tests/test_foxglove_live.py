"""The live view and ``rig replay``: a Foxglove WebSocket client against a running simulated ``rig record``,
against ``rig replay``, and the recorder's tap with an absent, stalled or slow viewer.

The client speaks Foxglove's WebSocket protocol itself (``websockets``, subprotocol ``foxglove.sdk.v1``,
the one the SDK announces): serverInfo, advertise, subscribe, binary messageData (opcode 0x01, u32
subscription id, u64 log_time, payload), and decodes every payload with the schema it was advertised
with (protobuf through a DescriptorPool built from the FileDescriptorSet; JSON checked with jsonschema).
Every wait is bounded by message counts and timeouts, never by a wall-clock window.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import queue
import re
import signal
import struct
import subprocess
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from rig import cli
from rig.errors import RigError
from rig.format import schemas, topics
from rig.live.server import ENV_PORT, LiveAddress, LiveServer, live_address
from rig.profile import builtin_profile, parse_profile
from rig.record.recorder import Recorder, RecorderConfig
from rig.recording import RecordingWriter

REPO = Path(__file__).resolve().parents[1]
SUBPROTOCOL = "foxglove.sdk.v1"
HEADER = struct.Struct("<BIQ")
OP_MESSAGE_DATA = 0x01
URL = re.compile(r"(ws://[\d.]+:\d+)")

# What a simulated trial streams, and how many of each the client waits for (≥ 3 s of every stream).
WANTED = {topics.DEPTH: 60, topics.CALIBRATION: 3, topics.TF: 40, topics.UWB_BASEBAND: 34,
          topics.ROBOT_TELEMETRY: 40, topics.STATS: 3, topics.EVENTS: 1, topics.clock("l515"): 60,
          topics.clock("x4m05"): 4, topics.clock("robot_base"): 20}
NOMINAL_HZ = {topics.UWB_BASEBAND: 17.05, topics.ROBOT_TELEMETRY: 20.0, topics.TF: 20.0}
"""Streams whose simulator holds its rate on a loaded machine (the simulated L515's rendering does not: depth is
checked against what was recorded, like every stream)."""


# -- the client ------------------------------------------------------------------------------------
@dataclass
class Advertised:
    id: int
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema: bytes
    decode: Callable[[bytes], Any] | None = None


@dataclass
class Got:
    log_time: int
    received: float
    """The client's monotonic clock at arrival, s."""
    payload: bytes
    message: Any


@dataclass
class Received:
    server_info: dict[str, Any]
    channels: dict[str, Advertised] = field(default_factory=dict)
    messages: dict[str, list[Got]] = field(default_factory=dict)

    def count(self, topic: str) -> int:
        return len(self.messages.get(topic, []))


def decoder(ch: Advertised) -> Callable[[bytes], Any]:
    """The payload decoder the advertised schema defines (a bad schema fails here, a bad payload on decode)."""
    if ch.encoding == "protobuf":
        assert ch.schema_encoding == "protobuf", ch
        pool = descriptor_pool.DescriptorPool()
        for f in descriptor_pb2.FileDescriptorSet.FromString(ch.schema).file:
            pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(ch.schema_name))

        def decode_proto(payload: bytes) -> Any:
            msg = cls.FromString(payload)
            assert msg.ByteSize() == len(payload), ch.topic  # every byte is a known field
            return msg

        return decode_proto
    assert ch.encoding == "json", ch
    schema = json.loads(ch.schema) if ch.schema else None
    if schema is not None:
        jsonschema.Draft202012Validator.check_schema(schema)

    def decode_json(payload: bytes) -> Any:
        obj = json.loads(payload)
        if schema is not None:
            jsonschema.validate(obj, schema)
        return obj

    return decode_json


async def collect(url: str, wanted: dict[str, int], timeout_s: float) -> Received:
    """Subscribe to every channel advertised; return once each wanted topic has its count (or at the timeout)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10, max_size=None,
                                  close_timeout=1) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        info = json.loads(await asyncio.wait_for(ws.recv(), 10))
        assert info["op"] == "serverInfo", info
        rec = Received(info)
        by_sub: dict[int, Advertised] = {}
        while any(rec.count(t) < n for t, n in wanted.items()):
            left = deadline - loop.time()
            if left <= 0:
                break
            try:
                frame = await asyncio.wait_for(ws.recv(), left)
            except (asyncio.TimeoutError, websockets.ConnectionClosed):
                break  # the assertions say what was missing
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    subs = []
                    for c in msg["channels"]:
                        enc = c.get("schemaEncoding", "")
                        raw = c.get("schema", "")
                        ch = Advertised(c["id"], c["topic"], c["encoding"], c.get("schemaName", ""), enc,
                                        base64.b64decode(raw) if enc == "protobuf" else raw.encode())
                        ch.decode = decoder(ch)
                        rec.channels[ch.topic] = ch
                        sub_id = len(by_sub) + 1
                        by_sub[sub_id] = ch
                        subs.append({"id": sub_id, "channelId": ch.id})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if frame[0] != OP_MESSAGE_DATA:
                continue  # time messages
            _, sub_id, log_time = HEADER.unpack_from(frame)
            ch = by_sub[sub_id]
            payload = bytes(frame[HEADER.size:])
            assert ch.decode is not None
            rec.messages.setdefault(ch.topic, []).append(Got(log_time, loop.time(), payload, ch.decode(payload)))
        return rec


# -- helpers ---------------------------------------------------------------------------------------
class Rig:
    """``python -m rig.cli ARGS`` in a subprocess on a free port; its output (stdout and stderr) read on a thread."""

    def __init__(self, args: list[str]) -> None:
        env = {**os.environ, ENV_PORT: "0", "PYTHONPATH": str(REPO)}
        self.proc = subprocess.Popen([sys.executable, "-m", "rig.cli", *args], cwd=REPO, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.output.append(line)
            self.lines.put(line)

    def url(self, timeout_s: float = 90.0) -> str:
        """The ws:// URL the command prints (bounded wait)."""
        while True:
            try:
                line = self.lines.get(timeout=timeout_s)
            except queue.Empty:
                raise AssertionError(f"no ws:// URL printed: {''.join(self.output)}") from None
            if (m := URL.search(line)) is not None:
                return m.group(1)

    def interrupt(self, timeout_s: float = 60.0) -> int:
        """Ctrl-C, and its exit code."""
        self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout=timeout_s)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def recorded(path: Path) -> tuple[dict[str, list[tuple[int, bytes]]], dict[str, tuple[str, str, bytes]]]:
    """Per topic (log_time, payload) in log_time order, and per topic (encoding, schema name, schema bytes)."""
    out: dict[str, list[tuple[int, bytes]]] = {}
    schemas: dict[str, tuple[str, str, bytes]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, message.data))
            schemas[channel.topic] = (channel.message_encoding, schema.name, bytes(schema.data))
    return out, schemas


def rate_hz(times_s: list[float]) -> float:
    return (len(times_s) - 1) / (times_s[-1] - times_s[0])


def check_schemas_as_recorded(rec: Received, schemas: dict[str, tuple[str, str, bytes]]) -> None:
    for topic, ch in rec.channels.items():
        if topic in schemas:
            assert (ch.encoding, ch.schema_name, ch.schema) == schemas[topic], topic


def check_payloads(rec: Received, events: bool = True) -> None:
    """What the layout shows decodes as the rig writes it."""
    img = rec.messages[topics.DEPTH][-1].message
    assert (img.encoding, img.width, img.height, img.step) == ("16UC1", 320, 240, 640)
    assert len(img.data) == 320 * 240 * 2
    cal = rec.messages[topics.CALIBRATION][-1].message
    assert len(cal.K) == 9 and len(cal.P) == 12 and (cal.width, cal.height) == (320, 240)
    tf = rec.messages[topics.TF][-1].message
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "lidar")
    uwb = rec.messages[topics.UWB_BASEBAND][-1].message
    assert uwb.ByteSize() > 100
    telemetry = rec.messages[topics.ROBOT_TELEMETRY][-1].message
    assert {"position_m", "velocity_m_s", "battery_pct"} <= set(telemetry)
    if events:
        assert rec.messages[topics.EVENTS][0].message.message


# -- rig record ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def live_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Received, Path, int]:
    """A simulated ``rig record`` watched until every stream arrived ≥ 3 s, then Ctrl-C."""
    folder = tmp_path_factory.mktemp("live")
    path = folder / "trial.mcap"
    rig = Rig(["record", "--sim", "--duration", "20", "-o", str(path), "--root", str(folder)])
    try:
        rec = asyncio.run(collect(rig.url(), WANTED, timeout_s=60))
        code = rig.interrupt()
    finally:
        rig.kill()
    return rec, path, code


@pytest.mark.timeout(180)
def test_record_serves_every_stream_live_as_recorded(live_recording: tuple[Received, Path, int]) -> None:
    rec, path, code = live_recording
    assert code == 130  # Ctrl-C: the recording is kept
    assert rec.server_info["name"] == "lidar-rig"
    missing = {t: (rec.count(t), n) for t, n in WANTED.items() if rec.count(t) < n}
    assert not missing, f"received (got, wanted): {missing}; advertised {sorted(rec.channels)}"
    in_file, schemas = recorded(path)
    check_schemas_as_recorded(rec, schemas)
    check_payloads(rec)
    for topic in WANTED:
        got = rec.messages[topic]
        file_msgs = dict(in_file[topic])
        for g in got:  # every message served is a recorded one, byte for byte, with its log_time
            assert file_msgs.get(g.log_time) == g.payload, (topic, g.log_time)
        if len(got) < 3:
            continue
        lo, hi = got[0].log_time, got[-1].log_time
        window = [t for t, _ in in_file[topic] if lo <= t <= hi]
        assert len({g.log_time for g in got}) >= 0.95 * len(window), (topic, len(got), len(window))
        live = got[1:]  # the first may be the latest message, sent on subscribing, from before
        log_span = (live[-1].log_time - live[0].log_time) / 1e9
        assert live[-1].received - live[0].received >= 0.7 * log_span, topic  # live: spread out, not a burst
        if topic in NOMINAL_HZ:
            hz = rate_hz([g.log_time / 1e9 for g in got])
            assert 0.8 * NOMINAL_HZ[topic] <= hz <= 1.1 * NOMINAL_HZ[topic], (topic, hz)
    stats = rec.messages[topics.STATS][-1].message
    assert stats["devices"]["live_view"]["url"].startswith("ws://127.0.0.1:")


# -- rig replay ------------------------------------------------------------------------------------
def write_outputs_beside(recording: Path, out: Path) -> None:
    """A small pipeline-outputs file on the recording's timeline (what ``rig analyze --outputs`` writes)."""
    in_file, _ = recorded(recording)
    depth = [t for t, _ in in_file[topics.DEPTH]]
    with RecordingWriter(out) as w:
        for k, t in enumerate(depth[::3]):
            w.write_json(topics.pipeline_output(0, "respiration"), {"t_s": (t - depth[0]) / 1e9, "signal_mm": k}, t)


@pytest.mark.timeout(180)
def test_replay_serves_the_recording_and_its_outputs_at_twice_real_time(
        live_recording: tuple[Received, Path, int], tmp_path: Path) -> None:
    _, path, _ = live_recording
    outputs = tmp_path / "trial.pipeline.mcap"
    write_outputs_beside(path, outputs)
    in_file, schemas = recorded(path)
    out_file, out_schemas = recorded(outputs)
    out_topic = topics.pipeline_output(0, "respiration")
    wanted = {t: n for t, n in WANTED.items() if t != topics.EVENTS} | {out_topic: 30}
    rig = Rig(["replay", str(path), str(outputs), "--rate", "2", "--loop"])
    try:
        rec = asyncio.run(collect(rig.url(), wanted, timeout_s=60))
        code = rig.interrupt()
    finally:
        rig.kill()
    assert code == 130  # Ctrl-C
    missing = {t: (rec.count(t), n) for t, n in wanted.items() if rec.count(t) < n}
    assert not missing, f"received (got, wanted): {missing}"
    check_schemas_as_recorded(rec, schemas | out_schemas)
    check_payloads(rec, events=False)
    # Every message is a recorded one with its recorded log_time, shifted by whole passes (--loop).
    # A payload recorded more than once (a live RoI box that did not change) has several log_times: such a
    # message must match one of them, and only payloads recorded once tell which pass a message came in.
    originals: dict[str, dict[bytes, list[int]]] = {}
    for topic, msgs in (in_file | out_file).items():
        for t, data in msgs:
            originals.setdefault(topic, {}).setdefault(data, []).append(t)
    passes: dict[int, list[tuple[float, int, str]]] = {}
    for topic, got in rec.messages.items():
        for g in got:
            times = originals[topic].get(g.payload)
            assert times is not None and any(g.log_time >= t for t in times), topic
            if len(times) == 1:
                passes.setdefault(g.log_time - times[0], []).append((g.received, g.log_time, topic))
    assert len(passes) <= 6, sorted(passes)
    biggest = max(passes.values(), key=len)
    arrival = [lt for _, lt, _ in sorted(biggest)]
    assert arrival == sorted(arrival)  # one timeline across both files, in log_time order
    for topic in wanted:
        run = [(r, lt) for r, lt, t in sorted(biggest) if t == topic]
        if len(run) < 3 or (run[-1][1] - run[0][1]) < 1e9:
            continue
        ratio = (run[-1][1] - run[0][1]) / 1e9 / (run[-1][0] - run[0][0])
        assert 1.6 <= ratio <= 2.5, (topic, ratio)  # ×2: twice as fast as the log_times advance


# -- the tap never blocks the recorder -------------------------------------------------------------
def _record(path: Path, live: LiveServer, n: int, size: int) -> Recorder:
    """``n`` messages of ``size`` bytes through a recorder tapped by ``live``; returns it closed."""
    recorder = Recorder(path, RecorderConfig(fsync=False, queue_size=n + 1), expected_duration_s=1.0)
    recorder.add_tap(live)
    recorder.start()
    stream = recorder.stream("test", n + 1)
    blob = "x" * size
    for i in range(n):
        stamp = recorder.now_ns()
        assert stream.put("/test/blob", stamp, lambda w, s=stamp, k=i: w.write_json("/test/blob", {"k": k, "b": blob}, s))
    recorder.close()
    return recorder


@pytest.mark.timeout(60)
def test_no_viewer_costs_the_recorder_nothing(tmp_path: Path) -> None:
    with LiveServer(LiveAddress("127.0.0.1", 0)) as live:
        recorder = _record(tmp_path / "a.mcap", live, 500, 10_000)
        stats = live.stats()
    assert recorder.stats()["messages"]["/test/blob"] == 500
    assert sum(recorder.stats()["dropped"].values()) == 0
    assert stats["sent"] == 0 and stats["dropped"] == 0  # nobody subscribed: not even queued


@pytest.mark.timeout(60)
def test_a_stalled_viewer_drops_and_counts_while_the_recorder_writes_everything(tmp_path: Path) -> None:
    live = LiveServer(LiveAddress("127.0.0.1", 0), queue_size=8).start()
    gate = threading.Event()
    publish = live._publish
    live._publish = lambda m: (gate.wait(30), publish(m))  # type: ignore[method-assign]
    try:
        recorder = _record(tmp_path / "b.mcap", live, 2000, 1_000)
        stats = live.stats()
    finally:
        gate.set()
        live.stop()
    assert recorder.stats()["messages"]["/test/blob"] == 2000  # all written, none waited for the viewer
    assert sum(recorder.stats()["dropped"].values()) == 0
    assert stats["dropped_by_topic"]["/test/blob"] >= 2000 - 8 - 256  # the queue, and one batch in hand
    assert stats["queued"] <= 8


@pytest.mark.timeout(60)
def test_a_client_that_never_reads_does_not_hold_the_recorder(tmp_path: Path) -> None:
    with LiveServer(LiveAddress("127.0.0.1", 0)) as live:
        first = threading.Event()
        done = threading.Event()

        async def lazy_client() -> None:
            async with websockets.connect(live.url, subprotocols=[SUBPROTOCOL], max_size=None, close_timeout=1) as ws:
                await ws.recv()  # serverInfo
                while True:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 20))
                    if msg["op"] == "advertise":
                        ch = msg["channels"][0]
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ch["id"]}]}))
                        break
                first.set()
                await asyncio.get_running_loop().run_in_executor(None, done.wait, 30)  # never reads again

        client = threading.Thread(target=lambda: asyncio.run(lazy_client()), daemon=True)
        client.start()
        recorder = Recorder(tmp_path / "c.mcap", RecorderConfig(fsync=False, queue_size=4096), expected_duration_s=1.0)
        recorder.add_tap(live)
        recorder.start()
        stream = recorder.stream("test", 4096)
        stamp = recorder.now_ns()
        stream.put("/test/blob", stamp, lambda w: w.write_json("/test/blob", {"k": -1}, stamp))
        assert first.wait(20), "the client never subscribed"
        blob = "y" * 4_000
        for i in range(3000):  # 12 MB at a client that reads nothing: more than the socket and the SDK's backlog hold
            stamp = recorder.now_ns()
            assert stream.put("/test/blob", stamp, lambda w, s=stamp, k=i: w.write_json("/test/blob", {"k": k, "b": blob}, s))
        recorder.close()
        live_stats = live.stats()
        done.set()
        client.join(timeout=10)
    assert recorder.stats()["messages"]["/test/blob"] == 3001
    # Handed to the SDK past its 1024-message per-client backlog (which sheds the oldest), or counted here.
    assert live_stats["sent"] > 1024
    assert live_stats["sent"] + live_stats["dropped"] + live_stats["queued"] >= 3000
    assert sum(recorder.stats()["dropped"].values()) == 0


@pytest.mark.timeout(60)
def test_a_client_connecting_later_gets_each_channels_latest_message(tmp_path: Path) -> None:
    with LiveServer(LiveAddress("127.0.0.1", 0)) as live:
        recorder = Recorder(tmp_path / "d.mcap", RecorderConfig(fsync=False), expected_duration_s=1.0)
        recorder.add_tap(live)
        recorder.start()
        recorder.event("trial start: before anyone watched")
        recorder.event("operator mark: still nobody")
        stream = recorder.stream("test", 16)
        stamp = recorder.now_ns()
        stream.put("/test/blob", stamp, lambda w: w.write_json("/test/blob", {"k": 1}, stamp))
        try:
            rec = asyncio.run(collect(live.url, {topics.EVENTS: 1, "/test/blob": 1}, timeout_s=20))
            recorder.event("trial stop: watched")
            rec_after = asyncio.run(collect(live.url, {topics.EVENTS: 1}, timeout_s=20))
        finally:
            recorder.close()
    assert [g.message.message for g in rec.messages[topics.EVENTS]] == ["operator mark: still nobody"]
    assert [(g.log_time, g.message) for g in rec.messages["/test/blob"]] == [(stamp, {"k": 1})]
    assert [g.message.message for g in rec_after.messages[topics.EVENTS]] == ["trial stop: watched"]


# -- one line for a busy port, the profile's [live] ------------------------------------------------
@pytest.mark.timeout(60)
def test_a_busy_port_is_one_line_naming_it_and_no_live(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    with LiveServer(LiveAddress("127.0.0.1", 0)) as holder:
        monkeypatch.setenv(ENV_PORT, str(holder.port))
        code = cli.main(["record", "--sim", "--duration", "1", "-o", str(tmp_path / "x.mcap"), "--root", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("rig: error: live view: cannot listen on 127.0.0.1:"), err
    assert f":{holder.port}:" in err[0] and "--no-live" in err[0] and "already in use" in err[0]
    assert not (tmp_path / "x.mcap").exists()


def test_replay_of_a_bad_file_or_rate_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    empty = tmp_path / "empty.mcap"
    RecordingWriter(empty).close()
    for argv, says in ((["replay", str(tmp_path / "nope.mcap")], "nope.mcap: no such file"),
                       (["replay", str(junk)], "junk.mcap: not an MCAP file"),
                       (["replay", str(empty)], "empty.mcap: no messages to replay"),
                       (["replay", str(empty), "--rate", "0"], "--rate 0.0: must be a finite number > 0")):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("rig: error: ") and says in err[0], err


def test_live_section_of_the_profile(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ENV_PORT, raising=False)
    sim = builtin_profile("sim")
    assert live_address(sim) == LiveAddress("127.0.0.1", 8765)
    assert live_address(parse_profile("[live]\nport = 0\nhost = \"0.0.0.0\"\n", "t.toml")) == LiveAddress("0.0.0.0", 0)
    for text, where in (("[live]\nport = 70000\n", "t.toml [live] port"), ("[live]\nport = \"x\"\n", "t.toml [live] port"),
                        ("[live]\nhost = \"a b\"\n", "t.toml [live] host"), ("[live]\nprot = 1\n", "t.toml [live] prot")):
        with pytest.raises(RigError, match=re.escape(where)):
            parse_profile(text, "t.toml")
    monkeypatch.setenv(ENV_PORT, "0")
    assert live_address(sim).port == 0
    monkeypatch.setenv(ENV_PORT, "http")
    with pytest.raises(RigError, match=r"\$RIG_LIVE_PORT='http'"):
        live_address(sim)


# -- the layout ------------------------------------------------------------------------------------
def _leaves(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def test_the_layout_shows_the_rig_topics() -> None:
    layout = json.loads((REPO / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    assert sorted(_leaves(layout["layout"])) == sorted(panels)
    kinds = {p.split("!")[0] for p in panels}
    assert {"Image", "3D", "Plot", "RosOut", "RawMessages"} <= kinds  # RosOut: the Log panel
    text = json.dumps(panels)
    for topic in (topics.DEPTH, topics.CALIBRATION, topics.TF, topics.ROBOT_TELEMETRY, topics.EVENTS,
                  topics.pipeline_output(0, "respiration"), topics.uwb_output(0, "respiration"),
                  topics.pipeline_output(0, "rate"), topics.uwb_output(0, "rate"),
                  "/live/target0/respiration", "/live/uwb0/respiration"):
        assert f'"{topic}' in text, topic
    plotted = {p["value"] for cfg in panels.values() for p in cfg.get("paths", [])}
    fields = {topics.pipeline_output(0, "respiration"): "signal_mm", topics.uwb_output(0, "respiration"): "displacement_mm",
              topics.pipeline_output(0, "rate"): "rate_bpm", topics.uwb_output(0, "rate"): "rate_bpm"}
    for topic, name in fields.items():
        assert f"{topic}.{name}" in plotted, topic
    telemetry = {p.split(".", 1)[1] for p in plotted if p.startswith(topics.ROBOT_TELEMETRY + ".")}
    assert telemetry and telemetry <= set(schemas.ROBOT_TELEMETRY["properties"])

"""Live analysis beside the recorder (rig.live): never blocks the readers, writes /live/… topics, tells the console.

Fast tests feed rendered frames straight to the analysers on a simulated timeline (frame stamps, no
clock); the slow one records a short simulated ``rig record`` with live analysis on and reads it back.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rig.format import META_LIVE, topics
from rig.live.analysis import LiveLidar
from rig.live.config import LiveConfig
from rig.live.mailbox import Mailbox
from rig.live.status import LiveStatus, PersonLive, live_status
from rig.live.uwb import LiveUwb
from rig.record.sources import TappedDepth, TappedUwb

FRAME_HZ = 10.0
"""Rendered frames are stamped 100 ms apart: the analysers only see stamps, never the wall clock."""


class ListSink:
    """Collects what the analysers write; its clock is the newest stamp seen (simulated time)."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, int, Any]] = []
        self.clock_ns = 0

    def json(self, topic: str, stamp_ns: int, payload: dict[str, Any], schema: dict[str, Any]) -> None:
        self.messages.append((topic, stamp_ns, payload))

    def proto(self, topic: str, stamp_ns: int, message: Any) -> None:
        self.messages.append((topic, stamp_ns, message))

    def now_ns(self) -> int:
        return self.clock_ns

    def on(self, topic: str) -> list[tuple[int, Any]]:
        return [(s, p) for t, s, p in self.messages if t == topic]


# -- the mailbox ------------------------------------------------------------------------------------
def test_mailbox_drops_instead_of_blocking_and_hands_over_the_newest() -> None:
    box: Mailbox[int] = Mailbox()
    consumer_may_run = threading.Event()
    got: list[int] = []

    def slow_consumer() -> None:
        consumer_may_run.wait()  # a consumer stuck in a long analysis
        while (item := box.take(timeout_s=0.5)) is not None:
            got.append(item)

    thread = threading.Thread(target=slow_consumer, daemon=True)
    thread.start()
    for k in range(10_000):  # the producer (a reader) finishes while the consumer has taken nothing
        box.offer(k)
    assert box.offered == 10_000 and box.taken == 0 and box.skipped == 9_999
    consumer_may_run.set()
    thread.join(5.0)
    assert got == [9_999]  # only the newest, never a backlog
    assert box.offered == box.taken + box.skipped


def test_a_failing_tap_never_stops_a_reader(tmp_path: Path) -> None:
    from rig.record.recorder import Recorder
    from rig.record.sources import X4M05Source
    from drivers.x4m05 import messages as x4
    from drivers.x4m05.driver import X4Frame

    class Driver:
        port = "test"

    recorder = Recorder(tmp_path / "t.mcap", expected_duration_s=1.0).start()
    radar = X4M05Source(recorder, Driver())

    def broken(_: Any) -> None:
        raise ValueError("analysis bug")

    radar.tap = broken
    bins = 20
    for k in range(5):
        radar._handle(X4Frame(frame_counter=k, device_time_s=1.0 + k / 17, host_rx_ns=1_000_000_000 + k * 58_000_000,
                              range_m=0.4 + x4.BIN_LENGTH_M * np.arange(bins), baseband=np.ones(bins, np.complex64),
                              carrier_hz=x4.CARRIER_HZ, bin_length_m=x4.BIN_LENGTH_M))
    summary = recorder.close()
    assert radar.tap_errors == 5
    assert summary.messages[topics.UWB_BASEBAND] == 5 and not summary.dropped


# -- the LiDAR analyser on rendered frames ---------------------------------------------------------------
def _render(scene: Any, times_s: np.ndarray, first_index: int = 0) -> list[TappedDepth]:
    from drivers.sim import sensors

    model = sensors.L515.at_resolution(320, 240)
    k = np.array([[model.fx, 0, model.cx], [0, model.fy, model.cy], [0, 0, 1.0]])
    return [TappedDepth(int(round(t * 1e9)), first_index + i, model.to_raw(scene.render(model, float(t)).depth_m),
                        model.depth_unit_m, k) for i, t in enumerate(times_s)]


@pytest.fixture(scope="module")
def seated() -> tuple[list[TappedDepth], list[TappedDepth]]:
    """3 s of a still person at 2 m (10 Hz), then 3 s of the same room with nobody in it."""
    from drivers.sim.scene import scene_for_trial

    times = np.arange(30) / FRAME_HZ
    person = _render(scene_for_trial(distance_m=2.0, speed_m_s=0.0, seed=4, rate_bpm=15.0), times)
    empty = _render(scene_for_trial(distance_m=2.0, speed_m_s=0.0, people=0, seed=4), times + 3.0, len(times))
    return person, empty


@pytest.fixture(scope="module")
def segmenter() -> Any:
    from pipeline.segmentation_model import PersonSegmenter

    return PersonSegmenter()


def _feed(live: LiveLidar, sink: ListSink, frames: list[TappedDepth]) -> None:
    for frame in frames:
        sink.clock_ns = frame.stamp_ns
        live.analyse(frame)


def _status(live: LiveLidar, sink: ListSink) -> LiveStatus:
    return live_status(live, None, ["P07"], margin_bpm=3.0, lost_after_s=2.0, now_ns=sink.now_ns())


def test_live_lidar_writes_every_target_topic_on_the_frames_log_time(seated, segmenter) -> None:
    person, _ = seated
    sink = ListSink()
    live = LiveLidar(sink, LiveConfig(min_waveform_s=1.0, min_rate_s=1.5), segmenter=segmenter)
    _feed(live, sink, person)
    stamps = {f.stamp_ns for f in person}
    for stream in topics.LIVE_TARGET_STREAMS:
        written = sink.on(topics.live_target(0, stream))
        assert written, stream
        assert {s for s, _ in written} <= stamps, stream  # stamped with an analysed frame's capture time
    assert not sink.on(topics.live_target(1, "translation"))  # one person, one target
    roi = sink.on(topics.live_target(0, "roi"))[-1][1]
    u0, v0, u1, v1 = roi["bbox_px"]
    assert 0 <= u0 < u1 < 320 and 0 <= v0 < v1 < 240 and roi["roi_points_now"] > 0
    cloud = sink.on(topics.live_target(0, "points"))[-1][1]
    data = np.frombuffer(cloud.data, "<f4").reshape(-1, 4)
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "roi"] and cloud.point_stride == 16
    assert 100 < len(data) <= LiveConfig().max_points
    assert 0 < data[:, 3].sum() < len(data)  # RoI points are marked, and not all of them
    assert 1.5 < float(np.median(data[:, 2])) < 2.5  # the person, 2 m away
    status = _status(live, sink)
    assert status.people[0].tracked and status.warnings == []


def test_a_person_who_leaves_is_reported_lost(seated, segmenter) -> None:
    person, empty = seated
    sink = ListSink()
    live = LiveLidar(sink, segmenter=segmenter)
    _feed(live, sink, person)
    assert _status(live, sink).warnings == []
    _feed(live, sink, empty[:10])  # 1 s away: within lost_after_s
    assert not any("lost" in w for w in _status(live, sink).warnings)
    _feed(live, sink, empty[10:])  # 3 s away
    status = _status(live, sink)
    assert not status.people[0].tracked
    assert any(w.startswith("P07: lost (not registered for") for w in status.warnings), status.warnings


def test_an_empty_roi_is_warned_about(seated, segmenter) -> None:
    """The chest and abdomen give no return (a dark, absorbing jumper: the L515's real failure): the person is
    still found and registered, but none of this frame's points falls in the RoI."""
    person, _ = seated
    sink = ListSink()
    live = LiveLidar(sink, segmenter=segmenter)
    _feed(live, sink, person[:15])
    u0, v0, u1, v1 = sink.on(topics.live_target(0, "roi"))[-1][1]["bbox_px"]
    masked = []
    for frame in person[15:]:
        raw = frame.depth_raw.copy()
        raw[v0:v1 + 1, u0 - 5:u1 + 6] = 0
        masked.append(TappedDepth(frame.stamp_ns, frame.frame_number, raw, frame.depth_unit_m, frame.intrinsics))
    _feed(live, sink, masked)
    status = _status(live, sink)
    assert "P07: RoI empty (no chest/abdomen point in view)" in status.warnings, status.warnings


# -- the radar's live chain --------------------------------------------------------------------------
def test_live_uwb_waveform_and_rate_follow_the_breathing() -> None:
    """Baseband synthesised by the emulator's own function for a person breathing at 15 bpm, fed at 17 Hz."""
    from drivers.sim.breathing import BreathingConfig
    from drivers.sim.people import Person, PersonConfig
    from drivers.x4m05 import messages as x4
    from drivers.x4m05.emulator import RadarSynthesisConfig, person_targets, synthesize_frames

    person = Person(PersonConfig(distance_m=2.0, breathing=BreathingConfig(rate_bpm=15.0, chest_pp_mm=8.0)),
                    floor_y=0.85, seed=2)
    radar = person.chest_point(0.0) + person.forward * 1.5
    synthesis = RadarSynthesisConfig(seed=2)
    rate_hz = x4.actual_frame_rate(17)
    times = np.arange(int(40 * rate_hz)) / rate_hz  # longer than the window: the window slides
    start, _, bins = x4.quantise_frame_area(0.4, 5.0)
    range_m = start + x4.BIN_LENGTH_M * np.arange(bins)
    targets = [person_targets([person], t, radar, synthesis)[0] for t in times]
    baseband = synthesize_frames(range_m, np.array([[t.range_m] for t in targets]),
                                 np.array([[t.amplitude] for t in targets]), synthesis, np.random.default_rng(2))
    sink = ListSink()
    config = LiveConfig(window_s=20.0)
    live = LiveUwb(sink, config, people=1)
    assert not live.update()  # nothing yet
    arrival_jitter_s = np.random.default_rng(3).uniform(-0.004, 0.004, len(times))  # as stamped on the host
    for t, frame in zip(times + arrival_jitter_s, baseband):
        live.offer(TappedUwb(int(round(t * 1e9)), frame, float(range_m[0]), x4.BIN_LENGTH_M, x4.CARRIER_HZ))
        if len(live.buffer) % int(rate_hz) == 0:  # a pass every simulated second
            live.update()
    samples = sink.on(topics.live_uwb(0, "respiration"))
    stamps = [s for s, _ in samples]
    assert stamps == sorted(set(stamps))  # each sample once, in time order
    assert 0 <= stamps[0] and stamps[-1] <= (times[-1] + 0.005) * 1e9
    written_span = len(times) - config.min_waveform_s * rate_hz
    assert 0.95 * written_span <= len(stamps) <= len(times)  # about one sample per frame period from then on
    assert np.min(np.diff(stamps)) > 0.5e9 / rate_hz
    assert abs(samples[-1][1]["range_m"] - float(np.mean([t.range_m for t in targets]))) < 0.15
    rates = sink.on(topics.live_uwb(0, "rate"))
    assert rates and rates[0][0] >= config.min_rate_s * 1e9 * 0.9
    assert all(r["window_s"] <= config.window_s for _, r in rates)
    truth = person.breathing.mean_rate_bpm(float(times[-1]) - config.window_s, float(times[-1]))
    assert abs(rates[-1][1]["rate_bpm"] - truth) < 1.5, (rates[-1], truth)


# -- the console ---------------------------------------------------------------------------------------
def test_the_console_line_shows_live_rates_and_warnings() -> None:
    from rig.console import live_lines

    status = LiveStatus([PersonLive("P07", 14.83, 15.1, True, 300), PersonLive("P08", None, 12.0, False, None)],
                        ["P08: lost (not registered for 3.0 s)"], frames=120, skipped=3)
    lines = live_lines(status)
    assert lines[0].startswith("live: P07 LiDAR 14.8 bpm · UWB 15.1 bpm   P08 LiDAR – bpm · UWB 12.0 bpm")
    assert "120 frames analysed, 3 skipped" in lines[0]
    assert lines[1:] == ["[yellow]live warning:[/] P08: lost (not registered for 3.0 s)"]


def test_rates_that_disagree_beyond_the_margin_are_warned_about() -> None:
    from rig.live.analysis import TargetLive

    class Lidar:
        error, frames = None, 50
        mailbox = Mailbox()

        def snapshot(self) -> tuple[int, list[TargetLive]]:
            return 10_000_000_000, [TargetLive(0, 0, last_stamp_ns=10_000_000_000, rate_bpm=15.0, roi_points_now=200)]

    class Uwb:
        def __init__(self, bpm: float) -> None:
            self.bpm = bpm

        def snapshot(self) -> list[Any]:
            from rig.live.uwb import ReflectorLive

            return [ReflectorLive(0, 2.0, self.bpm)]

    agree = live_status(Lidar(), Uwb(17.5), ["P07"], 3.0, 2.0, 10_000_000_000)
    assert agree.warnings == [] and agree.people[0].uwb_bpm == 17.5
    apart = live_status(Lidar(), Uwb(18.5), ["P07"], 3.0, 2.0, 10_000_000_000)
    assert apart.warnings == ["P07: LiDAR 15.0 bpm and UWB 18.5 bpm differ by 3.5 bpm (margin 3)"]


def test_the_live_margin_is_a_checked_profile_key() -> None:
    from rig.errors import RigError
    from rig.profile import builtin_profile, parse_profile

    assert builtin_profile("sim").live.rate_margin_bpm > 0
    assert parse_profile("[live]\nrate_margin_bpm = 2.5\n", "t.toml").live.rate_margin_bpm == 2.5
    with pytest.raises(RigError, match=r"t.toml \[live\] rate_margin_bpm"):
        parse_profile("[live]\nrate_margin_bpm = -1\n", "t.toml")


# -- a short simulated rig record with live analysis on ----------------------------------------------------
@pytest.mark.slow
def test_rig_record_sim_writes_live_topics_beside_the_raw_streams(tmp_path: Path) -> None:
    """20 s of ``rig record --sim``: live topics marked live, inside the recording's span, and a live rate
    within 2 bpm of the scene's true mean rate over the same window (a 20 s window counts ~5 breaths:
    half a breath of phase at either end is ±1.5 bpm)."""
    from mcap.reader import make_reader

    from rig.console import live_lines
    from rig.record.free_running import FreeRunning, record_free_running
    from rig.recording import decoders, read_info
    from rig.sim_device_set import SimulatedDeviceSet

    path = tmp_path / "live.mcap"
    device_set = SimulatedDeviceSet()
    seen: dict[str, Any] = {}

    def on_tick(session: Any) -> None:
        seen["breathing"] = device_set.world.scene.people[0].breathing
        seen["line"] = live_lines(session.live.status())[0]

    summary, interrupted = record_free_running(device_set, FreeRunning(output=path, duration_s=20.0,
                                                                       participant="P07"), on_tick=on_tick)
    assert interrupted is None and summary.dropped == {}  # the recorder dropped nothing with live analysis on
    info = read_info(path)
    for stream in topics.LIVE_TARGET_STREAMS:
        assert info.topics.get(topics.live_target(0, stream), 0) > 0, stream
    for stream in topics.LIVE_UWB_STREAMS:
        assert info.topics.get(topics.live_uwb(0, stream), 0) > 0, stream
    assert info.metadata["recorder"]["devices"]["live"]["frames_analysed"] > 30
    first, last = summary.span_ns[topics.DEPTH]
    radar_first, radar_last = summary.span_ns[topics.UWB_BASEBAND]
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=decoders())
        channels = {c.topic: c for c in reader.get_summary().channels.values()}
        live = [t for t in channels if topics.is_live(t)]
        assert all(channels[t].metadata.get(META_LIVE) == "true" for t in live)
        decoded: dict[str, list[tuple[int, Any]]] = {}
        for _s, channel, message, value in reader.iter_decoded_messages(topics=live):
            decoded.setdefault(channel.topic, []).append((message.log_time, value))
        depth_times = {m.log_time for _s, _c, m in reader.iter_messages(topics=[topics.DEPTH])}
        capture = [(v["true_time_ns"], v["scene_time_s"]) for _s, _c, _m, v in
                   reader.iter_decoded_messages(topics=[topics.SIM_CAPTURE]) if v["topic"] == topics.DEPTH]
    for topic, messages in decoded.items():
        radar = topic in {topics.live_uwb(0, s) for s in topics.LIVE_UWB_STREAMS}
        lo, hi = (radar_first, radar_last) if radar else (first, last)
        assert all(lo <= t <= hi for t, _ in messages), topic
        if not radar:
            assert {t for t, _ in messages} <= depth_times, topic  # on the analysed frame's log_time
    true_ns, scene_s = (np.array(v, float) for v in zip(*sorted(capture)))
    stamp, rate = decoded[topics.live_target(0, "rate")][-1]
    window = rate["window_s"]
    truth = seen["breathing"].mean_rate_bpm(float(np.interp(stamp - window * 1e9, true_ns, scene_s)),
                                            float(np.interp(stamp, true_ns, scene_s)))
    assert abs(rate["rate_bpm"] - truth) < 2.0, (rate, truth)
    uwb_rate = decoded[topics.live_uwb(0, "rate")][-1][1]["rate_bpm"]
    assert abs(uwb_rate - truth) < 2.5, (uwb_rate, truth)
    assert seen["line"].startswith("live: P07 LiDAR ") and " bpm · UWB " in seen["line"]
    assert "LiDAR – bpm" not in seen["line"] and "UWB – bpm" not in seen["line"]

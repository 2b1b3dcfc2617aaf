"""Clock synchronisation against the simulators' true clocks (drivers.sim.clock)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from scipy.optimize import linprog

from drivers.sim.clock import DeviceClock, TransportDelay
from rig.clock import (
    ESP32_US_WRAP_S,
    ClockConfig,
    ClockSync,
    ProbeSample,
    StampSample,
    SyncRecord,
    lower_envelope_fit,
    probe_offset_s,
    resync,
)
from rig.errors import RigError

HOST = DeviceClock(offset_s=5000.0)  # the host's monotonic clock is not true time either


def counter(device_s: np.ndarray, wrap_s: float | None) -> np.ndarray:
    """A 1 µs counter as a driver reads it."""
    ticks = np.floor(np.asarray(device_s) * 1e6)
    if wrap_s is not None:
        ticks = np.mod(ticks, round(wrap_s * 1e6))
    return ticks * 1e-6


def make_probes(clock: DeviceClock, up: TransportDelay, down: TransportDelay, duration_s: float,
                wrap_s: float | None = None, period_s: float = 2.0) -> list[ProbeSample]:
    """LSL bursts: 8 probes 64 ms apart every ``period_s``."""
    send = np.concatenate([s + 0.064 * np.arange(8) for s in np.arange(0.1, duration_s, period_s)])
    t1 = send + up.samples(len(send))
    t2 = t1 + 100e-6
    t3 = t2 + down.samples(len(send))
    d1, d2 = counter(clock.device_time(t1), wrap_s), counter(clock.device_time(t2), wrap_s)
    h0, h3 = HOST.device_time(send), HOST.device_time(t3)
    return [ProbeSample(*map(float, row)) for row in zip(h0, d1, d2, h3)]


def make_stamps(clock: DeviceClock, delay: TransportDelay, duration_s: float, rate_hz: float = 30.0,
                wrap_s: float | None = None) -> tuple[list[StampSample], np.ndarray]:
    """Hardware-timestamped frames and the true host time of each."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    raw = counter(clock.device_time(t), wrap_s)
    arrival = HOST.device_time(t + delay.samples(len(t)))
    return [StampSample(float(d), float(a)) for d, a in zip(raw, arrival)], HOST.device_time(t)


def feed(config: ClockConfig, samples: list) -> ClockSync:
    sync = ClockSync(config)
    for s in samples:
        sync.add(s)
    sync.flush()
    return sync


def probe_config(**kw) -> ClockConfig:
    return ClockConfig(device="x4m05", source="probes", **kw)


def stamp_config(**kw) -> ClockConfig:
    return ClockConfig(device="l515", source="stamps", **kw)


# ------------------------------------------------------------------ probes
def test_probes_recover_offset_and_drift_to_sub_ms() -> None:
    clock = DeviceClock(offset_s=123.456, drift_ppm=100.0)
    probes = make_probes(clock, TransportDelay(0.003, 0.002, seed=1), TransportDelay(0.003, 0.002, seed=2), 120.0)
    sync = feed(probe_config(), probes)
    t = np.linspace(10.0, 120.0, 500)
    err = sync.to_host(clock.device_time(t)) - HOST.device_time(t)
    assert np.max(np.abs(err)) < 0.3e-3
    (segment,) = sync.segments
    assert segment.drift_ppm == pytest.approx(100.0, abs=5.0)
    assert segment.offset_s == pytest.approx(5000.0 - 123.456, abs=0.02)  # host − device at its start
    sigma = sync.uncertainty_s(clock.device_time(t))
    assert np.all((sigma > 0) & (sigma < 1e-3))


def test_min_rtt_beats_naive_mean_under_asymmetric_outliers() -> None:
    """A third of the requests are held up 5–40 ms on the way out only."""
    clock = DeviceClock(offset_s=-40.0, drift_ppm=0.0)
    up = TransportDelay(0.002, 0.001, seed=3, outlier_prob=0.33, outlier_s=0.015)
    down = TransportDelay(0.002, 0.001, seed=4)
    probes = make_probes(clock, up, down, 60.0)
    true_offset = -40.0 - 5000.0  # device − host
    naive = [np.mean([probe_offset_s(p) for p in probes[i:i + 8]]) - true_offset for i in range(0, len(probes), 8)]
    sync = feed(probe_config(window_s=1e6), probes)
    mapped_offset = clock.device_time(30.0) - float(sync.to_host(clock.device_time(30.0)))
    min_rtt_error = abs(mapped_offset - true_offset)
    assert np.median(np.abs(naive)) > 1.5e-3  # the outliers really bias the mean
    assert min_rtt_error < 0.2e-3
    assert min_rtt_error < 0.1 * np.median(np.abs(naive))


def test_probe_reset_starts_a_new_segment() -> None:
    clock = DeviceClock(offset_s=500.0, drift_ppm=80.0, resets=[61.0], reset_to_s=0.0)
    probes = make_probes(clock, TransportDelay(0.002, 0.001, seed=5), TransportDelay(0.002, 0.001, seed=6), 120.0)
    sync = feed(probe_config(), probes)
    assert [s.reason for s in sync.segments] == ["start", "jump"]
    t = np.linspace(63.0, 120.0, 200)
    err = sync.to_host(clock.device_time(t), HOST.device_time(t) + 0.002) - HOST.device_time(t)
    assert np.max(np.abs(err)) < 0.5e-3
    t_before = np.linspace(5.0, 60.0, 200)  # still read in the old segment by arrival time
    err = sync.to_host(clock.device_time(t_before), HOST.device_time(t_before) + 0.002) - HOST.device_time(t_before)
    assert np.max(np.abs(err)) < 0.5e-3


def test_esp32_counter_wrap_is_not_a_reset() -> None:
    clock = DeviceClock(offset_s=ESP32_US_WRAP_S - 40.0, drift_ppm=-100.0)  # wraps ≈ 40 s in
    probes = make_probes(clock, TransportDelay(0.002, 0.001, seed=7), TransportDelay(0.002, 0.001, seed=8),
                         100.0, wrap_s=ESP32_US_WRAP_S)
    sync = feed(probe_config(wrap_period_s=ESP32_US_WRAP_S), probes)
    assert len(sync.segments) == 1
    t = np.linspace(5.0, 100.0, 400)
    raw = counter(clock.device_time(t), ESP32_US_WRAP_S)
    assert raw.min() < 60.0 < ESP32_US_WRAP_S - 60.0 < raw.max()  # both sides of the wrap
    err = sync.to_host(raw, HOST.device_time(t) + 0.003) - HOST.device_time(t)
    assert np.max(np.abs(err)) < 0.5e-3
    latest = float(sync.to_host(raw[-1]))  # no arrival time: read next to the newest sample
    assert latest == pytest.approx(HOST.device_time(t[-1]), abs=0.5e-3)


# ------------------------------------------------------------------ stamps
def test_envelope_on_one_way_stamps_within_1ms_at_100ppm() -> None:
    clock = DeviceClock(offset_s=37.0, drift_ppm=100.0)
    delay = TransportDelay(mean_s=0.0052, jitter_s=0.005, seed=9, outlier_prob=0.02)  # floor 0.2 ms
    stamps, truth = make_stamps(clock, delay, 120.0)
    env = feed(stamp_config(), stamps)
    err = env.to_host([s.device_s for s in stamps]) - truth
    assert np.percentile(np.abs(err), 99) < 1e-3
    assert np.max(np.abs(err)) < 1e-3
    assert env.segments[0].drift_ppm == pytest.approx(100.0, abs=5.0)
    # A robust fit of the same stamps estimates the mean delay: biased by ≈ the jitter.
    huber = feed(stamp_config(stamp_fit="huber"), stamps)
    huber_err = huber.to_host([s.device_s for s in stamps]) - truth
    assert np.median(huber_err) > 3e-3 > 5 * abs(np.median(err))


def test_envelope_fit_is_the_linear_program_optimum() -> None:
    """min Σ(h − line) s.t. line ≤ every point, solved by scipy's HiGHS for comparison."""
    rng = np.random.default_rng(10)
    device = np.sort(rng.uniform(0, 60, 400))
    host = device * (1 - 70e-6) + 3.0 + rng.exponential(0.004, 400)
    fit = lower_envelope_fit(device, host)
    x, y = device - device.mean(), host - device
    # variables (a, b): maximise n·a + b·Σx  subject to a + b·x_i ≤ y_i
    lp = linprog(c=[-len(x), -x.sum()], A_ub=np.column_stack([np.ones_like(x), x]), b_ub=y,
                 bounds=[(None, None), (-1e-3, 1e-3)], method="highs")
    assert lp.success
    assert fit.drift == pytest.approx(lp.x[1], abs=1e-9)
    assert fit.intercept_s == pytest.approx(lp.x[0], abs=1e-9)
    assert np.all(fit.to_host(device) <= host + 1e-12)


def test_stamp_reset_starts_new_segment_and_maps_both_sides() -> None:
    clock = DeviceClock(offset_s=900.0, drift_ppm=100.0, resets=[40.0], reset_to_s=0.0)
    stamps, truth = make_stamps(clock, TransportDelay(0.0022, 0.002, seed=11), 80.0)
    sync = ClockSync(stamp_config())
    online = []
    for s in stamps:
        sync.add(s)
        online.append(float(sync.to_host(s.device_s, s.host_receive_s)))
    sync.flush()
    assert [s.reason for s in sync.segments] == ["start", "jump"]
    assert sync.segments[1].host_start_s == pytest.approx(HOST.device_time(40.0), abs=0.01)
    device = np.array([s.device_s for s in stamps])
    arrival = np.array([s.host_receive_s for s in stamps])
    err = sync.to_host(device, arrival) - truth
    assert np.max(np.abs(err)) < 1e-3
    # Online, the few frames awaiting confirmation of the jump come back NaN, never wrong.
    online_err = np.array(online) - truth
    assert 1 <= np.isnan(online_err).sum() <= 5
    assert np.nanmax(np.abs(online_err[30 * 10:])) < 1.5e-3


def test_usb_stall_is_not_a_reset() -> None:
    """Frames queued 0.6 s behind a stall arrive together: late, mutually inconsistent, dropped."""
    clock = DeviceClock(offset_s=10.0, drift_ppm=50.0)
    stamps, truth = make_stamps(clock, TransportDelay(0.0012, 0.001, seed=12), 40.0)
    release = HOST.device_time(20.6)
    stalled = [StampSample(s.device_s, max(s.host_receive_s, release + 0.0003 * i))
               if 20.0 <= t - 5000.0 < 20.6 else s for i, (s, t) in enumerate(zip(stamps, truth))]
    sync = feed(stamp_config(), stalled)
    assert len(sync.segments) == 1
    err = sync.to_host([s.device_s for s in stamps]) - truth
    assert np.max(np.abs(err)) < 1e-3


def test_a_backlog_of_late_frames_is_not_a_reset() -> None:
    """2 s of frames all 80 ms late (a render backlog, a loaded host) agree with each other: they
    used to start a segment 80 ms late and another on the way back (the L515's 8 segments)."""
    clock = DeviceClock(offset_s=37.25, drift_ppm=30.0)
    stamps, truth = make_stamps(clock, TransportDelay(0.0012, 0.001, seed=13), 40.0)
    late = [StampSample(s.device_s, s.host_receive_s + 0.08) if 20.0 <= t - 5000.0 < 22.0 else s
            for s, t in zip(stamps, truth)]
    sync = ClockSync(stamp_config())
    online = []
    for s in late:
        sync.add(s)
        online.append(float(sync.to_host(s.device_s, s.host_receive_s)))
    assert [s.reason for s in sync.segments] == ["start"] and sync.rejected == 0
    assert np.max(np.abs(np.array(online)[30:] - truth[30:])) < 1e-3


def test_a_forward_clock_step_is_still_a_jump() -> None:
    """A stamp *earlier* than the envelope allows cannot be a delay: 0.2 s forward is a new segment."""
    clock = DeviceClock(offset_s=10.0, drift_ppm=30.0)
    stamps, truth = make_stamps(clock, TransportDelay(0.0012, 0.001, seed=14), 40.0)
    stepped = [StampSample(s.device_s + 0.2, s.host_receive_s) if t - 5000.0 >= 25.0 else s
               for s, t in zip(stamps, truth)]
    sync = feed(stamp_config(), stepped)
    assert [s.reason for s in sync.segments] == ["start", "jump"]
    err = sync.to_host([s.device_s for s in stepped], [s.host_receive_s for s in stepped]) - truth
    assert np.nanmax(np.abs(err)) < 1e-3


def test_explicit_wrap_width_many_wraps() -> None:
    """A 24-bit µs counter wraps every 16.8 s: six wraps in 100 s, one segment."""
    wrap = 2**24 * 1e-6
    clock = DeviceClock(offset_s=3.0, drift_ppm=-100.0)
    stamps, truth = make_stamps(clock, TransportDelay(0.0012, 0.001, seed=13), 100.0, wrap_s=wrap)
    sync = feed(stamp_config(wrap_period_s=wrap), stamps)
    assert len(sync.segments) == 1
    err = sync.to_host([s.device_s for s in stamps], [s.host_receive_s for s in stamps]) - truth
    assert np.max(np.abs(err)) < 1e-3


def test_unsynchronised_maps_to_nan() -> None:
    sync = ClockSync(probe_config())
    assert np.isnan(sync.to_host([1.0, 2.0])).all()
    assert not sync.synchronised


# ------------------------------------------------------------------ resync
def test_resync_from_serialised_samples_equals_online() -> None:
    clock = DeviceClock(offset_s=ESP32_US_WRAP_S - 30.0, drift_ppm=100.0, resets=[70.0])
    probes = make_probes(clock, TransportDelay(0.002, 0.001, seed=14), TransportDelay(0.002, 0.001, seed=15),
                         120.0, wrap_s=ESP32_US_WRAP_S)
    online = feed(probe_config(wrap_period_s=ESP32_US_WRAP_S), probes)
    text = json.dumps(online.record().to_dict())
    offline = resync(json.loads(text))
    assert offline.segments == online.segments
    assert len(online.segments) == 2
    t = np.linspace(0.0, 120.0, 300)
    raw = counter(clock.device_time(t), ESP32_US_WRAP_S)
    near = HOST.device_time(t) + 0.002
    assert np.array_equal(offline.to_host(raw, near), online.to_host(raw, near), equal_nan=True)


# ------------------------------------------------------------------ bad input
def test_bad_records_raise_one_line_errors() -> None:
    good = SyncRecord(probe_config(), [ProbeSample(1.0, 2.0, 2.0, 1.01)]).to_dict()
    broken = json.loads(json.dumps(good))
    del broken["samples"][0]["host_send_s"]
    with pytest.raises(RigError, match=r"clock\.samples\[0\]\.host_send_s: missing"):
        resync(broken)
    broken = json.loads(json.dumps(good))
    broken["samples"][0]["device_send_s"] = "soon"
    with pytest.raises(RigError, match=r"samples\[0\]\.device_send_s: expected a number"):
        resync(broken)
    broken = json.loads(json.dumps(good))
    broken["config"]["window_s"] = -1
    with pytest.raises(RigError, match=r"config\.window_s|x4m05\.window_s"):
        resync(broken)
    with pytest.raises(RigError, match="precedes host_send_s"):
        ClockSync(probe_config()).add(ProbeSample(2.0, 0.0, 0.0, 1.0))
    with pytest.raises(RigError, match="not finite"):
        ClockSync(stamp_config()).add(StampSample(float("nan"), 1.0))
    with pytest.raises(RigError, match="stamps clock got a probe"):
        ClockSync(stamp_config()).add(ProbeSample(1.0, 2.0, 2.0, 1.01))
    broken = json.loads(json.dumps(good))
    broken["config"]["burst_probes"] = "8"
    with pytest.raises(RigError, match=r"x4m05\.burst_probes: must be an integer"):
        resync(broken)
    broken = json.loads(json.dumps(good))
    broken["config"]["bogus"] = 1
    with pytest.raises(RigError, match=r"config\.bogus: unknown field"):
        resync(broken)
    with pytest.raises(RigError, match="source"):
        ClockConfig(device="x", source="radio")  # type: ignore[arg-type]


# ------------------------------------------------------------------ bench
def test_bench_sync_json_shape(capsys: pytest.CaptureFixture[str]) -> None:
    from rig import cli
    from rig.clock.bench import add_bench_sync_arguments, bench_sync

    code = cli.main(["bench", "sync", "--duration", "40", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert code == (0 if all(d["p99_ms"] <= result["goal_p99_ms"] for d in result["devices"].values()) else 1)
    assert set(result["devices"]) == {"l515", "x4m05", "robot_base"}
    for stats in result["devices"].values():
        assert 0 < stats["p50_ms"] <= stats["p99_ms"] <= stats["max_ms"] < 50
    parser = argparse.ArgumentParser()
    add_bench_sync_arguments(parser)
    with pytest.raises(RigError, match="--duration"):
        bench_sync(parser.parse_args(["--duration", "1"]))

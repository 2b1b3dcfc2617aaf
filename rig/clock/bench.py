"""``rig bench sync``: clock-synchronisation error against the simulators' true clocks.

Simulated time, no sleeping: each device's clock is a
:class:`drivers.sim.clock.DeviceClock` (100 ppm drift by default), every
transfer a :class:`drivers.sim.clock.TransportDelay` (floor + gamma jitter +
asymmetric outliers), and the host's monotonic clock has its own offset.  The
rig's traffic is replayed in arrival order through :class:`ClockSync`:

* ``l515``: 30 Hz frames with 1 µs hardware timestamps, no request channel
  (envelope fit; the Huber fit of the same stamps is shown for comparison);
* ``x4m05``: 17 Hz radar frames and LSL-style bursts of 8 time requests 64 ms
  apart every 2 s, ESP32 uint32 µs counter (started 5 min before its wrap, so
  every run crosses a wrap);
* ``robot_base``: 20 Hz telemetry and heartbeat echoes every 100 ms (one
  device timestamp per echo), also a uint32 µs counter.

Each data sample is mapped *online* the moment it arrives (what a live
recorder writes) and again after :func:`resync` of the whole record; the
error is mapped − true host time of the sample.  The ``reset`` variant
reboots every device mid-run (1.5 s silence, counter restarts at 0; the
probe devices' drivers fire a burst on reconnect).

One-way stamps cannot see the transport's smallest delay (it is
indistinguishable from an offset): the L515's error includes that floor
(``--usb-floor-ms``) unless ``ClockConfig.fixed_latency_s`` is calibrated.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from drivers.sim.clock import DeviceClock, TransportDelay
from rig import strict_json
from rig.clock.samples import ESP32_US_WRAP_S, ClockSample, ProbeSample, StampSample
from rig.clock.sync import ClockConfig, ClockSync, resync

HOST_CLOCK = DeviceClock(offset_s=5000.0, drift_ppm=0.0)
"""The host's monotonic clock: the reference timeline (its own offset from true time)."""

REBOOT_SILENCE_S = 1.5


@dataclass(frozen=True)
class BenchVariant:
    """One simulated trial."""

    name: str
    jitter_s: float
    duration_s: float = 600.0
    drift_ppm: float = 100.0
    reset_at_s: float | None = None
    outlier_prob: float = 0.02  # per transfer, per direction: asymmetric for probes
    outlier_s: float = 0.02
    usb_floor_s: float = 0.0002
    ble_floor_s: float = 0.0015
    seed: int = 0


@dataclass
class DeviceTrace:
    """A device's traffic in arrival order: sync samples interleaved with data samples."""

    config: ClockConfig
    arrivals: list[tuple[float, ClockSample | None, float, float]]  # (host arrival, sample, data raw stamp, truth)


@dataclass(frozen=True)
class DeviceResult:
    device: str
    method: str
    online_ms: tuple[float, float, float]  # p50, p99, max |error|
    resync_ms: tuple[float, float, float]
    unmapped_online: int
    unmapped_resync: int
    n_data: int
    segments: int
    drift_ppm: float


def _stamp_us(device_s: np.ndarray, wrap_s: float | None) -> np.ndarray:
    """A microsecond counter as the driver reads it: floored to 1 µs, wrapped if it wraps."""
    ticks = np.floor(np.asarray(device_s) * 1e6)
    if wrap_s is not None:
        ticks = np.mod(ticks, round(wrap_s * 1e6))
    return ticks * 1e-6


def _alive(true_t: np.ndarray, v: BenchVariant) -> np.ndarray:
    """False while a device reboots."""
    if v.reset_at_s is None:
        return np.ones(true_t.shape, bool)
    return ~((true_t >= v.reset_at_s) & (true_t < v.reset_at_s + REBOOT_SILENCE_S))


def _clock(offset_s: float, drift_ppm: float, v: BenchVariant) -> DeviceClock:
    resets = [] if v.reset_at_s is None else [v.reset_at_s]
    return DeviceClock(offset_s=offset_s, drift_ppm=drift_ppm, resets=resets, reset_to_s=0.0)


def _delay(floor_s: float, v: BenchVariant, seed: int) -> TransportDelay:
    return TransportDelay(mean_s=floor_s + v.jitter_s, jitter_s=v.jitter_s, seed=seed,
                          outlier_prob=v.outlier_prob, outlier_s=v.outlier_s)


def _data_stream(rate_hz: float, phase_s: float, clock: DeviceClock, delay: TransportDelay,
                 wrap_s: float | None, v: BenchVariant) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(arrival host time, raw device stamp, true host time) of a periodic stream."""
    t = np.arange(phase_s, v.duration_s, 1.0 / rate_hz)
    t = t[_alive(t, v)]
    raw = _stamp_us(clock.device_time(t), wrap_s)
    arrival = HOST_CLOCK.device_time(t + delay.samples(len(t)))
    return arrival, raw, HOST_CLOCK.device_time(t)


def _probe_times(v: BenchVariant, period_s: float, burst: int, spacing_s: float) -> np.ndarray:
    """True send times of the probes, plus a burst right after a reboot (driver reconnect)."""
    starts = list(np.arange(0.05, v.duration_s, period_s))
    if v.reset_at_s is not None:
        starts.append(v.reset_at_s + REBOOT_SILENCE_S + 0.01)
    t = np.sort(np.concatenate([s + spacing_s * np.arange(burst) for s in starts]))
    return t[(t < v.duration_s) & _alive(t, v)]


def _probes(send_t: np.ndarray, clock: DeviceClock, up: TransportDelay, down: TransportDelay,
            wrap_s: float | None, turnaround_s: float, rng: np.random.Generator) -> list[ProbeSample]:
    t1 = send_t + up.samples(len(send_t))
    t2 = t1 + turnaround_s * rng.uniform(0.5, 1.5, len(send_t)) if turnaround_s else t1
    t3 = t2 + down.samples(len(send_t))
    d1, d2 = _stamp_us(clock.device_time(t1), wrap_s), _stamp_us(clock.device_time(t2), wrap_s)
    h0, h3 = HOST_CLOCK.device_time(send_t), HOST_CLOCK.device_time(t3)
    return [ProbeSample(float(a), float(b), float(c), float(d)) for a, b, c, d in zip(h0, d1, d2, h3)]


def _merge(config: ClockConfig, probes: list[ProbeSample],
           data: tuple[np.ndarray, np.ndarray, np.ndarray]) -> DeviceTrace:
    arrivals: list[tuple[float, ClockSample | None, float, float]] = [
        (p.host_receive_s, p, math.nan, math.nan) for p in probes
    ]
    arrivals += [(float(a), None, float(r), float(t)) for a, r, t in zip(*data)]
    arrivals.sort(key=lambda e: e[0])
    return DeviceTrace(config, arrivals)


def simulate_l515(v: BenchVariant, stamp_fit: str = "envelope") -> DeviceTrace:
    """30 Hz frames whose hardware timestamps are the only clock evidence."""
    clock = _clock(37.25, v.drift_ppm, v)
    arrival, raw, truth = _data_stream(30.0, 0.01, clock, _delay(v.usb_floor_s, v, v.seed + 1), None, v)
    config = ClockConfig(device="l515", source="stamps", stamp_fit=stamp_fit)  # type: ignore[arg-type]
    arrivals: list[tuple[float, ClockSample | None, float, float]] = [
        (float(a), StampSample(float(r), float(a)), float(r), float(t)) for a, r, t in zip(arrival, raw, truth)
    ]
    arrivals.sort(key=lambda e: e[0])
    return DeviceTrace(config, arrivals)


def simulate_x4m05(v: BenchVariant) -> DeviceTrace:
    """17 Hz radar frames plus LSL bursts (8 × 64 ms every 2 s) of ESP32 time requests."""
    rng = np.random.default_rng(v.seed + 10)
    clock = _clock(ESP32_US_WRAP_S - 200.0, -v.drift_ppm, v)  # wraps at 200 s
    send_t = _probe_times(v, 2.0, 8, 0.064)
    probes = _probes(send_t, clock, _delay(v.usb_floor_s, v, v.seed + 11), _delay(v.usb_floor_s, v, v.seed + 12),
                     ESP32_US_WRAP_S, 100e-6, rng)
    data = _data_stream(17.0, 0.02, clock, _delay(v.usb_floor_s, v, v.seed + 13), ESP32_US_WRAP_S, v)
    return _merge(ClockConfig(device="x4m05", source="probes", wrap_period_s=ESP32_US_WRAP_S), probes, data)


def simulate_robot_base(v: BenchVariant) -> DeviceTrace:
    """20 Hz telemetry plus a heartbeat echo every 100 ms over BLE."""
    rng = np.random.default_rng(v.seed + 20)
    clock = _clock(12.0, v.drift_ppm, v)
    send_t = _probe_times(v, 0.1, 1, 0.0)
    probes = _probes(send_t, clock, _delay(v.ble_floor_s, v, v.seed + 21), _delay(v.ble_floor_s, v, v.seed + 22),
                     ESP32_US_WRAP_S, 0.0, rng)
    data = _data_stream(20.0, 0.03, clock, _delay(v.ble_floor_s, v, v.seed + 23), ESP32_US_WRAP_S, v)
    return _merge(ClockConfig(device="robot_base", source="probes", wrap_period_s=ESP32_US_WRAP_S), probes, data)


def _abs_stats_ms(err_s: np.ndarray) -> tuple[float, float, float]:
    a = np.abs(err_s[np.isfinite(err_s)]) * 1e3
    if a.size == 0:
        return (math.nan, math.nan, math.nan)
    return (float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max()))


def run_trace(trace: DeviceTrace, method: str) -> DeviceResult:
    """Replay a trace online, then resync its record, and score both against the truth."""
    sync = ClockSync(trace.config)
    online: list[np.ndarray] = []
    raws: list[float] = []
    nears: list[float] = []
    truths: list[float] = []
    waiting = 0  # data samples not yet mapped; all arrived under the current model

    def map_waiting() -> None:
        nonlocal waiting
        if waiting:
            online.append(sync.to_host(np.array(raws[-waiting:]), np.array(nears[-waiting:])))
            waiting = 0

    for arrival, sample, raw, truth in trace.arrivals:
        if sample is not None:
            map_waiting()  # the add may refit: map what arrived before it with the model it met
            sync.add(sample)
        if math.isfinite(truth):
            raws.append(raw)
            nears.append(arrival)
            truths.append(truth)
            waiting += 1
            if sample is not None:  # a stamp is its own data sample: map it at once
                map_waiting()
    map_waiting()
    offline = resync(sync.record())
    truth_arr = np.array(truths)
    online_err = np.concatenate(online) - truth_arr
    resync_err = offline.to_host(np.array(raws), np.array(nears)) - truth_arr
    return DeviceResult(
        device=trace.config.device, method=method,
        online_ms=_abs_stats_ms(online_err), resync_ms=_abs_stats_ms(resync_err),
        unmapped_online=int(np.isnan(online_err).sum()), unmapped_resync=int(np.isnan(resync_err).sum()),
        n_data=len(truths), segments=len(offline.segments), drift_ppm=offline.segments[-1].drift_ppm,
    )


SIMULATORS: dict[str, tuple[str, Callable[[BenchVariant], DeviceTrace]]] = {
    "l515": ("envelope", simulate_l515),
    "l515 (huber)": ("huber", lambda v: simulate_l515(v, "huber")),
    "x4m05": ("probes", simulate_x4m05),
    "robot_base": ("probes", simulate_robot_base),
}


def default_variants(duration_s: float, drift_ppm: float, seed: int) -> list[BenchVariant]:
    """The spec's range: 0.5 and 5 ms jitter, and a mid-run reboot at 2 ms jitter."""
    base = BenchVariant(name="", jitter_s=0.0, duration_s=duration_s, drift_ppm=drift_ppm, seed=seed)
    return [
        replace(base, name="jitter 0.5 ms", jitter_s=0.0005),
        replace(base, name="jitter 5 ms", jitter_s=0.005),
        replace(base, name="reset, jitter 2 ms", jitter_s=0.002, reset_at_s=duration_s / 2),
    ]


def run_bench(variants: list[BenchVariant]) -> list[tuple[BenchVariant, list[DeviceResult]]]:
    return [(v, [run_trace(sim(v), method) for method, sim in SIMULATORS.values()]) for v in variants]


def _summary(results: list[tuple[BenchVariant, list[DeviceResult]]]) -> dict[str, object]:
    """Worst online figures per device over all variants (the headline), plus every row."""
    devices: dict[str, dict[str, float]] = {}
    for _, rows in results:
        for r in rows:
            if r.method == "huber":
                continue
            worst = devices.setdefault(r.device, {"p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0})
            for key, value in zip(("p50_ms", "p99_ms", "max_ms"), r.online_ms):
                worst[key] = round(max(worst[key], value), 4)
    rows_out = [
        {"variant": v.name, "device": r.device, "method": r.method,
         "online": dict(zip(("p50_ms", "p99_ms", "max_ms"), (round(x, 4) for x in r.online_ms))),
         "resync": dict(zip(("p50_ms", "p99_ms", "max_ms"), (round(x, 4) for x in r.resync_ms))),
         "unmapped_online": r.unmapped_online, "unmapped_resync": r.unmapped_resync,
         "n": r.n_data, "segments": r.segments, "drift_ppm": round(r.drift_ppm, 2)}
        for v, rows in results for r in rows
    ]
    return {"devices": devices, "goal_p99_ms": 1.0, "variants": rows_out}


def add_bench_sync_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rig bench sync``."""
    parser.add_argument("--end-to-end", action="store_true",
                        help="record a real simulated session instead (all three simulators, render lag, recorder) "
                             "and score every stream's log_time against the truth channel, online and after resync")
    parser.add_argument("--duration", type=float, default=None,
                        help="time, s: simulated per variant (default 600), or recorded with --end-to-end (default 30)")
    parser.add_argument("--speed", type=float, default=0.0,
                        help="--end-to-end: base speed in m/s, back and forth (default 0: still)")
    parser.add_argument("--keep", metavar="FILE", default=None,
                        help="--end-to-end: keep the recording at FILE (.mcap) instead of a temporary file")
    parser.add_argument("--drift-ppm", type=float, default=100.0, help="device clock drift (default 100 ppm)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


add_arguments = add_bench_sync_arguments  # the name the bench group looks for


def bench_sync(args: argparse.Namespace) -> int:
    """Run the variants and print a rich table (or ``--json``); 1 if a p99 misses 1 ms."""
    from rig.errors import RigError

    if getattr(args, "end_to_end", False):
        from rig.clock.e2e import bench_end_to_end

        args.duration = 30.0 if args.duration is None else args.duration
        return bench_end_to_end(args)
    args.duration = 600.0 if args.duration is None else args.duration
    if not (args.duration >= 30.0):
        raise RigError(f"--duration: need at least 30 simulated seconds, got {args.duration!r}")
    results = run_bench(default_variants(args.duration, args.drift_ppm, args.seed))
    summary = _summary(results)
    if args.json:
        strict_json.emit(summary)
    else:
        _print_table(results)
    devices: dict[str, dict[str, float]] = summary["devices"]  # type: ignore[assignment]
    return 0 if all(d["p99_ms"] <= 1.0 for d in devices.values()) else 1


def _print_table(results: list[tuple[BenchVariant, list[DeviceResult]]]) -> None:
    from rig import terminal
    from rich.table import Table

    table = Table(title="clock sync error vs true time (|mapped − true|, ms; goal p99 ≤ 1 ms)")
    for col in ("variant", "device", "method", "online p50", "online p99", "online max", "resync p99",
                "resync max", "unmapped on/re", "segments", "drift ppm"):
        table.add_column(col, justify="left" if col in ("variant", "device", "method") else "right")
    for v, rows in results:
        for r in rows:
            p99_style = "green" if r.online_ms[1] <= 1.0 else "red"
            table.add_row(
                v.name, r.device, r.method,
                f"{r.online_ms[0]:.3f}", f"[{p99_style}]{r.online_ms[1]:.3f}[/]", f"{r.online_ms[2]:.3f}",
                f"{r.resync_ms[1]:.3f}", f"{r.resync_ms[2]:.3f}",
                f"{r.unmapped_online}/{r.unmapped_resync}", str(r.segments), f"{r.drift_ppm:+.1f}",
            )
    console = terminal.console()
    console.width = max(console.width, 132)  # 11 columns: do not squeeze them into a pipe's 80
    console.print(table)

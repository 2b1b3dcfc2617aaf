"""``rig bench live``: every stream through the recorder with the live analysis on; does it keep up?

The scene is rendered once (a person at 2 m, the base still, breathing regularly at 15 bpm so that a
20 s loop of 5 breaths joins seamlessly) into 600 depth frames and 340 radar frames (the X4M05 emulator's
own synthesis), which are then fed on an absolute schedule — depth at 30 Hz, radar at 17 Hz, base
telemetry at 20 Hz, with their clock evidence — through the very sources ``rig record`` uses
(``L515Source``, ``X4M05Source``, ``RobotBaseSource``) into one recorder and a real file; the sources'
taps feed :class:`rig.live.session.LiveAnalysis`. The simulator's rendering (~25 ms a frame here) does
not count, the live analysis does, the recorder's writer does.

Reported: recorder drops per topic (target 0), live frames analysed per second, the latency from a
frame's capture to its live respiration sample (median and p99; goal median ≤ 150 ms), the live rates
against the offline analysis of the same file (:func:`rig.score.match_respiration`, what is scored),
and the CPU of each core and of this process over the run. Exit 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from rig import strict_json
from rig.record.bench import Periodic

DEPTH_HZ = 30.0
TELEMETRY_HZ = 20.0
LOOP_S = 20.0
"""Pre-rendered loop: 5 breaths at 15 bpm."""
RATE_BPM = 15.0
LATENCY_GOAL_MS = 150.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=600.0, help="recording time, s (default 600)")
    parser.add_argument("--dir", default=None, help="where to write the trial file (default: a temporary folder)")
    parser.add_argument("--keep", action="store_true", help="keep the recorded file")


def _scene() -> Any:
    from drivers.sim.breathing import BreathingConfig
    from drivers.sim.people import PersonConfig
    from drivers.sim.scene import Scene, SceneConfig

    person = PersonConfig(pseudonym="P01", distance_m=2.0,
                          breathing=BreathingConfig(rate_bpm=RATE_BPM, period_cv=0.0, depth_cv=0.0))
    return Scene(SceneConfig(people=[person], seed=3))


def render_loop() -> tuple[list[np.ndarray], Any, float, np.ndarray, np.ndarray, float]:
    """(depth frames z16, intrinsics, depth unit, radar baseband (frames, bins), range axis, radar Hz) of one loop."""
    from drivers.l515.driver import Intrinsics
    from drivers.sim import sensors
    from drivers.x4m05 import messages as x4
    from drivers.x4m05.emulator import RadarSynthesisConfig, person_targets, synthesize_frames

    scene = _scene()
    model = sensors.L515.at_resolution(320, 240)
    depth = [model.to_raw(scene.render(model, k / DEPTH_HZ).depth_m) for k in range(int(LOOP_S * DEPTH_HZ))]
    intr = Intrinsics(model.width, model.height, model.fx, model.fy, model.cx, model.cy, "none", (0.0,) * 5)
    radar_hz = x4.actual_frame_rate(17)
    times = np.arange(int(round(LOOP_S * radar_hz))) / radar_hz
    start, _, bins = x4.quantise_frame_area(0.4, 5.0)
    range_m = start + x4.BIN_LENGTH_M * np.arange(bins)
    synthesis = RadarSynthesisConfig(seed=3)
    targets = [person_targets(scene.people, t, scene.radar_position, synthesis)[0] for t in times]
    baseband = synthesize_frames(range_m, np.array([[t.range_m] for t in targets]),
                                 np.array([[t.amplitude] for t in targets]), synthesis, np.random.default_rng(3))
    return depth, intr, model.depth_unit_m, baseband.astype(np.complex64), range_m, radar_hz


def _cpu_times() -> list[tuple[float, float]] | None:
    """(busy, total) jiffies per core from /proc/stat (Linux); None elsewhere."""
    try:
        lines = Path("/proc/stat").read_text().splitlines()
    except OSError:
        return None
    out = []
    for line in lines:
        if line.startswith("cpu") and line[3:4].isdigit():
            values = [float(v) for v in line.split()[1:]]
            idle = values[3] + (values[4] if len(values) > 4 else 0.0)
            out.append((sum(values) - idle, sum(values)))
    return out


def run_live_bench(duration_s: float, path: Path, progress: Any = None) -> dict[str, Any]:
    """Record ``duration_s`` of pre-rendered streams with live analysis on; the numbers, before the offline part."""
    from drivers.l515.driver import L515Config, L515DepthFrame, StreamState, StreamStats
    from drivers.robot_base.driver import TelemetrySample
    from drivers.robot_base.protocol import BaseState, Fault, Telemetry
    from drivers.x4m05 import messages as x4
    from drivers.x4m05.driver import DriverStats, X4Frame
    from rig.clock import ProbeSample
    from rig.live.session import LiveAnalysis
    from rig.profile import builtin_profile
    from rig.record.recorder import Recorder, RecorderConfig
    from rig.record.sources import L515Source, RobotBaseSource, UwbRecordConfig, X4M05Source

    depth, intr, unit, baseband, range_m, radar_hz = render_loop()

    class _Driver:  # what the sources read off a driver besides the frames
        config, state, stats, running = L515Config(serial="bench"), StreamState.STREAMING, StreamStats(), True
        port = "bench"

    x4_driver = _Driver()
    x4_driver.stats = DriverStats()  # type: ignore[assignment]
    recorder = Recorder(path, RecorderConfig(), expected_duration_s=duration_s + 30.0)
    recorder.start()
    l515 = L515Source(recorder, _Driver())
    radar = X4M05Source(recorder, x4_driver, UwbRecordConfig())
    robot = RobotBaseSource(recorder, None, None)  # type: ignore[arg-type]  # fed directly: no loop, no base
    live = LiveAnalysis.for_profile(recorder, builtin_profile("sim"), ["P01"])
    live.attach(l515, radar)
    recorder.add_stats_source("live", live.counts)
    live.start()
    t0 = time.monotonic()

    def depth_tick(k: int) -> None:
        l515._handle(L515DepthFrame(depth=depth[k % len(depth)], depth_unit_m=unit, intrinsics=intr,
                                    device_timestamp_s=100.0 + (time.monotonic() - t0), host_receive_ns=time.monotonic_ns(),
                                    frame_number=k, timestamp_domain="hardware_clock", metadata={}))
        if progress is not None and k % int(DEPTH_HZ) == 0:
            progress(k / DEPTH_HZ)

    def radar_tick(k: int) -> None:
        radar._handle(X4Frame(frame_counter=k, device_time_s=50.0 + (time.monotonic() - t0),
                              host_rx_ns=time.monotonic_ns(), range_m=range_m, baseband=baseband[k % len(baseband)],
                              carrier_hz=x4.CARRIER_HZ, bin_length_m=x4.BIN_LENGTH_M))
        if k % int(2 * radar_hz) < 8:  # a burst of 8 time requests every 2 s
            h = time.monotonic()
            d = 50.0 + (h - t0)
            radar.clock.add(ProbeSample(h - 0.0004, d - 0.0002, d - 0.0001, h))

    def robot_tick(k: int) -> None:
        now = time.monotonic_ns()
        telemetry = Telemetry(device_time_us=12_000_000 + k * 50_000, position_m=0.0, velocity_m_s=0.0,
                              battery_pct=90, faults=Fault.NONE, state=BaseState.IDLE)
        robot._handle(TelemetrySample(telemetry, now, 0.0))
        if k % 2 == 0:  # a heartbeat echo every 100 ms
            h = now / 1e9
            d = 12.0 + (h - t0)
            robot.clock.add(ProbeSample(h - 0.004, d - 0.002, d - 0.002, h))

    stop = threading.Event()
    threads = [Periodic("bench-depth", DEPTH_HZ, depth_tick, stop), Periodic("bench-uwb", radar_hz, radar_tick, stop),
               Periodic("bench-robot", TELEMETRY_HZ, robot_tick, stop)]
    cpu0, proc0, wall0 = _cpu_times(), time.process_time(), time.monotonic()
    for t in threads:
        t.start()
    try:
        stop.wait(duration_s)
    finally:
        stop.set()
        for t in threads:
            t.join()
        l515.stop()  # releases frames still held for the clock's settling
        cpu1, proc1, wall1 = _cpu_times(), time.process_time(), time.monotonic()
        live.stop()
        summary = recorder.close({"bench": "live"})
    per_core = None
    if cpu0 is not None and cpu1 is not None:
        per_core = [round((b1 - b0) / max(t1 - t0_, 1e-9), 3) for (b0, t0_), (b1, t1) in zip(cpu0, cpu1)]
    numbers = live.summary()
    seconds = wall1 - wall0
    status = live.status()
    return {
        "seconds": round(seconds, 3), "path": str(path),
        "messages": summary.messages,
        "recorder_dropped": {t: n for t, n in sorted(summary.dropped.items())},
        "recorder_dropped_total": int(sum(summary.dropped.values())),
        "live_frames_per_s": round(numbers["frames_analysed"] / max(seconds, 1e-9), 2),
        **numbers,
        "live_lidar_rates_bpm": [r for _, r in live.lidar.targets[min(live.lidar.targets)].rates]
        if live.lidar.targets else [],
        "live_uwb_rates_bpm": [r for _, r in live.uwb.reflectors[0].rates],
        "live_lidar_rate_bpm": status.people[0].lidar_bpm, "live_uwb_rate_bpm": status.people[0].uwb_bpm,
        "cpu_per_core": per_core, "cpu_process_cores": round((proc1 - proc0) / max(seconds, 1e-9), 3),
        "error": summary.error,
    }


def offline_rates(path: Path) -> dict[str, Any]:
    """The offline analysis of the same file (what is scored): LiDAR and UWB rates over the whole trial."""
    from rig.errors import RigError
    from rig.score import match_respiration

    try:
        matched = match_respiration(path)
    except RigError as exc:
        return {"offline_error": str(exc), "offline_lidar_rate_bpm": None, "offline_uwb_rate_bpm": None}
    lidar = matched.lidar.targets[0].respiration_rate_bpm
    uwb = matched.radar[0].rate_bpm if matched.radar else float("nan")
    return {"offline_lidar_rate_bpm": round(float(lidar), 3), "offline_uwb_rate_bpm": round(float(uwb), 3),
            "offline_frames": matched.lidar.frames}


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def bench_live(args: argparse.Namespace) -> int:
    from rig import terminal
    from rig.errors import RigError

    if not (args.duration >= 30.0 and np.isfinite(args.duration)):
        raise RigError(f"--duration {args.duration:g}: must be ≥ 30 s (the live rate needs a window of signal)")
    folder = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="rig-bench-live-"))
    path = folder / "bench-live.mcap"
    if path.exists():
        raise RigError(f"{path}: exists; give another --dir")
    console = terminal.console(stderr=True)
    console.print(f"rig bench live: rendering a {LOOP_S:g} s loop, then {args.duration:g} s through the recorder …")
    report = run_live_bench(args.duration, path)
    console.print("offline analysis of the same file …")
    report.update(offline_rates(path))
    half = len(report["live_lidar_rates_bpm"]) // 2
    report["live_lidar_rate_bpm_median"] = _median(report["live_lidar_rates_bpm"][half:])
    report["live_uwb_rate_bpm_median"] = _median(report["live_uwb_rates_bpm"][len(report["live_uwb_rates_bpm"]) // 2:])
    report["scene_rate_bpm"] = RATE_BPM
    for side in ("lidar", "uwb"):
        live, offline = report[f"live_{side}_rate_bpm_median"], report[f"offline_{side}_rate_bpm"]
        report[f"{side}_live_minus_offline_bpm"] = (round(live - offline, 3)
                                                    if live is not None and offline is not None else None)
    median = report["latency_ms_median"]
    report["targets"] = {"recorder_dropped_total": 0, "latency_ms_median_max": LATENCY_GOAL_MS}
    report["ok"] = report["recorder_dropped_total"] == 0 and median is not None and median <= LATENCY_GOAL_MS
    if not args.keep:
        try:
            os.unlink(path)
        except OSError:
            pass
        report["path"] = None
    for key in ("live_lidar_rates_bpm", "live_uwb_rates_bpm"):
        report[key] = [round(r, 3) for r in report[key]]
    if args.json:
        strict_json.emit(report)
    else:
        _table(report)
    return 0 if report["ok"] else 1


def _table(report: dict[str, Any]) -> None:
    from rig import terminal
    from rich.table import Table

    from rig.format import topics

    def num(value: Any, digits: int = 1) -> str:
        return "–" if value is None else f"{value:.{digits}f}"

    table = Table("measure", "value", title=f"rig bench live: {report['seconds']:.0f} s, all streams through the "
                                            "recorder with live analysis on")
    table.add_row("recorder drops (target 0)", str(report["recorder_dropped_total"]))
    table.add_row("depth frames recorded", str(report["messages"].get(topics.DEPTH, 0)))
    table.add_row("live frames analysed / s", num(report["live_frames_per_s"]))
    table.add_row("live frames skipped", str(report["frames_skipped"]))
    table.add_row("capture → live respiration, median ms (goal ≤ 150)", num(report["latency_ms_median"]))
    table.add_row("capture → live respiration, p99 ms", num(report["latency_ms_p99"]))
    table.add_row("LiDAR rate bpm: live (median, 2nd half) / offline", f"{num(report['live_lidar_rate_bpm_median'], 2)} / "
                  f"{num(report['offline_lidar_rate_bpm'], 2)}")
    table.add_row("UWB rate bpm: live (median, 2nd half) / offline", f"{num(report['live_uwb_rate_bpm_median'], 2)} / "
                  f"{num(report['offline_uwb_rate_bpm'], 2)}")
    cores = report["cpu_per_core"]
    table.add_row("CPU per core", "–" if cores is None else ", ".join(f"{c:.0%}" for c in cores))
    table.add_row("CPU of this process, cores", num(report["cpu_process_cores"], 2))
    terminal.console().print(table)

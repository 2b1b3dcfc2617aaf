"""``rig bench record``: does the recorder keep up with every stream of a trial, dropping nothing?

Two sources, because rendering the scene costs ~25 ms per L515 frame on this
machine and the L515 simulator alone cannot hold 30 Hz here:

* ``--source replay`` (default): the writer path in isolation at the real rates.
  Pre-rendered depth frames (320×240 z16, looped) at 30 Hz, X4M05 baseband
  frames at 17 Hz, robot telemetry at 20 Hz and the clock samples of each go
  through the very source code the recorder uses (``L515Source``,
  ``X4M05Source``, ``RobotBaseSource`` stamping and queueing) into the one
  writer thread and a real file; the drivers' transports are not involved.
* ``--source sim``: the whole ``rig record --sim`` session (real drivers on the
  simulators). Its depth rate is whatever the renderer manages; the table
  shows the simulator's own skipped frames separately from recorder drops.

JSON: ``{"seconds", "messages": {topic: n}, "dropped": {topic: n}, ...}``.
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
from rig.record.recorder import Recorder, RecorderConfig, RecordSummary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=600.0, help="trial length, s (default 600)")
    parser.add_argument("--source", choices=("replay", "sim"), default="replay",
                        help="replay: pre-rendered frames at real rates; sim: the real simulator session")
    parser.add_argument("--dir", default=None, help="where to write the trial file (default: a temporary folder)")
    parser.add_argument("--keep", action="store_true", help="keep the recorded file")


def _depth_frames(n: int) -> tuple[list[np.ndarray], Any]:
    """``n`` rendered L515 frames of a breathing person (raw z16), and the intrinsics."""
    from drivers.l515.driver import Intrinsics
    from drivers.sim import sensors
    from drivers.sim.scene import scene_for_trial

    scene = scene_for_trial(distance_m=2.0, speed_m_s=0.2, seed=3)
    model = sensors.L515.at_resolution(320, 240)
    frames = [model.to_raw(scene.render(model, k / 30.0).depth_m) for k in range(n)]
    intr = Intrinsics(model.width, model.height, model.fx, model.fy, model.cx, model.cy, "none", (0.0,) * 5)
    return frames, intr


class Periodic(threading.Thread):
    """Calls ``tick(k)`` at ``rate_hz`` on an absolute schedule until stopped (late ticks run at once): how the
    benches feed the recorder at the devices' rates (also :mod:`rig.live.bench`)."""

    def __init__(self, name: str, rate_hz: float, tick: Any, stop: threading.Event) -> None:
        super().__init__(name=name, daemon=True)
        self.rate_hz, self.tick, self.stop_event = rate_hz, tick, stop

    def run(self) -> None:
        start, k = time.monotonic(), 0
        while not self.stop_event.is_set():
            due = start + k / self.rate_hz
            if self.stop_event.wait(max(due - time.monotonic(), 0.0)):
                return
            self.tick(k)
            k += 1


def run_replay(duration_s: float, path: Path) -> RecordSummary:
    """The recorder fed at the rig's real rates from pre-rendered data."""
    from drivers.l515.driver import L515Config, L515DepthFrame, StreamState, StreamStats
    from drivers.robot_base.driver import TelemetrySample
    from drivers.robot_base.protocol import BaseState, Fault, Telemetry
    from drivers.x4m05 import messages as x4
    from drivers.x4m05.driver import DriverStats, X4Frame
    from rig.record.sources import L515Source, RobotBaseSource, UwbRecordConfig, X4M05Source

    depth, intr = _depth_frames(30)
    start, _, bins = x4.quantise_frame_area(0.4, 5.0)
    rng = np.random.default_rng(0)
    baseband = (rng.standard_normal((64, bins)) + 1j * rng.standard_normal((64, bins))).astype(np.complex64) * 1e-3

    class _Driver:  # what the sources read off a driver besides the frames: config, state, counters
        config, state, stats, running = L515Config(serial="bench"), StreamState.STREAMING, StreamStats(), True
        port, frame_rate_hz = "bench", 17.0

    x4_driver = _Driver()
    x4_driver.stats = DriverStats()  # type: ignore[assignment]
    recorder = Recorder(path, RecorderConfig(), expected_duration_s=duration_s)
    recorder.start()
    l515 = L515Source(recorder, _Driver())
    radar = X4M05Source(recorder, x4_driver, UwbRecordConfig())
    robot = RobotBaseSource(recorder, loop=None, make_base=None)  # type: ignore[arg-type]  # fed by hand: no loop, no driver
    recorder.add_stats_source("l515", l515.stats)
    t0 = time.monotonic()

    def depth_tick(k: int) -> None:
        now = time.monotonic_ns()
        l515._handle(L515DepthFrame(depth=depth[k % len(depth)], depth_unit_m=0.00025, intrinsics=intr,
                                    device_timestamp_s=100.0 + k / 30.0, host_receive_ns=now, frame_number=k,
                                    timestamp_domain="hardware_clock", metadata={}))

    def radar_tick(k: int) -> None:
        radar._handle(X4Frame(frame_counter=k, device_time_s=50.0 + k / 17.0, host_rx_ns=time.monotonic_ns(),
                              range_m=start + x4.BIN_LENGTH_M * np.arange(bins), baseband=baseband[k % 64],
                              carrier_hz=x4.CARRIER_HZ, bin_length_m=x4.BIN_LENGTH_M))
        if k % 34 < 8:  # a burst of 8 time requests every 2 s
            from rig.clock import ProbeSample

            h = time.monotonic()
            d = 50.0 + (h - t0)
            radar.clock.add(ProbeSample(h - 0.0004, d - 0.0002, d - 0.0001, h))

    def robot_tick(k: int) -> None:
        now = time.monotonic_ns()
        telemetry = Telemetry(device_time_us=12_000_000 + k * 50_000, position_m=0.001 * (k % 300), velocity_m_s=0.02,
                              battery_pct=90, faults=Fault.NONE, state=BaseState.MOVING)
        robot._handle(TelemetrySample(telemetry, now, 0.001 * (k % 300)))
        if k % 2 == 0:  # a heartbeat echo every 100 ms
            from rig.clock import ProbeSample

            h = now / 1e9
            d = 12.0 + (h - t0)
            robot.clock.add(ProbeSample(h - 0.004, d - 0.002, d - 0.002, h))

    stop = threading.Event()
    threads = [Periodic("bench-depth", 30.0, depth_tick, stop), Periodic("bench-uwb", 17.0, radar_tick, stop),
               Periodic("bench-robot", 20.0, robot_tick, stop)]
    for t in threads:
        t.start()
    stop.wait(duration_s)
    stop.set()
    for t in threads:
        t.join()
    return recorder.close({"bench": "replay"})


def run_sim(duration_s: float, path: Path) -> RecordSummary:
    from rig.record.free_running import FreeRunning, record_free_running
    from rig.sim_device_set import SimulatedDeviceSet

    return record_free_running(SimulatedDeviceSet(), FreeRunning(output=path, duration_s=duration_s))[0]


def bench_record(args: argparse.Namespace) -> int:
    folder = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="rig-bench-record-"))
    path = folder / f"bench-record-{args.source}.mcap"
    cpu0, wall0 = time.process_time(), time.monotonic()
    summary = run_replay(args.duration, path) if args.source == "replay" else run_sim(args.duration, path)
    cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
    report = {
        "source": args.source, "seconds": round(summary.seconds, 3), "messages": summary.messages,
        "dropped": {t: summary.dropped.get(t, 0) for t in sorted({*summary.messages, *summary.dropped})},
        "late": summary.late, "bytes": summary.bytes_written,
        "mb_per_s": round(summary.bytes_written / 1e6 / max(summary.seconds, 1e-9), 3),
        "cpu_fraction_of_one_core": round(cpu / max(wall, 1e-9), 3),
        "devices": summary.devices, "error": summary.error,
    }
    if not args.keep:
        try:
            os.unlink(path)
        except OSError:
            pass
    if args.json:
        strict_json.emit(report, default=str)
        return 0
    from rig import terminal
    from rich.table import Table

    table = Table("topic", "messages", "rate Hz", "dropped", "late",
                  title=f"rig bench record ({args.source}, {report['seconds']:.0f} s, {report['mb_per_s']} MB/s on disk, "
                        f"{report['cpu_fraction_of_one_core']:.0%} of a core)")
    for topic, n in sorted(summary.messages.items()):
        table.add_row(topic, str(n), f"{n / max(summary.seconds, 1e-9):.2f}", str(report["dropped"][topic]),
                      str(summary.late.get(topic, 0)))
    terminal.console().print(table)
    return 0

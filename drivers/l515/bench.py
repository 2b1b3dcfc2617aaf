"""``rig bench l515``: the simulated L515 end to end (scene → software device → rs.pipeline → driver).

Shows, per depth mode, whether the simulator keeps the 30 Hz schedule on this
machine (delivered rate, late and dropped frames, render time), the delay from
capture to the driver's host receive time, and the error of the device stamps
against the simulator's clock truth (should be ≤ 1 µs: stamps are taken at the
capture time, not when rendering finished).

``--with-rig`` runs the L515 the way a trial does instead: the whole simulated
world (X4M05 emulator, bumble robot base, L515 on one scene, in this process)
with the real drivers attached (the robot driver heartbeating, the radar
streaming) and a recorder-like consumer that drains and compresses every depth
and radar frame. It reports whether the L515 keeps 30 Hz beside all that: the
delivered rate, late and skipped-behind frames, render time, and the CPU of the
process that renders.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import threading
import time
import zlib
from dataclasses import asdict, dataclass

import numpy as np

from rig import strict_json


@dataclass
class L515BenchRow:
    mode: str
    seconds: float
    frames: int
    rate_hz: float
    dropped: int
    late: int
    render_ms_mean: float
    render_ms_p95: float
    latency_ms_p50: float
    latency_ms_p95: float
    stamp_error_us_max: float


@dataclass
class L515RigBenchRow:
    """The L515 beside the other simulators and their drivers (``--with-rig``)."""

    mode: str
    render: str
    """Where frames were rendered: ``process`` (the render worker) or ``thread`` (the feeder thread)."""
    seconds: float
    frames: int
    rate_hz: float
    delivered_rate_hz: float
    """Frames the simulator delivered per second of the run (the driver's ``rate_hz`` counts what it got)."""
    late: int
    skipped_behind: int
    dropped: int
    render_ms_mean: float
    render_ms_p95: float
    cpu_render_pct: float
    """CPU of the process that renders (the worker, or this process when rendering in a thread), % of one core."""
    cpu_main_pct: float
    """CPU of this process (every simulator, driver and the consumer), % of one core."""
    camera_lost: str | None
    robot_fault: str | None
    radar_frames: int
    load_avg_1m: float


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=None,
                        help="streaming time per depth mode, s (default 3; 60 with --with-rig)")
    parser.add_argument("--modes", default="320x240,640x480", help="comma-separated WxH (1024x768 also valid)")
    parser.add_argument("--distance", type=float, default=2.0, help="person distance, m")
    parser.add_argument("--with-rig", action="store_true",
                        help="run the other simulators, their drivers and a recorder-like consumer beside the L515 "
                             "(first mode of --modes only)")
    parser.add_argument("--render", choices=("process", "thread"), default="process",
                        help="with --with-rig: render in the worker process (default) or in the feeder thread")


def _parse_modes(text: str) -> list[tuple[int, int]]:
    from rig.errors import RigError

    out = []
    for item in text.split(","):
        try:
            w, h = (int(v) for v in item.lower().split("x"))
        except ValueError as exc:
            raise RigError(f"--modes: {item!r} is not WxH") from exc
        out.append((w, h))
    return out


def measure_mode(width: int, height: int, seconds: float, distance_m: float) -> L515BenchRow:
    """Stream one depth mode from a fresh simulator for ``seconds`` and summarise it."""
    import pyrealsense2 as rs

    from drivers.l515.driver import L515, L515Config
    from drivers.l515.simulator import L515SimConfig, L515Simulator
    from drivers.sim.clock import DeviceClock
    from drivers.sim.scene import scene_for_trial

    clock = DeviceClock(offset_s=42.0, drift_ppm=30.0)
    sim = L515Simulator(scene_for_trial(distance_m=distance_m, speed_m_s=0.2), L515SimConfig(clock=clock),
                        context=rs.context())
    cam = L515(L515Config(serial=sim.serial, width=width, height=height, frame_timeout_s=2.0), context=sim.context)
    frames = []
    with sim:
        cam.start()
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            f = cam.read(timeout_s=max(t_end - time.monotonic(), 0.01))
            if f is not None:
                frames.append(f)
        cam.stop()
    records = [sim.record_for(f.frame_number) for f in frames]
    pairs = [(f, r) for f, r in zip(frames, records) if r is not None]
    render = np.array([r.render_s for _, r in pairs]) * 1e3
    latency = np.array([sim.true_time(f.host_receive_ns) - r.true_time_s for f, r in pairs]) * 1e3
    stamp_err = np.array([abs(f.device_timestamp_s - clock.device_time(r.true_time_s)) for f, r in pairs]) * 1e6
    span = (frames[-1].device_timestamp_s - frames[0].device_timestamp_s) if len(frames) > 1 else 0.0

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if len(a) else float("nan")

    return L515BenchRow(
        mode=f"{width}x{height}", seconds=seconds, frames=len(frames),
        rate_hz=(len(frames) - 1) / span if span > 0 else 0.0, dropped=cam.stats.dropped, late=sim.stats.late,
        render_ms_mean=float(render.mean()) if len(render) else float("nan"), render_ms_p95=pct(render, 95),
        latency_ms_p50=pct(latency, 50), latency_ms_p95=pct(latency, 95),
        stamp_error_us_max=float(stamp_err.max()) if len(stamp_err) else float("nan"),
    )


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` (Linux /proc; the worker is not this process)."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Consumer(threading.Thread):
    """What the recorder does to the frames, roughly: take every depth and radar frame, compress the depth."""

    def __init__(self, camera: object, radar: object) -> None:
        super().__init__(name="bench-consumer", daemon=True)
        self.camera, self.radar = camera, radar
        self.frames: list = []
        self.radar_frames = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            frame = self.camera.read(timeout_s=0.05)  # type: ignore[attr-defined]
            if frame is not None:
                zlib.compress(frame.depth.tobytes(), 1)
                self.frames.append(frame)
            while self.radar.frames_available():  # type: ignore[attr-defined]
                self.radar.read_frame(timeout_s=0.0)  # type: ignore[attr-defined]
                self.radar_frames += 1


async def _measure_with_rig(width: int, height: int, seconds: float, distance_m: float,
                            render_process: bool) -> L515RigBenchRow:
    from drivers.l515.driver import L515, L515Config
    from drivers.robot_base.driver import RobotBase
    from drivers.x4m05.driver import X4M05, X4M05Config
    from rig.connect import robot_base_config
    from rig.profile import builtin_profile
    from rig.sim_device_set import SimulatedWorld, default_conditions

    profile = builtin_profile("sim")
    async with SimulatedWorld.running(profile, default_conditions(distance_m),
                                      render_process=render_process) as world:
        sim = world.l515
        cam = L515(L515Config(serial=sim.serial, width=width, height=height), context=sim.context)
        radar = X4M05(X4M05Config(port=world.x4m05.port)).open()
        consumer = _Consumer(cam, radar)
        render_pid = sim.render_pid or os.getpid()
        try:
            # The profile's base settings and pairing key, as the rig connects (rig/connect.py).
            async with RobotBase(robot_base_config(profile), backend=world.air.bleak_backend()) as base:
                radar.start_streaming()
                cam.start()
                consumer.start()
                before = sim.stats.delivered, sim.stats.late, sim.stats.skipped_behind
                wall0, main0, render0 = time.monotonic(), time.process_time(), _cpu_seconds(render_pid)
                await asyncio.sleep(seconds)
                wall = time.monotonic() - wall0
                main_cpu, render_cpu = time.process_time() - main0, _cpu_seconds(render_pid) - render0
                after = sim.stats.delivered, sim.stats.late, sim.stats.skipped_behind
                robot_fault = base.fault_reason
        finally:
            consumer.stop.set()
            if consumer.is_alive():
                consumer.join()
            cam.stop()
            radar.close()
    frames = consumer.frames
    records = [r for r in (sim.record_for(f.frame_number) for f in frames) if r is not None]
    render = np.array([r.render_s for r in records]) * 1e3
    span = frames[-1].device_timestamp_s - frames[0].device_timestamp_s if len(frames) > 1 else 0.0
    return L515RigBenchRow(
        mode=f"{width}x{height}", render="process" if render_pid != os.getpid() else "thread", seconds=round(wall, 2),
        frames=len(frames), rate_hz=(len(frames) - 1) / span if span > 0 else 0.0,
        delivered_rate_hz=(after[0] - before[0]) / wall, late=after[1] - before[1],
        skipped_behind=after[2] - before[2], dropped=cam.stats.dropped,
        render_ms_mean=float(render.mean()) if len(render) else float("nan"),
        render_ms_p95=float(np.percentile(render, 95)) if len(render) else float("nan"),
        cpu_render_pct=100.0 * render_cpu / wall, cpu_main_pct=100.0 * main_cpu / wall,
        camera_lost=cam.loss_reason or None, robot_fault=robot_fault, radar_frames=consumer.radar_frames,
        load_avg_1m=os.getloadavg()[0],
    )


def bench_l515_with_rig(args: argparse.Namespace) -> int:
    (w, h), *_ = _parse_modes(args.modes)
    row = asyncio.run(_measure_with_rig(w, h, args.duration if args.duration is not None else 60.0, args.distance,
                                        render_process=args.render == "process"))
    if args.json:
        strict_json.emit({"bench": "l515", "with_rig": True, "target_rate_hz": 29.0, "rows": [asdict(row)]})
        return 0
    from rig import terminal
    from rich.table import Table

    table = Table(title=f"Simulated L515 beside the whole simulated rig (target ≥ 29 Hz; load {row.load_avg_1m:.1f})")
    for col in ("mode", "render", "s", "rate Hz", "delivered Hz", "late", "skipped", "dropped",
                "render ms (mean/p95)", "CPU % render/main", "lost", "robot fault"):
        table.add_column(col, justify="right")
    table.add_row(row.mode, row.render, f"{row.seconds:.0f}", f"{row.rate_hz:.1f}", f"{row.delivered_rate_hz:.1f}",
                  str(row.late), str(row.skipped_behind), str(row.dropped),
                  f"{row.render_ms_mean:.0f}/{row.render_ms_p95:.0f}", f"{row.cpu_render_pct:.0f}/{row.cpu_main_pct:.0f}",
                  row.camera_lost or "-", row.robot_fault or "-")
    terminal.console().print(table)
    return 0


def bench_l515(args: argparse.Namespace) -> int:
    if args.with_rig:
        return bench_l515_with_rig(args)
    seconds = args.duration if args.duration is not None else 3.0
    rows = [measure_mode(w, h, seconds, args.distance) for w, h in _parse_modes(args.modes)]
    if args.json:
        strict_json.emit({"bench": "l515", "target_rate_hz": 30.0, "rows": [asdict(r) for r in rows]})
        return 0
    from rig import terminal
    from rich.table import Table

    table = Table(title="Simulated L515 through rs.pipeline (target 30 Hz; stamp error ≤ 1 µs)")
    for col in ("mode", "frames", "rate Hz", "dropped", "late", "render ms (mean/p95)",
                "capture→host ms (p50/p95)", "stamp err µs"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(r.mode, str(r.frames), f"{r.rate_hz:.1f}", str(r.dropped), str(r.late),
                      f"{r.render_ms_mean:.0f}/{r.render_ms_p95:.0f}", f"{r.latency_ms_p50:.0f}/{r.latency_ms_p95:.0f}",
                      f"{r.stamp_error_us_max:.2f}")
    terminal.console().print(table)
    return 0


__all__ = ["add_arguments", "bench_l515", "measure_mode", "L515BenchRow", "L515RigBenchRow"]

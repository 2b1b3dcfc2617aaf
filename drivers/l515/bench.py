"""``rig bench l515``: the simulated L515 end to end (scene → software device → rs.pipeline → driver).

Shows, per depth mode, whether the simulator keeps the 30 Hz schedule on this
machine (delivered rate, late and dropped frames, render time), the delay from
capture to the driver's host receive time, and the error of the device stamps
against the simulator's clock truth (should be ≤ 1 µs: stamps are taken at the
capture time, not when rendering finished).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass

import numpy as np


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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=3.0, help="streaming time per depth mode")
    parser.add_argument("--modes", default="320x240,640x480", help="comma-separated WxH (1024x768 also valid)")
    parser.add_argument("--distance", type=float, default=2.0, help="person distance (m)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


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


def bench_l515(args: argparse.Namespace) -> int:
    rows = [measure_mode(w, h, args.seconds, args.distance) for w, h in _parse_modes(args.modes)]
    if args.json:
        print(json.dumps({"bench": "l515", "target_rate_hz": 30.0, "rows": [asdict(r) for r in rows]}))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Simulated L515 through rs.pipeline (target 30 Hz; stamp error ≤ 1 µs)")
    for col in ("mode", "frames", "rate Hz", "dropped", "late", "render ms (mean/p95)",
                "capture→host ms (p50/p95)", "stamp err µs"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(r.mode, str(r.frames), f"{r.rate_hz:.1f}", str(r.dropped), str(r.late),
                      f"{r.render_ms_mean:.0f}/{r.render_ms_p95:.0f}", f"{r.latency_ms_p50:.0f}/{r.latency_ms_p95:.0f}",
                      f"{r.stamp_error_us_max:.2f}")
    Console().print(table)
    return 0


__all__ = ["add_arguments", "bench_l515", "measure_mode", "L515BenchRow"]

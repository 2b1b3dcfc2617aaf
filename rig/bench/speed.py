"""`rig bench speed`: frames per second of the whole pipeline on a 60 s L515 trial.

The trial (30 Hz, 320×240, 20 cm/s at 2 m) is simulated once into a cached
MCAP file; the timed part reads it back and runs every stage — decoding,
segmentation, instance split, point cloud + SOR, ICP + MICP — exactly as
`rig analyze` does, less the two ablation baselines. ``--people 1 3`` adds a
row for a scene of three seated people at 3 m (the cost per person). Goals, on 2
cores: ≥ 90 frames/s (3× the L515's 30 Hz) for one person, ≥ 30 frames/s for
three.

Each row reports the wall clock and, beside it, CPU time: per stage (the CPU
clock of the thread that ran it) and for the whole process. On a machine
shared with other work the wall clock counts their load too, the CPU times
much less so; the load average before and after is in the report.

Measured on the 2-core development machine at load average < 2 (issue 11): before 87.4 frames/s for
one person; after 108.1 and 107.3 for one person, 81.0 and 81.4 for three at 3 m.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

from rig import strict_json
from rig.errors import RigError
from rig.simulate import SimulatedTrial, simulate_to_mcap

L515_RATE_HZ = 30.0
GOAL_FPS = {1: 90.0, 3: 30.0}
"""Frames per second each scene must reach; other head counts are measured without a goal."""
SCENE_DISTANCE_M = {1: 2.0}
"""Default distance per head count: several people at 3 m (the model merges three seated people at 2 m,
whose seats are 0.9 m apart, into one; at 3 m it tells them apart on most frames)."""


def cached_trial(duration_s: float, seed: int, people: int = 1, distance_m: float = 2.0) -> Path:
    """The benchmark's recording, simulated on first use and kept in the user cache.

    ``simulate_to_mcap`` writes under a temporary name and renames, so a killed first run leaves no
    half-written cache behind."""
    base = Path(os.environ.get("RIG_CACHE_DIR") or Path.home() / ".cache" / "lidar-rig") / "bench"
    base.mkdir(parents=True, exist_ok=True)
    name = f"speed_l515_{duration_s:g}s_seed{seed}"
    if people != 1 or distance_m != 2.0:
        name += f"_{people}p_{distance_m:g}m"
    path = base / f"{name}.mcap"
    if not path.exists():
        simulate_to_mcap(SimulatedTrial(speed_m_s=0.2, distance_m=distance_m, duration_s=duration_s, people=people,
                                        rate_hz=L515_RATE_HZ, seed=seed, rate_bpm=None if people > 1 else 15.0),
                         path, start_ns=0)
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=60.0, help="of 30 Hz L515 recording, s (default 60)")
    parser.add_argument("--seed", type=int, default=1, help="scene seed (default 1)")
    parser.add_argument("--serial", action="store_true", help="no segmentation look-ahead thread")
    parser.add_argument("--people", type=int, nargs="+", default=[1], metavar="N",
                        help="people in the scene, one row each (default 1; e.g. --people 1 3)")
    parser.add_argument("--distance", type=float, default=None,
                        help="of the people from the device, m (default 2 for one person, 3 for more)")


def run_scene(path: Path, serial: bool, progress_label: str) -> dict[str, Any]:
    """Analyse one cached trial and time it: one row of the report."""
    from pipeline.analyze import PipelineConfig, analyze_frames
    from pipeline.segmentation_model import PersonSegmenter
    from rig import recording
    from rig.format import topics
    from rig.progress import progress_bar

    segmenter = PersonSegmenter()
    frames = recording.read_info(path).topics[topics.DEPTH]
    load_before = os.getloadavg()[0]
    started, cpu_started = time.perf_counter(), time.process_time()
    with progress_bar(progress_label, frames) as advance:
        result = analyze_frames(recording.iter_depth_frames(path, with_truth=False), PipelineConfig(baselines=False),
                                segmenter=segmenter, progress=advance, parallel=not serial)
    seconds, cpu_seconds = time.perf_counter() - started, time.process_time() - cpu_started
    fps = result.frames / seconds
    n = max(result.frames, 1)
    return {
        "file": path.name, "frames": result.frames, "seconds": round(seconds, 3), "fps": round(fps, 2),
        "realtime_factor": round(fps / L515_RATE_HZ, 3),
        "stages_ms": {k: round(v, 3) for k, v in result.stage_ms.items()},
        "stages_cpu_ms": {k: round(v, 3) for k, v in result.stage_cpu_ms.items()},
        "cpu_ms_per_frame": round(1e3 * cpu_seconds / n, 3),
        "model_frames": result.model_frames,
        "parallel": not serial, "targets": len(result.targets),
        "rate_bpm": [round(t.respiration_rate_bpm, 3) for t in result.targets],
        "load_average": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }


def bench_speed(args: argparse.Namespace) -> int:
    if any(p < 1 or p > 4 for p in args.people):
        raise RigError(f"--people {' '.join(map(str, args.people))}: 1–4 people per scene")
    rows = []
    for people in args.people:
        distance = args.distance if args.distance is not None else SCENE_DISTANCE_M.get(people, 3.0)
        path = cached_trial(args.duration, args.seed, people, distance)
        row = {"people": people, "distance_m": distance, **run_scene(path, args.serial, f"bench speed, {people} p")}
        goal = GOAL_FPS.get(people)
        row["goal_fps"] = goal
        row["goal_met"] = None if goal is None else row["fps"] >= goal
        rows.append(row)
    missed = [r for r in rows if r["goal_met"] is False]
    if args.json:
        strict_json.emit({**rows[0], "scenes": rows})
    else:
        _print(rows)
    return 1 if missed else 0


def _print(rows: list[dict[str, Any]]) -> None:
    from rig import terminal
    from rich.table import Table

    console = terminal.console()
    stages = list(dict.fromkeys(k for r in rows for k in r["stages_ms"]))
    table = Table(title=f"Pipeline speed — {rows[0]['frames']} L515 frames (320×240, 30 Hz), ms / frame "
                        "(wall clock | CPU of its thread)")
    table.add_column("stage")
    for r in rows:
        table.add_column(f"{r['people']} p at {r['distance_m']:g} m", justify="right")
    for stage in stages:
        table.add_row(stage, *(f"{r['stages_ms'].get(stage, 0):.2f} | {r['stages_cpu_ms'].get(stage, 0):.2f}"
                               for r in rows))
    table.add_row("[b]whole run[/b]", *(f"{1000 * r['seconds'] / max(r['frames'], 1):.2f} | {r['cpu_ms_per_frame']:.2f}"
                                        for r in rows))
    table.add_row("model ran on", *(f"{r['model_frames']} frames" for r in rows))
    console.print(table)
    for r in rows:
        goal = "" if r["goal_fps"] is None else f" (goal ≥ {r['goal_fps']:g}: {'met' if r['goal_met'] else 'missed'})"
        console.print(f"{r['people']} p: {r['fps']:.1f} frames/s = {r['realtime_factor']:.2f}× real time{goal}; "
                      f"{r['targets']} tracked; load average {r['load_average'][0]:.2f} → {r['load_average'][1]:.2f}")

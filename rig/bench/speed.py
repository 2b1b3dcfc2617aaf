"""`rig bench speed`: frames per second of the whole pipeline on a 60 s L515 trial.

The trial (30 Hz, 320×240, 20 cm/s at 2 m) is simulated once into a cached
MCAP file; the timed part reads it back and runs every stage — decoding,
segmentation, instance split, point cloud + SOR, ICP + MICP — exactly as
`rig analyze` does, less the two ablation baselines. Goal: ≥ 3× real time (≥ 90 frames/s) on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from rig import strict_json
from rig.simulate import SimulatedTrial, simulate_to_mcap

L515_RATE_HZ = 30.0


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


def bench_speed(args: argparse.Namespace) -> int:
    from pipeline.analyze import PipelineConfig, analyze_frames
    from pipeline.segmentation_model import PersonSegmenter
    from rig import recording
    from rig.format import topics
    from rig.progress import progress_bar

    path = cached_trial(args.duration, args.seed)
    segmenter = PersonSegmenter()
    frames = recording.read_info(path).topics[topics.DEPTH]
    started = time.perf_counter()
    with progress_bar("bench speed", frames) as advance:
        result = analyze_frames(recording.iter_depth_frames(path, with_truth=False), PipelineConfig(baselines=False),
                                segmenter=segmenter, progress=advance, parallel=not args.serial)
    seconds = time.perf_counter() - started
    fps = result.frames / seconds
    report = {
        "frames": result.frames, "seconds": round(seconds, 3), "fps": round(fps, 2),
        "realtime_factor": round(fps / L515_RATE_HZ, 3),
        "stages_ms": {k: round(v, 3) for k, v in result.stage_ms.items()},
        "parallel": not args.serial, "targets": len(result.targets),
        "rate_bpm": [round(t.respiration_rate_bpm, 3) for t in result.targets],
    }
    if args.json:
        strict_json.emit(report)
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"Pipeline speed — {result.frames} L515 frames (320×240, 30 Hz), {path.name}")
        table.add_column("stage")
        table.add_column("ms / frame", justify="right")
        for k, v in report["stages_ms"].items():
            table.add_row(k, f"{v:.2f}")
        table.add_row("[b]wall clock[/b]", f"{1000 * seconds / max(result.frames, 1):.2f}")
        Console().print(table)
        Console().print(f"{fps:.1f} frames/s = {fps / L515_RATE_HZ:.2f}× real time (goal ≥ 3×)")
    return 0

"""`rig demo` (what `make demo` runs): a whole simulated trial, end to end.

Until the protocols land, the demo records a moving-base trial from the
simulated scene, analyses it with the full pipeline, and prints LiDAR rates
against the simulator's truth, next to the paper's baselines.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.analyze import PipelineConfig, analyze_frames
from rig import recording
from rig.analyze_cli import print_summary, write_outputs
from rig.progress import progress_bar
from rig.simulate import SimulatedTrial, simulate_to_mcap


def run_demo(args: argparse.Namespace) -> int:
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    trial = SimulatedTrial(speed_m_s=0.2, distance_m=2.0, duration_s=args.duration, rate_hz=15.0, people=1, seed=7)
    path = out / "demo_speed20_dist2.mcap"
    print(f"1/3 recording a simulated trial: base at {trial.speed_m_s * 100:.0f} cm/s over {trial.span_m * 100:.0f} cm, "
          f"person at {trial.distance_m:.1f} m, {trial.duration_s:.0f} s → {path}")
    simulate_to_mcap(trial, path)
    print("2/3 analysing: CLAHE depth → person segmentation → SOR → ICP and MICP → eq. 4 → rate")
    n = recording.read_info(path).topics[recording.TOPIC_DEPTH]
    with progress_bar("analysing", n) as advance:
        result = analyze_frames(recording.iter_depth_frames(path, with_truth=False), PipelineConfig(), progress=advance)
    outputs = out / "demo_speed20_dist2.pipeline.mcap"
    write_outputs(result, outputs)
    print("3/3 results (MICP is the paper's method; ICP-only and direct RoI are its baselines)")
    truth = recording.read_info(path).metadata["trial"]["truth_mean_rate_bpm"]
    print_summary(path, result, truth)
    if result.targets:
        err = abs(result.targets[0].micp.rate_bpm - truth[0]) / truth[0] * 100
        print(f"MICP relative rate error: {err:.2f} % (paper: < 5 % at 20 cm/s)")
    print(f"recording: {path}\npipeline outputs for Foxglove: {outputs}")
    return 0

"""`rig analyze`: the pipeline over one recording, as a table or one JSON object."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pipeline.analyze import AnalysisResult, PipelineConfig, analyze_frames, frames_from
from pipeline.roi import RoiSpec
from rig import strict_json
from rig import recording
from rig.errors import RigError
from rig.outputs import check_output
from rig.pipeline_outputs import write_pipeline_outputs
from rig.progress import progress_bar


def _truth_rates(path: Path) -> list[float] | None:
    """The simulator's true mean rates, when the recording came from it."""
    if path.is_dir():
        return None
    trial = recording.read_info(path).metadata.get("trial", {})
    rates = trial.get("truth_mean_rate_bpm")
    return list(rates) if isinstance(rates, list) else None


def _fmt(value: float | None) -> str:
    return "—" if value is None or not np.isfinite(value) else f"{value:.2f}"


def print_summary(path: Path, result: AnalysisResult, truth: list[float] | None) -> None:
    from rig import terminal
    from rich.table import Table

    console = terminal.console()
    table = Table(title=f"{path.name}: {result.frames} frames, {result.duration_s:.1f} s")
    for col in ("target", "bbox (px)", "rate bpm (MICP)", "spectral", "eq.4 |·|", "ICP only", "direct RoI",
                "frames", "tracked", "re-seeds"):
        table.add_column(col, justify="right")
    if truth:
        table.add_column("truth bpm (sim)", justify="right")
    for t in result.targets:
        row = [str(t.id), ",".join(map(str, t.bbox_px)), _fmt(t.micp.rate_bpm), _fmt(t.micp.spectral_rate_bpm),
               _fmt(t.micp_abs.rate_bpm), _fmt(t.icp_only.rate_bpm if t.icp_only else None),
               _fmt(t.direct.rate_bpm if t.direct else None), str(t.frames), f"{t.tracked_share:.0%}",
               str(t.reseeds)]
        if truth:
            row.append(", ".join(f"{r:.2f}" for r in truth))
        table.add_row(*row)
    console.print(table)
    for w in result.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}")
    if not result.targets:
        console.print("[red]no person was tracked long enough to measure respiration[/red]")


def run_analyze(args: argparse.Namespace) -> int:
    path = Path(args.path)
    if not path.exists():
        raise RigError(f"{path}: no such file or folder")
    config = PipelineConfig(roi=RoiSpec.parse(args.roi), roi_weight=args.roi_weight, signed=not args.eq4_abs,
                            projection=args.projection, model=args.model, truth_masks=args.truth_masks)
    if args.outputs:  # before the costly analysis: a refused output path should not waste it
        check_output(args.outputs, [path], args.force)
    frames, count, skipped = frames_from(path)
    with progress_bar(f"analysing {path.name}", count or 0, enabled=not args.json) as advance:
        result = analyze_frames(frames, config, progress=advance)
    result.warnings[:0] = skipped()
    if result.frames == 0:
        raise RigError(f"{path}: no depth frames")
    if args.outputs:
        write_pipeline_outputs(result, Path(args.outputs), source=path, force=args.force)
    if args.json:
        strict_json.emit(result.to_json())
    else:
        print_summary(path, result, _truth_rates(path))
        if args.outputs:
            print(f"pipeline outputs written to {args.outputs}")
    return 0

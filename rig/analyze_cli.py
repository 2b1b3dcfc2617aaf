"""`rig analyze`: the pipeline over one recording, as a table or one JSON object."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from pipeline.analyze import AnalysisResult, PipelineConfig, analyze_frames, frames_from
from pipeline.roi import RoiSpec
from rig import recording
from rig.errors import RigError
from rig.format import topics
from rig.progress import progress_bar


def _truth_rates(path: Path) -> list[float] | None:
    """The simulator's true mean rates, when the recording came from it."""
    if path.is_dir():
        return None
    trial = recording.read_info(path).metadata.get("trial", {})
    rates = trial.get("truth_mean_rate_bpm")
    return list(rates) if isinstance(rates, list) else None


def write_outputs(result: AnalysisResult, output: Path) -> None:
    """Translations, y(t) and rates back to MCAP, so Foxglove can plot them against the input."""
    with recording.RecordingWriter(output) as writer:
        writer.add_metadata("analysis", {"targets": len(result.targets), "frames": result.frames})
        for target in result.targets:
            for t, icp, micp in zip(target.t_s, target.icp_translation, target.micp_translation):
                stamp = int(round(t * 1e9))
                writer.write_json(topics.pipeline_output(target.id, "translation"), {
                    "t_s": float(t), "icp_m": icp.tolist(), "micp_m": micp.tolist(),
                    "icp_minus_micp_z_mm": float((icp[2] - micp[2]) * 1e3)}, stamp)
            for t, y in zip(target.micp.t_s, target.micp.signal_m):
                writer.write_json(topics.pipeline_output(target.id, "respiration"), {"t_s": float(t), "signal_mm": float(y * 1e3)},
                                  int(round(t * 1e9)))
            for t, bpm in target.micp.rate_series:
                writer.write_json(topics.pipeline_output(target.id, "rate"), {"t_s": t, "rate_bpm": bpm}, int(round(t * 1e9)))


def _fmt(value: float | None) -> str:
    return "—" if value is None or not np.isfinite(value) else f"{value:.2f}"


def print_summary(path: Path, result: AnalysisResult, truth: list[float] | None) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title=f"{path.name}: {result.frames} frames, {result.duration_s:.1f} s")
    for col in ("target", "bbox (px)", "rate bpm (MICP)", "spectral", "eq.4 |·|", "ICP only", "direct RoI",
                "frames", "re-seeds"):
        table.add_column(col, justify="right")
    if truth:
        table.add_column("truth bpm (sim)", justify="right")
    for t in result.targets:
        row = [str(t.id), ",".join(map(str, t.bbox_px)), _fmt(t.micp.rate_bpm), _fmt(t.micp.spectral_rate_bpm),
               _fmt(t.micp_abs.rate_bpm), _fmt(t.icp_only.rate_bpm if t.icp_only else None),
               _fmt(t.direct.rate_bpm if t.direct else None), str(t.frames), str(t.reseeds)]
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
                            model=args.model, truth_masks=args.truth_masks)
    frames, count, skipped = frames_from(path)
    with progress_bar(f"analysing {path.name}", count or 0, enabled=not args.json) as advance:
        result = analyze_frames(frames, config, progress=advance)
    result.warnings[:0] = skipped()
    if result.frames == 0:
        raise RigError(f"{path}: no depth frames")
    if args.outputs:
        write_outputs(result, Path(args.outputs))
    if args.json:
        print(json.dumps(result.to_json()))
    else:
        print_summary(path, result, _truth_rates(path))
        if args.outputs:
            print(f"pipeline outputs written to {args.outputs}")
    return 0

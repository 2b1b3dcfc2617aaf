"""``rig score`` on the command line: score files or a session, write ``<trial>.score.json``, fill the catalog."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.analyze import PipelineConfig
from rig import strict_json
from rig.errors import RigError
from rig.score.chain import ScoreReport, score_recording
from rig.score.metrics import ScoreConfig

SCORE_SUFFIX = ".score.json"


def score_path(recording_path: Path) -> Path:
    """``<trial>.score.json`` beside ``<trial>.mcap``."""
    return recording_path.with_name(recording_path.stem + SCORE_SUFFIX)


def catalog_scores(report: ScoreReport) -> dict[str, Any]:
    """The summary stored in the catalog: one entry per pair, no per-window series."""
    series = {"window_times_s", "lidar_window_bpm", "uwb_window_bpm"}
    data = report.to_json()
    return {"overlap_s": data["overlap_s"], "association": data["association"],
            "pairs": [{k: v for k, v in p.items() if k not in series} for p in data["pairs"]]}


def _targets(target: str, root: str | None) -> tuple[list[Path], Any]:
    """Recording paths for ``target`` (a file, or a session in the archive) and the archive, if any."""
    from rig.archive import Archive, default_root

    archive_root = Path(root) if root else default_root()
    archive = Archive(archive_root) if (archive_root / "catalog.sqlite").exists() else None
    path = Path(target)
    if path.suffix == ".mcap" or path.exists():
        return [path], archive
    if archive is None:
        raise RigError(f"{target}: no such file, and no archive catalog at {archive_root} to look a session up in")
    return [archive.trial_path(t) for t in archive.trials(session=archive.session(target).id)], archive


def run_score(args: argparse.Namespace) -> int:
    """``rig score FILE|SESSION`` (options declared in rig/cli.py): score, write ``<trial>.score.json``,
    store the summary in the catalog when the file is archived, print a table or ``--json``."""
    defaults = ScoreConfig()
    config = ScoreConfig(pipeline=PipelineConfig(truth_masks=args.truth_masks),
                         window_s=args.window or defaults.window_s, hop_s=args.hop or defaults.hop_s)
    paths, archive = _targets(args.target, getattr(args, "root", None))
    reports = []
    for path in paths:
        report = score_recording(path, config)
        data = report.to_json()
        score_path(path).write_text(json.dumps(data, indent=1))
        trial = archive.find_trial(path) if archive is not None else None
        if trial is not None:
            archive.set_scores(trial.id, catalog_scores(report))
        reports.append(data)
        if not args.json:
            _print_report(report, stored=trial is not None)
    if args.json:
        strict_json.emit(reports[0] if len(reports) == 1 else {"reports": reports})
    return 0


def _print_report(report: ScoreReport, stored: bool) -> None:
    from rich.console import Console
    from rich.table import Table

    def num(value: float, digits: int = 2) -> str:
        return "–" if not np.isfinite(value) else f"{value:.{digits}f}"

    # One column per person, one row per metric: stays readable in an 80-column terminal.
    table = Table(title=f"{Path(report.path).name}: LiDAR (MICP) vs UWB, {report.overlap_s:.0f} s in common, "
                        f"association: {report.association}")
    table.add_column("metric")
    for p in report.pairs:
        table.add_column(f"LiDAR {p.lidar_target} ↔ UWB {p.uwb_target}", justify="right")
    rows = [
        ("UWB range, m", lambda p: num(p.uwb_range_m)),
        ("rate LiDAR / UWB, bpm", lambda p: f"{num(p.lidar_rate_bpm)} / {num(p.uwb_rate_bpm)}"),
        ("windowed |error|, bpm", lambda p: num(p.rate_error_bpm, 3)),
        ("windowed relative error, %", lambda p: num(p.relative_error_pct)),
        ("Bland–Altman bias, bpm", lambda p: num(p.bias_bpm, 3)),
        ("95 % limits of agreement, bpm", lambda p: f"{num(p.loa_low_bpm)} … {num(p.loa_high_bpm)}"),
        ("Pearson r of windowed rates", lambda p: num(p.rate_pearson_r, 3)),
        ("waveform r (at lag / at 0)", lambda p: f"{num(p.waveform_r, 3)} / {num(p.waveform_r_zero_lag, 3)}"),
        ("lag (LiDAR later), s", lambda p: num(p.lag_s, 3)),
        ("rate windows", lambda p: str(p.windows)),
    ]
    for label, cell in rows:
        table.add_row(label, *(cell(p) for p in report.pairs))
    console = Console()
    console.print(table)
    for warning in report.warnings:
        console.print(f"warning: {warning}")
    if report.lag_note:
        console.print(f"lag: {report.lag_note}")
    console.print(f"wrote {score_path(Path(report.path))}" + ("; scores stored in the catalog" if stored else ""))

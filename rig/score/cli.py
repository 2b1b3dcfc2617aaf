"""``rig score`` on the command line: score files or a session, write ``<trial>.score.json``, fill the catalog.

A catalogued trial is gated again on what scoring measured (tracking share, RoI size: :mod:`rig.quality`).
For a session, the pooled statistics over its trials leave degraded trials out (and say which, and why)
unless ``--include-degraded``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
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
            "pairs": [{k: v for k, v in p.items() if k not in series} for p in data["pairs"]],
            "tracking": data.get("tracking", [])}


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


@dataclass
class Scored:
    """One scored recording, with its catalog status (None when not archived) and quality reasons."""

    name: str
    data: dict[str, Any]
    status: str | None = None
    reasons: list[str] = field(default_factory=list)


def gate_scored(archive: Any, trial_id: str, path: Path, scores: dict[str, Any]) -> Any:
    """The scoring step's gate on a catalogued trial: its recorded numbers plus tracking and RoI, against the
    ``[quality]`` limits the file was recorded under. Returns the updated trial."""
    from rig import quality as gates
    from rig.recording import read_info

    tracking = gates.tracking_from_scores(scores)
    trial = archive.trial(trial_id)
    if tracking is None:
        return trial
    measured = gates.TrialQuality.from_json(trial.quality)
    measured.tracking = tracking
    limits = gates.limits_from_metadata(read_info(path).metadata)
    return archive.set_quality(trial_id, gates.catalog_json(measured, gates.judge(measured, limits), limits))


def pool(scored: list[Scored], include_degraded: bool = False) -> dict[str, Any]:
    """Pooled statistics over every scored pair's rate windows; degraded trials left out unless asked for.

    Mean |LiDAR − UWB| and relative error over all windows, Bland–Altman bias and 95 % limits of
    agreement, Pearson r of the windowed rates, and which trials were left out and why.
    """
    from rig.score.metrics import bland_altman, pearson

    used = [s for s in scored if include_degraded or s.status != "degraded"]
    excluded = [{"trial": s.name, "reasons": s.reasons} for s in scored if s not in used]
    lidar = np.array([v for s in used for p in s.data["pairs"] for v in p.get("lidar_window_bpm") or []], float)
    uwb = np.array([v for s in used for p in s.data["pairs"] for v in p.get("uwb_window_bpm") or []], float)
    bias, low, high = bland_altman(lidar, uwb)
    error = np.abs(lidar - uwb)
    return {"trials": [s.name for s in used], "pairs": sum(len(s.data["pairs"]) for s in used),
            "windows": int(lidar.size), "include_degraded": include_degraded, "excluded": excluded,
            "mean_abs_error_bpm": float(error.mean()) if lidar.size else None,
            "relative_error_pct": float(np.mean(error / uwb) * 100) if lidar.size else None,
            "bias_bpm": bias, "loa_low_bpm": low, "loa_high_bpm": high, "rate_pearson_r": pearson(lidar, uwb)}


def run_score(args: argparse.Namespace) -> int:
    """``rig score FILE|SESSION`` (options declared in rig/cli.py): score, write ``<trial>.score.json``,
    store the summary in the catalog when the file is archived (and gate it again), print a table or
    ``--json``; for a session, the pooled statistics too (degraded trials left out unless ``--include-degraded``)."""
    defaults = ScoreConfig()
    config = ScoreConfig(pipeline=PipelineConfig(truth_masks=args.truth_masks),
                         window_s=args.window or defaults.window_s, hop_s=args.hop or defaults.hop_s)
    paths, archive = _targets(args.target, getattr(args, "root", None))
    reports, scored = [], []
    for path in paths:
        report = score_recording(path, config)
        data = report.to_json()
        score_path(path).write_text(json.dumps(data, indent=1))
        trial = archive.find_trial(path) if archive is not None else None
        if trial is not None:
            archive.set_scores(trial.id, catalog_scores(report))
            trial = gate_scored(archive, trial.id, path, data)
        reports.append(data)
        scored.append(Scored(trial.name if trial is not None else path.stem, data,
                             trial.status if trial is not None else None,
                             trial.quality_reasons if trial is not None else []))
        if not args.json:
            _print_report(report, stored=trial is not None)
            for reason in scored[-1].reasons:
                print(f"degraded: {reason}")
    include = bool(getattr(args, "include_degraded", False))
    session = not (Path(args.target).suffix == ".mcap" or Path(args.target).exists())
    pooled = pool(scored, include) if session else None
    if args.json:
        out: dict[str, Any] = reports[0] if len(reports) == 1 and not session else {"reports": reports}
        if pooled is not None:
            out["pooled"] = pooled
        strict_json.emit(out)
    elif pooled is not None:
        _print_pooled(pooled)
    return 0


def _print_pooled(pooled: dict[str, Any]) -> None:
    from rig import terminal
    from rich.markup import escape

    def num(value: float | None, digits: int = 2) -> str:
        return "–" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"

    console = terminal.console()
    console.print(f"pooled over {len(pooled['trials'])} trial(s), {pooled['pairs']} pair(s), {pooled['windows']} "
                  f"rate windows: mean |error| {num(pooled['mean_abs_error_bpm'], 3)} bpm, relative "
                  f"{num(pooled['relative_error_pct'])} %, Bland–Altman bias {num(pooled['bias_bpm'], 3)} bpm "
                  f"(95 % limits {num(pooled['loa_low_bpm'])} … {num(pooled['loa_high_bpm'])}), "
                  f"r {num(pooled['rate_pearson_r'], 3)}", highlight=False, soft_wrap=True)
    for item in pooled["excluded"]:
        console.print(f"[red]left out (degraded)[/]: {item['trial']}: {escape('; '.join(item['reasons']))} "
                      "(--include-degraded pools it)", highlight=False, soft_wrap=True)


def _print_report(report: ScoreReport, stored: bool) -> None:
    from rig import terminal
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
    console = terminal.console()
    console.print(table)
    for warning in report.warnings:
        console.print(f"warning: {warning}")
    if report.lag_note:
        console.print(f"lag: {report.lag_note}")
    console.print(f"wrote {score_path(Path(report.path))}" + ("; scores stored in the catalog" if stored else ""))

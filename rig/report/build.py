"""`rig report SESSION`: collect the session's trials, draw the figures, write the page."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import TYPE_CHECKING

from rig.errors import RigError
from rig.report.figures import (bland_altman_plot, fig6_translations, fig8_waveform, fig10_error_by_participant,
                                fig11_error_vs_distance_speed, table1_segmentation)
from rig.report.page import render_html
from rig.report.trials import collect_trial, segmentation_rows

if TYPE_CHECKING:
    from rig.score import ScoreConfig

REPORT_DIR_NAME = "report"
FIGURE_PATTERNS = ("waveform_*.png", "translations_*.png", "fig10_*.png", "fig11_*.png", "bland_altman.png",
                   "table1_*.png")
"""The report's own figures: those a new report does not draw again are removed (nothing else is touched)."""


def remove_stale_figures(folder: Path, keep: set[Path]) -> None:
    """Delete earlier reports' figures that this one did not draw, so the folder matches the page."""
    for pattern in FIGURE_PATTERNS:
        for path in folder.glob(pattern):
            if path not in keep:
                path.unlink()


def build_report(session_id: str, root: str | Path | None = None, output: str | Path | None = None,
                 config: ScoreConfig | None = None, refresh: bool = False) -> Path:
    """Write ``index.html`` and its PNGs for one session; returns the page's path."""
    from rig.archive import Archive, CATALOG_NAME, default_root
    from rig.score import ScoreConfig

    config = config or ScoreConfig()
    archive_root = Path(root) if root is not None else default_root()
    if not (archive_root / CATALOG_NAME).is_file():
        raise RigError(f"session {session_id!r}: no archive catalog at {archive_root / CATALOG_NAME}")
    with Archive(archive_root, create=False) as archive:
        session = archive.session(session_id)
        out = Path(output) if output is not None else archive.session_dir(session) / REPORT_DIR_NAME
        try:
            out.mkdir(parents=True, exist_ok=True)
            (out / ".write-test").touch()
            (out / ".write-test").unlink()
        except OSError as exc:
            raise RigError(f"{out}: cannot write the report there ({exc.strerror or exc}); give -o another folder") from None
        entries = [collect_trial(archive, session, t, config, out / "cache", refresh)
                   for t in archive.trials(session.id)]
    title = f"{session.participant} · {session.protocol} · {session.date}"
    figures: list[tuple[str, Path]] = []
    for e in entries:
        if e.plottable and e.series.pairs:
            figures.append((f"Respiration, LiDAR vs UWB: {e.title()}",
                            fig8_waveform(e, out / f"waveform_{e.trial.name}.png")))
        if e.plottable and e.series.targets:
            figures.append((f"ICP and MICP translations and their difference: {e.title()}",
                            fig6_translations(e, out / f"translations_{e.trial.name}.png")))
    fig10 = fig10_error_by_participant(entries, out / "fig10_error_by_participant.png", title)
    if fig10:
        figures.append(("Fig. 10: rate error and relative error per participant", fig10))
    fig11 = fig11_error_vs_distance_speed(entries, out / "fig11_error_vs_distance_speed.png", title)
    if fig11:
        figures.append(("Fig. 11: rate error against distance and speed", fig11))
    ba = bland_altman_plot(entries, out / "bland_altman.png", title)
    if ba:
        figures.append(("Bland–Altman: LiDAR against UWB windowed rates", ba[0]))
    segmentation = segmentation_rows(entries)
    if segmentation:
        figures.append(("Table I: segmentation of raw and CLAHE depth",
                        table1_segmentation(segmentation, out / "table1_segmentation.png", title)))
    remove_stale_figures(out, {path for _, path in figures})
    page = out / "index.html"
    partial = out / f".index.html.partial-{os.getpid()}"  # a killed report never leaves half a page
    partial.write_text(render_html(session, entries, figures, segmentation, ba[1] if ba else None), encoding="utf-8")
    os.replace(partial, page)
    return page


def run_report(args: argparse.Namespace) -> int:
    """``rig report SESSION`` (options declared in rig/cli.py)."""
    from pipeline.analyze import PipelineConfig
    from rig.score import ScoreConfig

    defaults = ScoreConfig()
    config = ScoreConfig(pipeline=PipelineConfig(truth_masks=args.truth_masks),
                         window_s=args.window or defaults.window_s, hop_s=args.hop or defaults.hop_s)
    page = build_report(args.session, args.root, args.output, config, refresh=args.refresh)
    print(page)
    return 0

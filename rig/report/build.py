"""`rig report SESSION`: collect the session's trials, pool them, draw what they make meaningful, write the folder."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from rig.errors import RigError
from rig.report import figures as draw
from rig.report.data import PlotData
from rig.report.export import report_json, trial_rows, trials_csv
from rig.report.folder import MANIFEST, prepare, write_all
from rig.report.page import Figure, render_html
from rig.report.pooled import Pooled, pool
from rig.report.trials import TrialEntry, collect_trial, natural_key, segmentation_rows

if TYPE_CHECKING:
    from rig.score import ScoreConfig

REPORT_DIR_NAME = "report"
PAGE = "index.html"
PLOTTED_CSV = "plotted.csv"
TRIALS_CSV = "trials.csv"


def draw_figures(entries: list[TrialEntry], pooled: Pooled, segmentation: list[list[str]], session_title: str,
                 data: PlotData) -> list[Figure]:
    """Every figure the session's trials make meaningful, in page order (session first, then per trial)."""
    out: list[Figure] = []
    condition_names = {"speed_m_s": "speed", "distance_m": "distance"}
    for attribute, values in pooled.varied.items():
        name = f"error_vs_{condition_names[attribute]}"
        out.append(Figure(name, "session", f"Rate error of MICP, ICP only and direct RoI against the UWB reference at "
                                           f"each {condition_names[attribute]} the trials took "
                                           f"({len(values)} values); dots are trial pairs, lines their means.",
                          draw.error_vs_condition(pooled, attribute, name, session_title, data)))
    if pooled.people:
        out.append(Figure("error_by_participant", "session",
                          f"Rate error per participant ({len(pooled.people)}), each method against UWB.",
                          draw.error_by_person(pooled, "error_by_participant", session_title, data)))
    if pooled.bland_altman is not None and pooled.bland_altman.windows >= 2:
        ba = pooled.bland_altman
        out.append(Figure("bland_altman", "session",
                          f"Bland–Altman of MICP against UWB over {ba.windows} non-overlapping {ba.window_s:g} s windows.",
                          draw.bland_altman_figure(pooled, "bland_altman", session_title, data)))
    if segmentation:
        out.append(Figure("table1_segmentation", "session", "Table I: segmentation of raw and CLAHE depth.",
                          draw.table1_segmentation(segmentation, session_title)))
    for e in entries:
        if not (e.plottable and e.series.targets):
            continue
        name = f"respiration_{e.trial.name}"
        out.append(Figure(name, e.trial.name, "Each method's band-passed respiration (left axis, mm) against the UWB "
                                              "chest displacement and, in simulations, the true chest motion "
                                              "(right axis, mm), unshifted; the lag is stated per panel.",
                          draw.respiration_figure(e, name, data)))
        name = f"translations_{e.trial.name}"
        out.append(Figure(name, e.trial.name, "ICP and MICP translations along the optical axis with the base's "
                                              "odometry, their residuals after the odometry, and ICP − MICP "
                                              "(the respiration signal) on its own scale.",
                          draw.translations_figure(e, name, data)))
    return out


def build_report(session_id: str, root: str | Path | None = None, output: str | Path | None = None,
                 config: ScoreConfig | None = None, refresh: bool = False, include_degraded: bool = False,
                 force: bool = False) -> Path:
    """Write the page, its PNGs, ``plotted.csv``, ``trials.csv`` and ``report.json`` for one session;
    returns the page's path."""
    from rig.archive import Archive, CATALOG_NAME, default_root
    from rig.score import ScoreConfig

    config = config or ScoreConfig()
    archive_root = Path(root) if root is not None else default_root()
    if not (archive_root / CATALOG_NAME).is_file():
        raise RigError(f"session {session_id!r}: no archive catalog at {archive_root / CATALOG_NAME}")
    with Archive(archive_root, create=False) as archive:
        session = archive.session(session_id)
        out = Path(output) if output is not None else archive.session_dir(session) / REPORT_DIR_NAME
        prepare(out, [PAGE], force)  # before hours of analysis: a folder the report may not write is refused now
        trials = sorted(archive.trials(session.id), key=lambda t: natural_key(t.name))
        entries = [collect_trial(archive, session, t, config, out / "cache", refresh) for t in trials]
    title = f"{session.participant} · {session.protocol} · {session.date}"
    pooled = pool(entries, config.window_s, include_degraded)
    data = PlotData()
    segmentation = segmentation_rows(entries)
    figures = draw_figures(entries, pooled, segmentation, title, data)
    rows = trial_rows(entries, include_degraded)
    files: dict[str, bytes] = {f"{f.name}.png": f.png for f in figures}
    files[PLOTTED_CSV] = data.to_csv().encode()
    files[TRIALS_CSV] = trials_csv(rows).encode()
    names = sorted([*files, MANIFEST, PAGE])
    files[MANIFEST] = report_json(session, entries, pooled, figures, data, rows, config, names).encode()
    files[PAGE] = render_html(session, entries, figures, segmentation, pooled, config).encode()
    own = prepare(out, names, force)
    write_all(out, files, own, PAGE)
    return out / PAGE


def run_report(args: argparse.Namespace) -> int:
    """``rig report SESSION`` (options declared in rig/cli.py)."""
    from pipeline.analyze import PipelineConfig
    from rig.score import ScoreConfig

    defaults = ScoreConfig()
    config = ScoreConfig(pipeline=PipelineConfig(truth_masks=args.truth_masks),
                         window_s=args.window or defaults.window_s, hop_s=args.hop or defaults.hop_s)
    page = build_report(args.session, args.root, args.output, config, refresh=args.refresh,
                        include_degraded=args.include_degraded, force=args.force)
    print(page)
    if args.json:
        from rig import strict_json

        strict_json.emit({"session": args.session, "page": str(page), "folder": str(page.parent),
                          "data": str(page.parent / MANIFEST)})
    return 0

"""`rig report SESSION`: collect the session's trials, pool them, draw what they make meaningful, write the folder."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig.errors import RigError
from rig.report import figures as draw
from rig.report.data import PlotData
from rig.report.export import report_json, trial_rows, trials_csv
from rig.report.folder import MANIFEST, prepare, write_all
from rig.report.page import Figure, render_html
from rig.report.pooled import Pooled, pool
from rig.report.sweep import Sweep, sweep_figure as draw_sweep, sweep_of
from rig.report.trials import TrialEntry, collect_trial, natural_key, segmentation_rows

if TYPE_CHECKING:
    from rig.score import ScoreConfig

REPORT_DIR_NAME = "report"
PAGE = "index.html"
PLOTTED_CSV = "plotted.csv"
TRIALS_CSV = "trials.csv"


def draw_figures(entries: list[TrialEntry], pooled: Pooled, segmentation: list[list[str]], session_title: str,
                 data: PlotData, sweep: Sweep | None = None) -> list[Figure]:
    """Every figure the session's trials make meaningful, in page order (session first, then per trial)."""
    out: list[Figure] = []
    for parameter in sweep.parameters if sweep is not None else []:
        name = f"sweep_{parameter.replace('.', '_')}"
        out.append(Figure(name, "session", f"MICP rate error against {parameter} over the settings rig reanalyze "
                                           f"stored for this session ({len(sweep.settings)} settings): median and "
                                           "25–75 % whiskers over the trials' pairs, one line per speed (left) and "
                                           "per distance (right); pooled over any other swept parameter.",
                          draw_sweep(sweep, parameter, name, session_title, data)))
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


@dataclass
class SettingsShown:
    """Which scores a report shows: the trials' original ones, or a re-analysis's (``rig reanalyze``)."""

    hash: str | None = None
    pipeline_version: str | None = None
    settings: dict[str, Any] | None = None

    def text(self) -> str:
        if self.hash is None:
            return "original scores (rig run / rig score)"
        return f"re-analysis under settings {self.hash} (pipeline {self.pipeline_version or '–'}; rig reanalyze)"

    def to_json(self) -> dict[str, Any]:
        return {"scores": "original" if self.hash is None else "reanalysis", "settings_hash": self.hash,
                "pipeline_version": self.pipeline_version, "settings": self.settings}


def build_report(session_id: str, root: str | Path | None = None, output: str | Path | None = None,
                 config: ScoreConfig | None = None, refresh: bool = False, include_degraded: bool = False,
                 force: bool = False, settings: str | None = None, sweep: bool = False) -> Path:
    """Write the page, its PNGs, ``plotted.csv``, ``trials.csv`` and ``report.json`` for one session;
    returns the page's path. ``settings``: a settings hash (or unique prefix) whose stored re-analysis the
    report shows, its series computed with those settings; ``sweep``: the sweep figures and numbers."""
    from rig.archive import Archive, CATALOG_NAME, default_root
    from rig.score import ScoreConfig

    config = config or ScoreConfig()
    archive_root = Path(root) if root is not None else default_root()
    if not (archive_root / CATALOG_NAME).is_file():
        raise RigError(f"session {session_id!r}: no archive catalog at {archive_root / CATALOG_NAME}")
    with Archive(archive_root, create=False) as archive:
        session = archive.session(session_id)
        shown = SettingsShown()
        if settings is not None:
            from rig.reanalyze.settings import config_from_settings

            shown.hash = archive.resolve_settings(settings, session.id)
            stored = archive.analyses(session=session.id, settings_hash=shown.hash)
            shown.pipeline_version, shown.settings = stored[0].pipeline_version, stored[0].settings
            config = config_from_settings(shown.settings)
        out = Path(output) if output is not None else archive.session_dir(session) / REPORT_DIR_NAME
        prepare(out, [PAGE], force)  # before hours of analysis: a folder the report may not write is refused now
        analyses = archive.analyses(session=session.id) if sweep else []
        if sweep and len({a.settings_hash for a in analyses if a.status == "ok"}) < 2:
            sweep_of(analyses, [])  # the one-line refusal, before the trials are analysed
        trials = sorted(archive.trials(session.id), key=lambda t: natural_key(t.name))
        entries = [collect_trial(archive, session, t, config, out / "cache", refresh, shown.hash) for t in trials]
    title = f"{session.participant} · {session.protocol} · {session.date}"
    pooled = pool(entries, config.window_s, include_degraded)
    data = PlotData()
    segmentation = segmentation_rows(entries)
    swept = sweep_of(analyses, entries) if sweep else None
    figures = draw_figures(entries, pooled, segmentation, title, data, swept)
    rows = trial_rows(entries, include_degraded)
    files: dict[str, bytes] = {f"{f.name}.png": f.png for f in figures}
    files[PLOTTED_CSV] = data.to_csv().encode()
    files[TRIALS_CSV] = trials_csv(rows).encode()
    names = sorted([*files, MANIFEST, PAGE])
    files[MANIFEST] = report_json(session, entries, pooled, figures, data, rows, config, names, shown.to_json(),
                                  swept.to_json() if swept is not None else None).encode()
    files[PAGE] = render_html(session, entries, figures, segmentation, pooled, config, shown.text(), swept).encode()
    own = prepare(out, names, force)
    write_all(out, files, own, PAGE)
    return out / PAGE


def run_report(args: argparse.Namespace) -> int:
    """``rig report SESSION`` (options declared in rig/cli.py)."""
    from pipeline.analyze import PipelineConfig
    from rig.score import ScoreConfig

    defaults = ScoreConfig()
    settings = getattr(args, "settings", None)
    if settings is not None and (args.truth_masks or args.window or args.hop):
        raise RigError("--settings shows a re-analysis with the settings it was made with; --truth-masks, --window "
                       "and --hop are those settings' own")
    config = ScoreConfig(pipeline=PipelineConfig(truth_masks=args.truth_masks),
                         window_s=args.window or defaults.window_s, hop_s=args.hop or defaults.hop_s)
    page = build_report(args.session, args.root, args.output, config, refresh=args.refresh,
                        include_degraded=args.include_degraded, force=args.force, settings=settings,
                        sweep=bool(getattr(args, "sweep", False)))
    print(page)
    if args.json:
        from rig import strict_json

        strict_json.emit({"session": args.session, "page": str(page), "folder": str(page.parent),
                          "data": str(page.parent / MANIFEST)})
    return 0

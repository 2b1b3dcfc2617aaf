"""`rig report SESSION`: one session's results as a self-contained HTML page, its PNGs, CSVs and a JSON.

What is drawn, and from where (docs/report.md):

* per trial, each method's respiration (MICP, and the paper's ICP-only and direct-RoI baselines) in mm
  against the UWB reference and, in simulations, the true chest motion; the ICP / MICP translations
  with the base's odometry and their difference on its own scale. Neither the catalog nor
  ``<trial>.score.json`` keeps these series, so they are computed with the scoring chain's own steps
  and cached in ``<report>/cache/`` under the trial's sha256 and the configuration;
* per session, only what the trials' conditions make meaningful: error against speed or distance
  where the pooled trials take several values, per participant where there are several, a
  Bland–Altman of non-overlapping windows, Table I where trials carry ``segmentation`` scores.

Degraded trials are drawn and marked, and pooled only with ``--include-degraded``; aborted ones are listed.

One job per module: :mod:`~rig.report.references` (odometry and simulator truth from a recording),
:mod:`~rig.report.series` (compute and cache each trial's series), :mod:`~rig.report.trials`
(conditions, status and scores per trial), :mod:`~rig.report.pooled` (what is pooled and which
conditions vary), :mod:`~rig.report.figures` (the PNGs), :mod:`~rig.report.data` (every plotted
number), :mod:`~rig.report.export` (report.json, trials.csv), :mod:`~rig.report.page` (the HTML),
:mod:`~rig.report.folder` (which files are the report's own; atomic writes) and
:mod:`~rig.report.build` (the whole report, ``rig report``).
"""

from __future__ import annotations

from rig.report.build import build_report, run_report
from rig.report.series import TrialSeries, compute_series
from rig.report.trials import TrialEntry, validate_segmentation

__all__ = ["build_report", "run_report", "compute_series", "validate_segmentation", "TrialEntry", "TrialSeries"]

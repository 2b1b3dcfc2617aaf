"""`rig report SESSION`: the paper's figures and tables for one archived session, as PNGs and one HTML page.

What is drawn, and from where:

* per trial, LiDAR against UWB respiration (Fig. 8 and 12) and the ICP / MICP translations along the
  optical axis with their difference (Fig. 6–8). Neither the catalog nor ``<trial>.score.json`` keeps
  these series, so they are computed here with the scoring chain's own steps (:mod:`rig.score`) and
  cached in ``<report>/cache/`` under the trial's sha256 and the configuration: a second report is fast;
* rate error and relative error per participant (Fig. 10) and against speed and distance (Fig. 11),
  from the catalog's scores (computed ones where a trial was never scored);
* a Bland–Altman plot of the windowed LiDAR/UWB rate pairs of all trials (the ``.score.json`` series);
* Table I (segmentation of raw and CLAHE depth) when trial scores carry a ``segmentation`` entry:
  ``{"distance_m": 2, "raw": {"details_lost_pct": …, "environment_pct": …, "rel_err_below_5pct": true},
  "clahe": {…}}``.

Aborted trials, trials without UWB frames and trials the chain cannot analyse are listed in the
summary with their status and why, and left out of the plots that need what they lack.

The package, one job per module: :mod:`~rig.report.series` (compute and cache each trial's series),
:mod:`~rig.report.trials` (conditions and scores per trial), :mod:`~rig.report.figures` (the PNGs),
:mod:`~rig.report.page` (the HTML) and :mod:`~rig.report.build` (the whole report, ``rig report``).
"""

from __future__ import annotations

from rig.report.build import build_report, run_report
from rig.report.series import TrialSeries, compute_series
from rig.report.trials import TrialEntry, validate_segmentation

__all__ = ["build_report", "run_report", "compute_series", "validate_segmentation", "TrialEntry", "TrialSeries"]

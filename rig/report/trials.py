"""What a report says about each trial: its conditions, its status, its scores (catalog first), its Table I entry.

The scores come from the catalog, then ``<trial>.score.json``'s windows, else the computed series
(:mod:`rig.report.series`); aborted or unreadable trials keep an entry with why they are left out.
A ``degraded`` trial (the data-quality gates' verdict) is analysed and drawn, marked as such, and
left out of pooled statistics unless the report is asked to include it.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rig import archive as archive_module
from rig.archive import natural_key  # noqa: F401  (the report sorts with it, as the catalog does)
from rig.errors import RigError
from rig.report.series import TrialSeries, trial_series

if TYPE_CHECKING:
    from rig.archive import Archive, Session, Trial
    from rig.score import ScoreConfig

SEGMENTATION_METHODS = (("raw", "Raw depth"), ("clahe", "CLAHE"))
SEGMENTATION_FIELDS = ("details_lost_pct", "environment_pct", "rel_err_below_5pct")
SPEED_KEYS = ("speed_m_s", "speed")
DISTANCE_KEYS = ("distance_m", "distance")
LEFT_OUT_STATUSES = ("aborted", "recording", "interrupted")
"""Trials whose recording is incomplete by definition: listed, never analysed."""
DEGRADED = "degraded"




@dataclass
class TrialEntry:
    """Everything the report says about one trial."""

    trial: Trial
    participant: str
    protocol: str
    speed_m_s: float | None
    distance_m: float | None
    sensor: str | None
    pairs: list[dict[str, Any]] = field(default_factory=list)
    """Per LiDAR/UWB pair: the scores (catalog first, else computed) and the windowed rates."""
    series: TrialSeries | None = None
    notes: list[str] = field(default_factory=list)
    software: str | None = None
    segmentation: dict[str, Any] | None = None
    conditions: dict[str, Any] = field(default_factory=dict)
    """Session conditions overridden by the trial's, as recorded."""

    @property
    def plottable(self) -> bool:
        """Aborted trials (incomplete by definition) and unanalysed ones stay out of every plot."""
        return self.trial.status not in LEFT_OUT_STATUSES and self.series is not None

    @property
    def degraded(self) -> bool:
        return self.trial.status == DEGRADED

    @property
    def quality(self) -> dict[str, Any] | None:
        """The data-quality gates' measured numbers (absent in archives from before the gates)."""
        value = self.trial.quality
        return value if isinstance(value, dict) and value else None

    @functools.cached_property
    def odometry_offset_s(self) -> float:
        """How much later the odometry is stamped than the depth frames (s; NaN when still or without odometry).
        A least-squares fit the page and the export both show: computed once, after ``series`` is set."""
        from rig.report.references import odometry_offset_s

        if self.series is None or not self.series.targets:
            return float("nan")
        target = self.series.targets[0]
        return odometry_offset_s(target.t_s, target.icp_z_m, self.series.odometry)

    def own_conditions(self, session: dict[str, Any]) -> dict[str, Any]:
        """The trial's conditions that the session's do not already say."""
        return {k: v for k, v in self.trial.conditions.items() if session.get(k) != v}

    def pooled(self, include_degraded: bool) -> bool:
        """Whether this trial counts in the session's pooled statistics and figures."""
        return self.plottable and (include_degraded or not self.degraded)

    def conditions_text(self) -> str:
        parts = []
        if self.speed_m_s is not None:
            parts.append(f"{self.speed_m_s * 100:g} cm/s")
        if self.distance_m is not None:
            parts.append(f"{self.distance_m:g} m")
        if self.sensor:
            parts.append(self.sensor)
        return ", ".join(parts) or "–"

    def title(self) -> str:
        return f"{self.participant} · {self.protocol} · {self.trial.name} ({self.conditions_text()})"

    def pair_label(self, pair: dict[str, Any]) -> str:
        """Participant, with the LiDAR target where a trial has several people (the simulator's
        pseudonym for that target where the recording has truth)."""
        if len(self.pairs) < 2:
            return self.participant
        target = pair.get("lidar_target")
        named = next((t.truth_name for t in (self.series.targets if self.series else [])
                      if t.target == target and t.truth_name), None)
        return named or f"{self.participant}/T{target}"


def _number(conditions: dict[str, Any], keys: tuple[str, ...], trial_id: str) -> float | None:
    """The first of ``keys`` in ``conditions`` as a float; RigError naming the field if it is not a number."""
    for key in keys:
        if key in conditions and conditions[key] is not None:
            value = conditions[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                raise RigError(f"trial {trial_id}: condition {key!r} is {value!r}, expected a number")
            return float(value)
    return None


def trial_conditions(session: Session, trial: Trial) -> dict[str, Any]:
    """Session conditions overridden by the trial's (which come from the recording's ``trial`` metadata)."""
    return {**session.conditions, **trial.conditions}


def _score_file_pairs(recording_path: Path) -> dict[int, dict[str, Any]]:
    """``<trial>.score.json`` pairs by LiDAR target ({} if none or unreadable)."""
    from rig.score import score_path

    path = score_path(recording_path)
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
        return {int(p["lidar_target"]): p for p in data.get("pairs", [])}
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise RigError(f"{path}: not a score file ({exc})") from exc


def merge_pair_scores(stored: dict[str, Any] | None, score_file: dict[int, dict[str, Any]],
                      series: TrialSeries | None, stored_as: str = "catalog") -> list[dict[str, Any]]:
    """One dict per pair: stored summary (catalog, or the re-analysis ``stored_as`` names) over the score
    file's over the computed metrics."""
    computed = {p.lidar_target: {"lidar_target": p.lidar_target, "uwb_target": p.uwb_target, **p.metrics}
                for p in (series.pairs if series else [])}
    catalog = {int(p["lidar_target"]): p for p in (stored or {}).get("pairs", []) if "lidar_target" in p}
    merged = []
    for target in sorted(set(computed) | set(catalog) | set(score_file)):
        pair = {**computed.get(target, {}), **score_file.get(target, {}), **catalog.get(target, {})}
        pair["source"] = stored_as if target in catalog else "score file" if target in score_file else "computed"
        merged.append(pair)
    return merged


def validate_segmentation(value: Any, trial_id: str) -> dict[str, Any]:
    """The ``segmentation`` score entry checked field by field (RigError naming the first bad one)."""
    where = f"trial {trial_id}: scores.segmentation"
    if not isinstance(value, dict):
        raise RigError(f"{where} is {type(value).__name__}, expected an object")
    distance = value.get("distance_m")
    if isinstance(distance, bool) or not isinstance(distance, (int, float)) or not np.isfinite(distance):
        raise RigError(f"{where}.distance_m is {distance!r}, expected a number")
    for method, _ in SEGMENTATION_METHODS:
        entry = value.get(method)
        if not isinstance(entry, dict):
            raise RigError(f"{where}.{method} is {entry!r}, expected an object with {', '.join(SEGMENTATION_FIELDS)}")
        for name in SEGMENTATION_FIELDS[:2]:
            number = entry.get(name)
            if isinstance(number, bool) or not isinstance(number, (int, float)) or not np.isfinite(number):
                raise RigError(f"{where}.{method}.{name} is {number!r}, expected a number (%)")
        if not isinstance(entry.get("rel_err_below_5pct"), bool):
            raise RigError(f"{where}.{method}.rel_err_below_5pct is {entry.get('rel_err_below_5pct')!r}, "
                           "expected true or false")
    return value


def collect_trial(archive: Archive, session: Session, trial: Trial, config: ScoreConfig, cache_dir: Path,
                  refresh: bool, settings_hash: str | None = None) -> TrialEntry:
    """One trial's entry: conditions, series (unless aborted or unreadable) and scores: the trial's original
    ones, or with ``settings_hash`` those ``rig reanalyze`` stored under it (the score file is the original's)."""
    from rig import recording

    conditions = trial_conditions(session, trial)
    listed = conditions.get("participants")
    single = listed[0] if isinstance(listed, list) and len(listed) == 1 else None
    participant = str(conditions.get("participant") or single or session.participant)
    entry = TrialEntry(trial, participant, session.protocol, _number(conditions, SPEED_KEYS, trial.id),
                       _number(conditions, DISTANCE_KEYS, trial.id),
                       str(conditions["sensor"]) if conditions.get("sensor") else None, conditions=conditions)
    scores = trial.scores or {}
    if "segmentation" in scores:
        entry.segmentation = validate_segmentation(scores["segmentation"], trial.id)
    path = archive.trial_path(trial)
    if entry.degraded:
        entry.notes.append("degraded: " + (trial.reason or "the data-quality gates gave no reason"))
    if trial.status in LEFT_OUT_STATUSES:
        entry.notes.append(f"{trial.status}: left out of the plots" + (f" ({trial.reason})" if trial.reason else ""))
    elif not path.is_file() or archive_module.sha256_of(path) != trial.sha256:
        # A file that is not the one catalogued is never analysed as if it were (rig sessions verify says more).
        entry.notes.append("file missing or modified since it was catalogued (sha256 differs): left out of the plots")
    else:
        try:
            entry.software = recording.read_info(path).metadata.get("software", {}).get("lidar_rig")
            entry.series = trial_series(path, trial.sha256, config, cache_dir, refresh)
        except RigError as exc:
            entry.notes.append(f"not analysed: {exc}")
    if entry.series is not None and entry.series.uwb_problem:
        entry.notes.append(f"no UWB comparison: {entry.series.uwb_problem}")
    if entry.series is not None and entry.series.truth_problem:
        entry.notes.append(f"simulator truth not drawn: {entry.series.truth_problem}")
    if settings_hash is None:
        score_file = _score_file_pairs(path) if path.is_file() else {}
        entry.pairs = merge_pair_scores(scores, score_file, entry.series)
        return entry
    analysis = archive.analysis(trial.id, settings_hash)
    if analysis is None:
        entry.notes.append(f"not re-analysed under settings {settings_hash[:12]}: its numbers are computed here")
    elif analysis.status != "ok":
        entry.notes.append(f"re-analysis under settings {settings_hash[:12]} failed: {analysis.error}")
    stored = analysis.scores if analysis is not None and analysis.status == "ok" else None
    entry.pairs = merge_pair_scores(stored, {}, entry.series, stored_as=f"re-analysis {settings_hash[:12]}")
    return entry


def fmt(value: Any, digits: int = 2, unit: str = "") -> str:
    """A number as the page and the figures write it: "–" where there is none."""
    if value is None or isinstance(value, str) or not np.isfinite(value):
        return "–"
    return f"{round(float(value), digits) + 0.0:.{digits}f}{unit}"  # + 0.0: never "-0.00"


def segmentation_rows(entries: list[TrialEntry]) -> list[list[str]]:
    """Table I's rows, by distance: distance, then raw / CLAHE pairs of each metric."""
    rows = []
    for e in sorted((e for e in entries if e.segmentation), key=lambda e: float(e.segmentation["distance_m"])):
        seg = e.segmentation
        row = [f"{seg['distance_m']:g}"]
        for name in SEGMENTATION_FIELDS:
            for method, _ in SEGMENTATION_METHODS:
                value = seg[method][name]
                row.append(("✓" if value else "✗") if isinstance(value, bool) else f"{value:.3f}")
        rows.append(row)
    return rows

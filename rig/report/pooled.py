"""The session's pooled numbers: which conditions vary, each method's error per condition, Bland–Altman.

Only trials that count (:meth:`rig.report.trials.TrialEntry.pooled`: analysed, not aborted, not
``degraded`` unless asked) are pooled. A condition is drawn against only where the pooled trials
take at least two values of it: a speed session gets error against speed and no distance axis,
a distance session the reverse, a session of several people a per-person figure.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rig.report.series import METHODS
from rig.report.trials import TrialEntry


@dataclass
class MethodScore:
    """One method's rate against the UWB reference for one LiDAR/UWB pair of one trial."""

    trial: str
    person: str
    method: str
    speed_m_s: float | None
    distance_m: float | None
    lidar_rate_bpm: float
    uwb_rate_bpm: float
    rate_error_bpm: float
    """Mean |method − UWB| over the scoring's rate windows (bpm)."""
    relative_error_pct: float


@dataclass
class BlandAltman:
    """MICP against UWB over non-overlapping windows of ``window_s``, pooled over the counted trials."""

    window_s: float
    trials: list[str]
    labels: list[str]
    """Per window: the trial (and target) it comes from."""
    lidar_bpm: list[float]
    uwb_bpm: list[float]
    bias_bpm: float
    loa_low_bpm: float
    loa_high_bpm: float

    @property
    def windows(self) -> int:
        return len(self.lidar_bpm)


@dataclass
class Pooled:
    include_degraded: bool
    counted: list[str]
    """Trials pooled, in natural order."""
    left_out: dict[str, str]
    """Trials not pooled and why."""
    scores: list[MethodScore] = field(default_factory=list)
    varied: dict[str, list[float]] = field(default_factory=dict)
    """``speed_m_s``/``distance_m`` → the distinct values the counted trials take (≥ 2 only)."""
    people: list[str] = field(default_factory=list)
    bland_altman: BlandAltman | None = None

    def summary(self) -> dict[str, dict[str, Any]]:
        """Per method: pairs, mean and SD of the rate error, mean relative error."""
        out = {}
        for key, label in METHODS:
            errors = np.array([s.rate_error_bpm for s in self.scores if s.method == key], float)
            relative = np.array([s.relative_error_pct for s in self.scores if s.method == key], float)
            ok = np.isfinite(errors)
            out[key] = {"label": label, "pairs": int(ok.sum()),
                        "mean_rate_error_bpm": float(errors[ok].mean()) if ok.any() else float("nan"),
                        "sd_rate_error_bpm": float(errors[ok].std(ddof=1)) if ok.sum() > 1 else float("nan"),
                        "mean_relative_error_pct": (float(np.nanmean(relative)) if np.isfinite(relative).any()
                                                    else float("nan"))}
        return out


def _finite(value: Any) -> float:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else float("nan")


def method_scores(entry: TrialEntry) -> list[MethodScore]:
    """Every method's score for each of the trial's pairs: MICP as the trial table shows it (catalog
    first), the baselines from the computed comparison (no catalog keeps them)."""
    out = []
    computed = {p.lidar_target: p.methods for p in (entry.series.pairs if entry.series else [])}
    for pair in entry.pairs:
        target = pair.get("lidar_target")
        for key, _ in METHODS:
            metrics = pair if key == "micp" else computed.get(target, {}).get(key)
            if not metrics or not np.isfinite(_finite(metrics.get("rate_error_bpm"))):
                continue
            out.append(MethodScore(entry.trial.name, entry.pair_label(pair), key, entry.speed_m_s, entry.distance_m,
                                   _finite(metrics.get("lidar_rate_bpm")), _finite(metrics.get("uwb_rate_bpm")),
                                   _finite(metrics.get("rate_error_bpm")), _finite(metrics.get("relative_error_pct"))))
    return out


def pool(entries: list[TrialEntry], window_s: float, include_degraded: bool = False) -> Pooled:
    """The pooled numbers of ``entries`` (already in natural order)."""
    from rig.score import bland_altman

    scores = {e.trial.name: method_scores(e) for e in entries if e.pooled(include_degraded)}
    counted = [e for e in entries if any(s.method == "micp" for s in scores.get(e.trial.name, []))]
    left_out = {}
    for e in entries:
        if e in counted:
            continue
        if e.plottable and e.degraded and not include_degraded:
            left_out[e.trial.name] = "degraded (--include-degraded pools it)"
        elif e.plottable:
            left_out[e.trial.name] = "no UWB comparison"
        else:
            left_out[e.trial.name] = e.trial.status if e.trial.status != "complete" else "not analysed"
    result = Pooled(include_degraded, [e.trial.name for e in counted], left_out)
    for e in counted:
        result.scores += scores[e.trial.name]
    for attribute in ("speed_m_s", "distance_m"):
        values = sorted({getattr(e, attribute) for e in counted if getattr(e, attribute) is not None})
        if len(values) >= 2:
            result.varied[attribute] = values
    people = sorted({s.person for s in result.scores if s.method == "micp"})
    result.people = people if len(people) >= 2 else []
    labels, lidar, uwb = [], [], []
    for e in counted:
        for p in e.series.pairs if e.series else []:
            label = e.trial.name + (f"/T{p.lidar_target}" if len(e.series.pairs) > 1 else "")
            blocks = p.blocks or {}
            labels += [label] * len(blocks.get("lidar_bpm", []))
            lidar += blocks.get("lidar_bpm", [])
            uwb += blocks.get("uwb_bpm", [])
    if lidar:
        bias, low, high = bland_altman(np.asarray(lidar), np.asarray(uwb))
        result.bland_altman = BlandAltman(window_s, sorted(set(labels), key=labels.index), labels, lidar, uwb,
                                          bias, low, high)
    return result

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
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import html
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rig.errors import RigError

if TYPE_CHECKING:
    from rig.archive import Archive, Session, Trial
    from rig.score import ScoreConfig

# The pipeline, the scoring chain and matplotlib are imported where they are used, so that
# `rig --help` stays fast.

log = logging.getLogger(__name__)

CACHE_VERSION = 1
"""Bump when what the cache holds changes: older entries are then recomputed."""
REPORT_DIR_NAME = "report"
FIGURE_PATTERNS = ("waveform_*.png", "translations_*.png", "fig10_*.png", "fig11_*.png", "bland_altman.png",
                   "table1_*.png")
"""The report's own figures: those a new report does not draw again are removed (nothing else is touched)."""
SEGMENTATION_METHODS = (("raw", "Raw depth"), ("clahe", "CLAHE"))
SEGMENTATION_FIELDS = ("details_lost_pct", "environment_pct", "rel_err_below_5pct")
SPEED_KEYS = ("speed_m_s", "speed")
DISTANCE_KEYS = ("distance_m", "distance")
DPI = 110


# -- what the report is made of -------------------------------------------------------------------
@dataclass
class TargetSeries:
    """One LiDAR target's registration over time (Fig. 6–8)."""

    target: int
    t_s: np.ndarray
    icp_z_m: np.ndarray
    micp_z_m: np.ndarray
    respiration_t_s: np.ndarray
    respiration_m: np.ndarray
    """Band-passed y(t) = ICP − MICP (eq. 4, signed) on the pipeline's uniform grid."""


@dataclass
class PairSeries:
    """One LiDAR target against its radar reflector on their common grid (Fig. 8, 12)."""

    lidar_target: int
    uwb_target: int
    grid_t_s: np.ndarray
    lidar_m: np.ndarray
    uwb_m: np.ndarray
    metrics: dict[str, Any]
    """:func:`rig.score.compare_pair`'s output, windowed rates included."""


@dataclass
class TrialSeries:
    targets: list[TargetSeries]
    pairs: list[PairSeries]
    uwb_problem: str | None = None
    """Why there are no pairs (no UWB frames, too short an overlap), None when there are."""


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

    @property
    def plottable(self) -> bool:
        """Aborted trials (incomplete by definition) and unanalysed ones stay out of every plot."""
        return self.trial.status != "aborted" and self.series is not None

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
        """Participant, with the LiDAR target where a trial has several people."""
        return self.participant if len(self.pairs) < 2 else f"{self.participant}/T{pair['lidar_target']}"


# -- 1. conditions ---------------------------------------------------------------------------------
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


# -- 2. the series: computed with the scoring chain's steps, cached --------------------------------
def compute_series(path: Path, config: ScoreConfig) -> TrialSeries:
    """Pipeline translations of every target and, where the file has UWB, each pair on its common grid.

    The matching is :func:`rig.score.match_respiration`, as for the scores; this keeps the series
    that the score files drop. A file without usable UWB still gets its translations.
    """
    from rig import score

    lidar, first = score.analyze_lidar(path, config.pipeline)
    targets = [TargetSeries(t.id, np.asarray(t.t_s, float), t.icp_translation[:, 2].astype(float),
                            t.micp_translation[:, 2].astype(float), np.asarray(t.micp.t_s, float),
                            np.asarray(t.micp.signal_m, float)) for t in lidar.targets]
    try:
        matched = score.match_respiration(path, config, lidar=(lidar, first))
    except RigError as exc:  # no UWB, no overlap, no person: the translations are still worth a plot
        return TrialSeries(targets, [], str(exc).removeprefix(f"{path}: "))
    pairs = []
    for li, ui in matched.pairs:
        estimate, reflector = lidar.targets[li].micp, matched.radar[ui]
        grid = score.common_grid(estimate.t_s, reflector.times_s, config.grid_hz)
        metrics = score.compare_pair(estimate.t_s, estimate.signal_m, reflector.times_s, reflector.displacement_m,
                                     config)
        pairs.append(PairSeries(li, ui, grid, np.interp(grid, estimate.t_s, estimate.signal_m),
                                np.interp(grid, reflector.times_s, reflector.displacement_m),
                                metrics | {"uwb_range_m": reflector.selected_range_m}))
    return TrialSeries(targets, pairs)


def cache_key(sha256: str, config: ScoreConfig) -> str:
    """Changes with the recording's bytes and with any setting of the chain (dataclass reprs are stable)."""
    return hashlib.sha256(f"{CACHE_VERSION}|{sha256}|{config!r}".encode()).hexdigest()


def save_series(path: Path, key: str, series: TrialSeries) -> None:
    """One ``.npz``: arrays by name, the rest as a JSON string under ``meta``."""
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {"key": key, "uwb_problem": series.uwb_problem, "targets": [], "pairs": []}
    for k, t in enumerate(series.targets):
        meta["targets"].append(t.target)
        for name in ("t_s", "icp_z_m", "micp_z_m", "respiration_t_s", "respiration_m"):
            arrays[f"target{k}_{name}"] = getattr(t, name)
    for k, p in enumerate(series.pairs):
        meta["pairs"].append({"lidar_target": p.lidar_target, "uwb_target": p.uwb_target, "metrics": p.metrics})
        for name in ("grid_t_s", "lidar_m", "uwb_m"):
            arrays[f"pair{k}_{name}"] = getattr(p, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".tmp.npz")
    np.savez_compressed(temporary, meta=np.array(json.dumps(meta)), **arrays)
    temporary.replace(path)


def load_series(path: Path, key: str) -> TrialSeries | None:
    """The cached series if ``path`` holds them for ``key``; None if absent, stale or unreadable."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("key") != key:
                return None
            targets = [TargetSeries(target, *(data[f"target{k}_{n}"] for n in
                                              ("t_s", "icp_z_m", "micp_z_m", "respiration_t_s", "respiration_m")))
                       for k, target in enumerate(meta["targets"])]
            pairs = [PairSeries(p["lidar_target"], p["uwb_target"],
                                *(data[f"pair{k}_{n}"] for n in ("grid_t_s", "lidar_m", "uwb_m")), p["metrics"])
                     for k, p in enumerate(meta["pairs"])]
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        log.warning("%s: unreadable report cache (%s); recomputing", path, exc)
        return None
    return TrialSeries(targets, pairs, meta.get("uwb_problem"))


def trial_series(path: Path, sha256: str, config: ScoreConfig, cache_dir: Path, refresh: bool = False) -> TrialSeries:
    """The series from the cache, or computed and cached."""
    key = cache_key(sha256, config)
    cached = cache_dir / f"{path.stem}.npz"
    if not refresh:
        found = load_series(cached, key)
        if found is not None:
            return found
    series = compute_series(path, config)
    save_series(cached, key, series)
    return series


# -- 3. scores: catalog first, then .score.json's windows, else computed ---------------------------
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
                      series: TrialSeries | None) -> list[dict[str, Any]]:
    """One dict per pair: stored summary (catalog) over the score file's over the computed metrics."""
    computed = {p.lidar_target: {"lidar_target": p.lidar_target, "uwb_target": p.uwb_target, **p.metrics}
                for p in (series.pairs if series else [])}
    catalog = {int(p["lidar_target"]): p for p in (stored or {}).get("pairs", []) if "lidar_target" in p}
    merged = []
    for target in sorted(set(computed) | set(catalog) | set(score_file)):
        pair = {**computed.get(target, {}), **score_file.get(target, {}), **catalog.get(target, {})}
        pair["source"] = "catalog" if target in catalog else "score file" if target in score_file else "computed"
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


# -- 4. collecting the session ---------------------------------------------------------------------
def collect_trial(archive: Archive, session: Session, trial: Trial, config: ScoreConfig, cache_dir: Path,
                  refresh: bool) -> TrialEntry:
    """One trial's entry: conditions, series (unless aborted or unreadable) and scores."""
    from rig import recording

    conditions = trial_conditions(session, trial)
    listed = conditions.get("participants")
    single = listed[0] if isinstance(listed, list) and len(listed) == 1 else None
    participant = str(conditions.get("participant") or single or session.participant)
    entry = TrialEntry(trial, participant, session.protocol, _number(conditions, SPEED_KEYS, trial.id),
                       _number(conditions, DISTANCE_KEYS, trial.id),
                       str(conditions["sensor"]) if conditions.get("sensor") else None)
    scores = trial.scores or {}
    if "segmentation" in scores:
        entry.segmentation = validate_segmentation(scores["segmentation"], trial.id)
    path = archive.trial_path(trial)
    if trial.status == "aborted":
        entry.notes.append("aborted: left out of the plots")
    else:
        try:
            entry.software = recording.read_info(path).metadata.get("software", {}).get("lidar_rig")
            entry.series = trial_series(path, trial.sha256, config, cache_dir, refresh)
        except RigError as exc:
            entry.notes.append(f"not analysed: {exc}")
    if entry.series is not None and entry.series.uwb_problem:
        entry.notes.append(f"no UWB comparison: {entry.series.uwb_problem}")
    score_file = _score_file_pairs(path) if path.is_file() else {}
    entry.pairs = merge_pair_scores(scores, score_file, entry.series)
    return entry


# -- 5. figures ------------------------------------------------------------------------------------
def _figure(width_in: float, height_in: float) -> Any:
    """A figure on the Agg canvas, without pyplot's global state (safe in any process or thread)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _normalised(x: np.ndarray) -> np.ndarray:
    spread = float(np.std(x))
    return (x - np.mean(x)) / spread if spread > 0 else x - np.mean(x)


def _fmt(value: Any, digits: int = 2, unit: str = "") -> str:
    if value is None or isinstance(value, str) or not np.isfinite(value):
        return "–"
    return f"{value:.{digits}f}{unit}"


def plot_waveforms(entry: TrialEntry, path: Path) -> Path:
    """Fig. 8/12: both band-passed signals normalised, the LiDAR shifted by the measured lag."""
    assert entry.series is not None and entry.series.pairs
    pairs = entry.series.pairs
    fig = _figure(10, 2.8 * len(pairs) + 0.6)
    axes = fig.subplots(len(pairs), 1, squeeze=False)[:, 0]
    for ax, pair in zip(axes, pairs):
        scores = next((p for p in entry.pairs if p.get("lidar_target") == pair.lidar_target), pair.metrics)
        lag = pair.metrics.get("lag_s")
        lag = float(lag) if lag is not None and np.isfinite(lag) else 0.0
        ax.plot(pair.grid_t_s, _normalised(pair.uwb_m), color="tab:gray", lw=1.6,
                label=f"UWB reference, {_fmt(scores.get('uwb_rate_bpm'))} bpm")
        ax.plot(pair.grid_t_s - lag, _normalised(pair.lidar_m), color="tab:blue", lw=1.2,
                label=f"LiDAR (MICP), {_fmt(scores.get('lidar_rate_bpm'))} bpm, shifted {-lag:+.2f} s")
        ax.set_ylabel("normalised amplitude (z-score)")
        ax.set_title(f"LiDAR target {pair.lidar_target} ↔ UWB reflector {pair.uwb_target} at "
                     f"{_fmt(pair.metrics.get('uwb_range_m'))} m: waveform r = {_fmt(scores.get('waveform_r'), 3)}, "
                     f"lag {_fmt(scores.get('lag_s'), 2)} s", fontsize=9)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time since the first depth frame (s)")
    fig.suptitle(f"Respiration, LiDAR vs UWB — {entry.title()}", fontsize=11)
    fig.savefig(path)
    return path


def plot_translations(entry: TrialEntry, path: Path) -> Path:
    """Fig. 6–8: oo' along z from ICP and MICP (mm) and their difference, per target."""
    assert entry.series is not None and entry.series.targets
    targets = entry.series.targets
    fig = _figure(10, 4.6 * len(targets) + 0.4)
    axes = fig.subplots(2 * len(targets), 1, squeeze=False)[:, 0]
    for k, target in enumerate(targets):
        top, bottom = axes[2 * k], axes[2 * k + 1]
        top.plot(target.t_s, target.icp_z_m * 1e3, color="tab:orange", lw=1.3, label="ICP oo'·z")
        top.plot(target.t_s, target.micp_z_m * 1e3, color="tab:green", lw=1.0, ls="--", label="MICP oo'·z (RoI weight 0.2)")
        top.set_ylabel("translation z (mm)")
        top.set_title(f"target {target.target}: ICP and MICP translation along the optical axis", fontsize=9)
        top.legend(loc="upper right", fontsize=8)
        top.grid(alpha=0.3)
        bottom.plot(target.t_s, (target.icp_z_m - target.micp_z_m) * 1e3, color="tab:purple", lw=0.9, alpha=0.6,
                    label="ICP − MICP, raw")
        bottom.plot(target.respiration_t_s, target.respiration_m * 1e3, color="black", lw=1.3,
                    label="ICP − MICP, band-passed y(t)")
        bottom.set_ylabel("difference (mm)")
        bottom.set_title(f"target {target.target}: respiration y(t) (eq. 4, signed)", fontsize=9)
        bottom.legend(loc="upper right", fontsize=8)
        bottom.grid(alpha=0.3)
    axes[-1].set_xlabel("time since the first depth frame (s)")
    fig.suptitle(f"Device motion elimination — {entry.title()}", fontsize=11)
    fig.savefig(path)
    return path


def _scored_pairs(entries: list[TrialEntry]) -> list[tuple[TrialEntry, dict[str, Any]]]:
    """(entry, pair) with a finite rate error, from plottable trials only."""
    return [(e, p) for e in entries if e.plottable for p in e.pairs
            if p.get("rate_error_bpm") is not None and np.isfinite(p["rate_error_bpm"])]


def plot_errors_by_participant(entries: list[TrialEntry], path: Path, session_title: str) -> Path | None:
    """Fig. 10: mean rate error and relative error per participant (bars per LiDAR sensor, SD whiskers)."""
    pairs = _scored_pairs(entries)
    if not pairs:
        return None
    people = sorted({e.pair_label(p) for e, p in pairs})
    sensors = sorted({e.sensor or "LiDAR" for e, _ in pairs})
    fig = _figure(max(6.5, 1.3 * len(people) * len(sensors) + 3), 4.5)
    axes = fig.subplots(1, 2)
    metrics = (("rate_error_bpm", "respiration rate error (bpm), mean ± SD", "(a) rate error, LiDAR vs UWB"),
               ("relative_error_pct", "relative error (%), mean ± SD", "(b) relative error, LiDAR vs UWB"))
    width = 0.8 / len(sensors)
    x = np.arange(len(people))
    for ax, (key, ylabel, title) in zip(axes, metrics):
        for s, sensor in enumerate(sensors):
            values = [[p[key] for e, p in pairs if e.pair_label(p) == person and (e.sensor or "LiDAR") == sensor
                       and p.get(key) is not None] for person in people]
            means = [float(np.mean(v)) if v else np.nan for v in values]
            spread = [float(np.std(v)) if len(v) > 1 else 0.0 for v in values]
            bars = ax.bar(x + (s - (len(sensors) - 1) / 2) * width, means, width, yerr=spread, capsize=3,
                          label=f"{sensor} (n = {sum(len(v) for v in values)} trial pairs)")
            ax.bar_label(bars, labels=[_fmt(m, 2) for m in means], label_type="center", fontsize=8, color="white")
        if key == "relative_error_pct":
            ax.axhline(5.0, color="tab:red", ls=":", lw=1, label="5 % (paper's bound)")
        ax.set_xticks(x, people)
        ax.set_xlabel("participant")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    # One legend below both panels: inside, it hides the bars.
    fig.legend(*axes[1].get_legend_handles_labels(), loc="outside lower center", ncols=len(sensors) + 1, fontsize=8)
    fig.suptitle(f"Overall performance — {session_title}", fontsize=11)
    fig.savefig(path)
    return path


def plot_error_vs_conditions(entries: list[TrialEntry], path: Path, session_title: str) -> Path | None:
    """Fig. 11: rate error against distance (a) and speed (b); one line per participant."""
    pairs = _scored_pairs(entries)
    if not pairs:
        return None
    fig = _figure(11, 4.2)
    axes = fig.subplots(1, 2)
    panels = (("distance_m", 1.0, "distance to the participant (m)", "(a) distance"),
              ("speed_m_s", 100.0, "device speed (cm/s)", "(b) speed"))
    for ax, (attribute, scale, xlabel, title) in zip(axes, panels):
        drawn = False
        for person in sorted({e.pair_label(p) for e, p in pairs}):
            by_x: dict[float, list[float]] = {}
            for e, p in pairs:
                value = getattr(e, attribute)
                if e.pair_label(p) == person and value is not None:
                    by_x.setdefault(value * scale, []).append(p["rate_error_bpm"])
            if by_x:
                xs = sorted(by_x)
                ax.plot(xs, [np.mean(by_x[v]) for v in xs], marker="o", label=person)
                drawn = True
        if not drawn:
            ax.text(0.5, 0.5, f"no trial records its {attribute}", ha="center", va="center", transform=ax.transAxes)
        else:
            ax.legend(title="participant", fontsize=8)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("respiration rate error (bpm)")
        ax.set_title(title, fontsize=10)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Impact of distance and speed — {session_title}", fontsize=11)
    fig.savefig(path)
    return path


def bland_altman_points(entries: list[TrialEntry]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(trial label, LiDAR bpm, UWB bpm) of every plottable pair's rate windows."""
    out = []
    for e in entries:
        if not e.plottable:
            continue
        for p in e.pairs:
            lidar = np.asarray([np.nan if v is None else v for v in p.get("lidar_window_bpm") or []], float)
            uwb = np.asarray([np.nan if v is None else v for v in p.get("uwb_window_bpm") or []], float)
            if lidar.size and lidar.size == uwb.size:
                ok = np.isfinite(lidar) & np.isfinite(uwb)
                if ok.any():
                    label = e.trial.name + (f"/T{p['lidar_target']}" if len(e.pairs) > 1 else "")
                    out.append((label, lidar[ok], uwb[ok]))
    return out


def plot_bland_altman(entries: list[TrialEntry], path: Path, session_title: str) -> tuple[Path, dict[str, float]] | None:
    """Difference against mean of the windowed rate pairs of all trials, bias and 95 % limits drawn."""
    from rig.score import bland_altman

    points = bland_altman_points(entries)
    if not points:
        return None
    lidar = np.concatenate([p[1] for p in points])
    uwb = np.concatenate([p[2] for p in points])
    bias, low, high = bland_altman(lidar, uwb)
    fig = _figure(7.5, 5)
    ax = fig.subplots()
    for label, l_bpm, u_bpm in points:
        ax.scatter((l_bpm + u_bpm) / 2, l_bpm - u_bpm, s=22, alpha=0.8, label=f"{label} ({l_bpm.size} windows)")
    ax.axhline(bias, color="black", lw=1.2, label=f"bias {bias:+.3f} bpm")
    if np.isfinite(low):
        for level, name in ((low, "−1.96 SD"), (high, "+1.96 SD")):
            ax.axhline(level, color="tab:red", ls="--", lw=1, label=f"{name}: {level:+.3f} bpm")
    ax.axhline(0, color="tab:gray", lw=0.6)
    ax.set_xlabel("mean of LiDAR and UWB rate (bpm)")
    ax.set_ylabel("LiDAR − UWB rate (bpm)")
    ax.set_title(f"Bland–Altman, {lidar.size} rate windows — {session_title}", fontsize=10)
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.savefig(path)
    return path, {"bias_bpm": bias, "loa_low_bpm": low, "loa_high_bpm": high, "windows": int(lidar.size)}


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


SEGMENTATION_HEADER = ["Distance (m)", "Details Lost (%) raw", "Details Lost (%) CLAHE", "Environment (%) raw",
                       "Environment (%) CLAHE", "Rel. error < 5 % raw", "Rel. error < 5 % CLAHE"]


def plot_segmentation_table(rows: list[list[str]], path: Path, session_title: str) -> Path:
    """Table I as an image (the same cells as the HTML table)."""
    fig = _figure(10, 0.4 * len(rows) + 1.1)
    ax = fig.subplots()
    ax.axis("off")
    header = [h.replace(" raw", "\nraw").replace(" CLAHE", "\nCLAHE") for h in SEGMENTATION_HEADER]
    # DejaVu Sans (matplotlib's default) has ✓ and ✗.
    table = ax.table(cellText=rows, colLabels=header, loc="center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    table.scale(1, 1.6)
    for (row, _col), cell in table.get_celld().items():
        if row == 0:
            cell.set_facecolor("#e8e8e8")
            cell.set_height(cell.get_height() * 1.6)
    ax.set_title(f"Table I: segmentation of raw and CLAHE-enhanced depth — {session_title}", fontsize=10)
    fig.savefig(path)
    return path


# -- 6. the page -----------------------------------------------------------------------------------
_CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:0.9em}th,td{border:1px solid #bbb;padding:4px 8px;text-align:right}
th{background:#eee}td.text{text-align:left}img{max-width:100%;border:1px solid #ddd;margin:0.5em 0}
dl{display:grid;grid-template-columns:max-content auto;gap:2px 1em}dt{font-weight:bold}.note{color:#a40}"""


def _summary_rows(entries: list[TrialEntry]) -> list[str]:
    """One row per pair (or per trial without pairs)."""
    rows = []
    for e in entries:
        notes = "; ".join(e.notes)
        pairs = e.pairs or [{}]
        for p in pairs:
            target = "–" if "lidar_target" not in p else f"T{p['lidar_target']}↔U{p.get('uwb_target', '?')}"
            cells = [(e.trial.name, "text"), (e.conditions_text(), "text"), (target, "text"),
                     (_fmt(p.get("lidar_rate_bpm")), ""), (_fmt(p.get("uwb_rate_bpm")), ""),
                     (_fmt(p.get("rate_error_bpm"), 3), ""), (_fmt(p.get("relative_error_pct")), ""),
                     (_fmt(p.get("rate_pearson_r"), 3), ""), (_fmt(p.get("waveform_r"), 3), ""),
                     (_fmt(p.get("lag_s"), 2), ""), (e.trial.status, "text"),
                     (p.get("source", "–"), "text"), (notes, "text note")]
            rows.append("<tr>" + "".join(f'<td class="{c}">{html.escape(str(v))}</td>' if c else
                                         f"<td>{html.escape(str(v))}</td>" for v, c in cells) + "</tr>")
    return rows


def render_html(session: Session, entries: list[TrialEntry], figures: list[tuple[str, Path]],
                segmentation: list[list[str]], bland_altman_stats: dict[str, float] | None) -> str:
    from rig.version import software_version

    streams = sorted({d for e in entries for d in e.trial.devices})
    recorded_with = sorted({e.software for e in entries if e.software})
    header = [("Participant", session.participant), ("Protocol", session.protocol), ("Date", session.date),
              ("Session", session.id), ("Devices", ", ".join(session.devices) or "–"), ("Streams recorded", ", ".join(streams) or "–"),
              ("Conditions", json.dumps(session.conditions) if session.conditions else "–"),
              ("Recorded with", ", ".join(f"lidar-rig {v}" for v in recorded_with) or "–"),
              ("Report by", f"lidar-rig {software_version()}, "
                            f"{dt.datetime.now(dt.timezone.utc).isoformat(timespec='seconds')}")]
    if session.notes:
        header.append(("Notes", session.notes))
    parts = [f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{html.escape(session.id)}</title>"
             f"<style>{_CSS}</style></head><body>",
             f"<h1>Session {html.escape(session.id)}</h1><dl>",
             *(f"<dt>{html.escape(k)}</dt><dd>{html.escape(str(v))}</dd>" for k, v in header), "</dl>",
             "<h2>Trials</h2><table><tr><th>trial</th><th>conditions</th><th>pair</th><th>LiDAR rate (bpm)</th>"
             "<th>UWB rate (bpm)</th><th>|error| (bpm)</th><th>rel. error (%)</th><th>r (rates)</th>"
             "<th>r (waveform)</th><th>lag (s)</th><th>status</th><th>scores from</th><th>notes</th></tr>",
             *_summary_rows(entries), "</table>"]
    if bland_altman_stats:
        s = bland_altman_stats
        parts.append(f"<p>Bland–Altman over {s['windows']} rate windows: bias {_fmt(s['bias_bpm'], 3)} bpm, "
                     f"95 % limits {_fmt(s['loa_low_bpm'], 3)} … {_fmt(s['loa_high_bpm'], 3)} bpm.</p>")
    if segmentation:
        parts.append("<h2>Table I: segmentation, raw vs CLAHE depth</h2><table><tr><th rowspan=2>Distance (m)</th>"
                     "<th colspan=2>Details Lost (%)</th><th colspan=2>Environment (%)</th>"
                     "<th colspan=2>Rel. error &lt; 5 %</th></tr><tr>" + "<th>Raw</th><th>CLAHE</th>" * 3 + "</tr>")
        parts += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in segmentation]
        parts.append("</table>")
    parts.append("<h2>Figures</h2>")
    for caption, path in figures:
        name = html.escape(path.name)
        parts.append(f'<figure><a href="{name}"><img src="{name}" alt="{html.escape(caption)}"></a>'
                     f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts)


# -- 7. the whole report ---------------------------------------------------------------------------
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
    with Archive(archive_root) as archive:
        session = archive.session(session_id)
        out = Path(output) if output is not None else archive.session_dir(session) / REPORT_DIR_NAME
        out.mkdir(parents=True, exist_ok=True)
        entries = [collect_trial(archive, session, t, config, out / "cache", refresh)
                   for t in archive.trials(session.id)]
    title = f"{session.participant} · {session.protocol} · {session.date}"
    figures: list[tuple[str, Path]] = []
    for e in entries:
        if e.plottable and e.series.pairs:
            figures.append((f"Respiration, LiDAR vs UWB: {e.title()}",
                            plot_waveforms(e, out / f"waveform_{e.trial.name}.png")))
        if e.plottable and e.series.targets:
            figures.append((f"ICP and MICP translations and their difference: {e.title()}",
                            plot_translations(e, out / f"translations_{e.trial.name}.png")))
    fig10 = plot_errors_by_participant(entries, out / "fig10_error_by_participant.png", title)
    if fig10:
        figures.append(("Fig. 10: rate error and relative error per participant", fig10))
    fig11 = plot_error_vs_conditions(entries, out / "fig11_error_vs_distance_speed.png", title)
    if fig11:
        figures.append(("Fig. 11: rate error against distance and speed", fig11))
    ba = plot_bland_altman(entries, out / "bland_altman.png", title)
    if ba:
        figures.append(("Bland–Altman: LiDAR against UWB windowed rates", ba[0]))
    segmentation = segmentation_rows(entries)
    if segmentation:
        figures.append(("Table I: segmentation of raw and CLAHE depth",
                        plot_segmentation_table(segmentation, out / "table1_segmentation.png", title)))
    remove_stale_figures(out, {path for _, path in figures})
    page = out / "index.html"
    page.write_text(render_html(session, entries, figures, segmentation, ba[1] if ba else None), encoding="utf-8")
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


__all__ = ["build_report", "run_report", "compute_series", "validate_segmentation", "TrialEntry", "TrialSeries"]

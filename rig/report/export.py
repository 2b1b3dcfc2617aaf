"""The report's numbers as files: ``report.json`` (everything, strict JSON) and ``trials.csv`` (one row per
trial, pair and method), so that a reader can check or re-pool what the page shows without scraping it."""

from __future__ import annotations

import csv
import datetime as dt
import io
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

from rig import strict_json
from rig.report.data import PlotData
from rig.report.folder import GENERATOR
from rig.report.pooled import Pooled
from rig.report.series import METHODS
from rig.report.trials import TrialEntry

if TYPE_CHECKING:
    from rig.archive import Session
    from rig.report.page import Figure
    from rig.score import ScoreConfig

TRIAL_COLUMNS = ("trial", "status", "pooled", "speed_m_s", "distance_m", "lidar_target", "uwb_target", "person",
                 "method", "rate_bpm", "uwb_rate_bpm", "truth_rate_bpm", "rate_error_bpm", "relative_error_pct",
                 "waveform_r", "lag_s", "lidar_lag_vs_truth_s", "uwb_lag_vs_truth_s", "source")
PAIR_NUMBERS = ("lidar_rate_bpm", "uwb_rate_bpm", "rate_error_bpm", "relative_error_pct", "waveform_r", "lag_s",
                "windows", "uwb_range_m")


def _number(value: Any) -> Any:
    return value if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _truth_lags(target: Any, pair: Any) -> dict[str, Any]:
    """MICP's and UWB's lag against the simulator's true chest motion (s), None without truth."""
    from rig.report.references import lag_s

    if target is None or not target.truth_m.size:
        return {"lidar_lag_vs_truth_s": None, "uwb_lag_vs_truth_s": None}
    t, y = target.signals["micp"]
    return {"lidar_lag_vs_truth_s": lag_s(t, y, target.truth_t_s, target.truth_m),
            "uwb_lag_vs_truth_s": (lag_s(pair.grid_t_s, pair.uwb_m, target.truth_t_s, target.truth_m)
                                   if pair is not None else None)}


def trial_rows(entries: list[TrialEntry], include_degraded: bool) -> list[dict[str, Any]]:
    """One row per trial, pair and method (a trial without pairs gets one row with its status)."""
    rows = []
    for e in entries:
        base = {"trial": e.trial.name, "status": e.trial.status, "pooled": e.pooled(include_degraded),
                "speed_m_s": e.speed_m_s, "distance_m": e.distance_m}
        if not e.pairs:
            rows.append({**{c: None for c in TRIAL_COLUMNS}, **base})
            continue
        computed = {p.lidar_target: p.methods for p in (e.series.pairs if e.series else [])}
        for pair in e.pairs:
            target = pair.get("lidar_target")
            own = next((t for t in (e.series.targets if e.series else []) if t.target == target), None)
            truth = own.truth_rate_bpm if own is not None else None
            series = next((p for p in (e.series.pairs if e.series else []) if p.lidar_target == target), None)
            truth_lags = _truth_lags(own, series)
            for key, _ in METHODS:
                m = pair if key == "micp" else computed.get(target, {}).get(key, {})
                rows.append({**base, "lidar_target": target, "uwb_target": pair.get("uwb_target"),
                             "person": e.pair_label(pair), "method": key, "rate_bpm": _number(m.get("lidar_rate_bpm")),
                             "uwb_rate_bpm": _number(pair.get("uwb_rate_bpm")), "truth_rate_bpm": _number(truth),
                             "rate_error_bpm": _number(m.get("rate_error_bpm")),
                             "relative_error_pct": _number(m.get("relative_error_pct")),
                             "waveform_r": _number(m.get("waveform_r")), "lag_s": _number(m.get("lag_s")),
                             "source": pair.get("source") if key == "micp" else "computed",
                             **(truth_lags if key == "micp" else {"lidar_lag_vs_truth_s": None,
                                                                  "uwb_lag_vs_truth_s": None})})
    return strict_json.clean(rows)


def trials_csv(rows: list[dict[str, Any]]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, TRIAL_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row.get(k) is None else (repr(row[k]) if isinstance(row[k], float) else row[k])
                         for k in TRIAL_COLUMNS})
    return out.getvalue()


def report_json(session: Session, entries: list[TrialEntry], pooled: Pooled, figures: list[Figure], data: PlotData,
                rows: list[dict[str, Any]], config: ScoreConfig, files: list[str],
                shown: dict[str, Any] | None = None, sweep: dict[str, Any] | None = None) -> str:
    from rig.version import software_version

    trials = [{"trial": e.trial.name, "id": e.trial.id, "status": e.trial.status, "reason": e.trial.reason,
               "quality": e.quality, "conditions": e.conditions, "notes": e.notes,
               "pooled": e.pooled(pooled.include_degraded),
               "odometry": e.series.odometry.source if e.series and e.series.odometry else None,
               "odometry_later_than_depth_s": e.odometry_offset_s,
               "simulator_truth": bool(e.series and e.series.has_truth)} for e in entries]
    ba = pooled.bland_altman
    document = {
        "generator": GENERATOR, "software": software_version(),
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "session": {"id": session.id, "date": session.date, "participant": session.participant,
                    "protocol": session.protocol, "devices": session.devices, "conditions": session.conditions},
        "config": {"window_s": config.window_s, "hop_s": config.hop_s, "grid_hz": config.grid_hz,
                   "max_lag_s": config.max_lag_s, "band_hz": list(config.pipeline.rate.band_hz),
                   "truth_masks": config.pipeline.truth_masks, "bland_altman_window_s": config.window_s},
        "settings_shown": shown or {"scores": "original", "settings_hash": None},
        "include_degraded": pooled.include_degraded,
        "trials": trials,
        "rates": rows,
        "pooled": {"counted": pooled.counted, "left_out": pooled.left_out, "methods": pooled.summary(),
                   "varied_conditions": pooled.varied, "people": pooled.people,
                   "bland_altman": None if ba is None else {**asdict(ba), "windows": ba.windows}},
        "figures": [{"name": f.name, "file": f"{f.name}.png", "section": f.section, "caption": f.caption}
                    for f in figures],
        "sweep": sweep,
        "plotted": data.to_json(),
        "files": files,
    }
    return strict_json.dumps(document, indent=1, ensure_ascii=False)

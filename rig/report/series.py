"""The series a report draws, per trial: computed with the scoring chain's own steps, cached.

Neither the catalog nor ``<trial>.score.json`` keeps the ICP/MICP translations, the baselines'
signals, the LiDAR/UWB pair on its common grid, the odometry or the simulator's truth, so they are
computed here (:mod:`rig.score`, :mod:`rig.report.references`) and cached in ``<report>/cache/``
under the trial's sha256 and the configuration: a second report is fast.

Every signal is in metres on the LiDAR's time axis (seconds from the first depth frame); the
figures convert to mm.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rig.errors import RigError
from rig.report.references import Odometry, TruthProblem, match_truth, read_odometry, read_truth

if TYPE_CHECKING:
    from rig.score import ScoreConfig

log = logging.getLogger(__name__)

CACHE_VERSION = 2
"""Bump when what the cache holds changes: older entries are then recomputed."""

METHODS = (("micp", "MICP"), ("icp_only", "ICP only"), ("direct_roi", "direct RoI"))
"""The paper's method and its two baselines (Fig. 5, 6), by key and label."""


@dataclass
class TargetSeries:
    """One LiDAR target's registration over time (Fig. 6–8) and its respiration by each method."""

    target: int
    bbox_px: tuple[int, int, int, int]
    t_s: np.ndarray
    icp_z_m: np.ndarray
    micp_z_m: np.ndarray
    signals: dict[str, tuple[np.ndarray, np.ndarray]]
    """Band-passed respiration by method (:data:`METHODS`): (uniform grid s, m). ``micp`` is y(t)."""
    rates_bpm: dict[str, float]
    """Each method's rate over the whole trial (breath counting), independent of any reference."""
    truth_name: str | None = None
    truth_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    truth_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """The simulated chest motion, band-passed like the LiDAR signal (empty without truth)."""
    truth_rate_bpm: float = float("nan")
    """The simulator's mean breathing rate of this person."""


@dataclass
class PairSeries:
    """One LiDAR target against its radar reflector on their common grid (Fig. 8, 12)."""

    lidar_target: int
    uwb_target: int
    grid_t_s: np.ndarray
    lidar_m: np.ndarray
    uwb_m: np.ndarray
    metrics: dict[str, Any]
    """:func:`rig.score.compare_pair`'s output for MICP, windowed rates included."""
    methods: dict[str, dict[str, Any]] = field(default_factory=dict)
    """The same comparison for every method of :data:`METHODS` (``micp`` repeats ``metrics``)."""
    blocks: dict[str, list[float]] = field(default_factory=dict)
    """MICP and UWB rates in non-overlapping windows (:func:`rig.score.metrics.block_rates`)."""


@dataclass
class TrialSeries:
    targets: list[TargetSeries]
    pairs: list[PairSeries]
    uwb_problem: str | None = None
    """Why there are no pairs (no UWB frames, too short an overlap), None when there are."""
    odometry: Odometry | None = None
    truth_problem: str | None = None
    """Why the simulator's truth is not drawn although the file has some; None otherwise."""
    has_truth: bool = False


def _method_signals(target: Any) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {"micp": (np.asarray(target.micp.t_s, float), np.asarray(target.micp.signal_m, float))}
    for key, estimate in (("icp_only", target.icp_only), ("direct_roi", target.direct)):
        if estimate is not None and len(estimate.t_s):
            out[key] = (np.asarray(estimate.t_s, float), np.asarray(estimate.signal_m, float))
    return out


def _method_rates(target: Any) -> dict[str, float]:
    return {key: float(e.rate_bpm) for key, e in (("micp", target.micp), ("icp_only", target.icp_only),
                                                   ("direct_roi", target.direct)) if e is not None}


def compute_series(path: Path, config: ScoreConfig) -> TrialSeries:
    """Pipeline translations and every method's signal per target; where the file has UWB, each pair
    on its common grid with every method compared; the odometry and, in simulations, the truth.

    The matching is :func:`rig.score.match_respiration`, as for the scores. A file without usable
    UWB still gets its translations and signals.
    """
    from pipeline import respiration
    from rig import score
    from rig.score.metrics import block_rates

    lidar, first = score.analyze_lidar(path, config.pipeline)
    targets = [TargetSeries(t.id, tuple(int(v) for v in t.bbox_px), np.asarray(t.t_s, float),
                            t.icp_translation[:, 2].astype(float), t.micp_translation[:, 2].astype(float),
                            _method_signals(t), _method_rates(t)) for t in lidar.targets]
    odometry = read_odometry(path, first.stamp_ns, first.world_from_device)
    truth_problem = None
    try:
        truth = read_truth(path, first.stamp_ns)
    except TruthProblem as exc:
        truth, truth_problem = None, str(exc)
    if truth:
        for target, person in zip(targets, match_truth([t.bbox_px for t in targets], truth)):
            if person is not None:
                estimate = respiration.estimate(person.t_s, person.chest_m, config.pipeline.rate)
                target.truth_name, target.truth_t_s, target.truth_m = person.pseudonym, estimate.t_s, estimate.signal_m
                target.truth_rate_bpm = person.mean_rate_bpm
    series = TrialSeries(targets, [], odometry=odometry, truth_problem=truth_problem, has_truth=bool(truth))
    try:
        matched = score.match_respiration(path, config, lidar=(lidar, first))
    except RigError as exc:  # no UWB, no overlap, no person: the translations are still worth a plot
        series.uwb_problem = str(exc).removeprefix(f"{path}: ")
        return series
    for li, ui in matched.pairs:
        reflector = matched.radar[ui]
        methods = {key: score.compare_pair(t, y, reflector.times_s, reflector.displacement_m, config)
                   | {"uwb_range_m": reflector.selected_range_m}
                   for key, (t, y) in targets[li].signals.items()}
        micp_t, micp_y = targets[li].signals["micp"]
        grid = score.common_grid(micp_t, reflector.times_s, config.grid_hz)
        lidar_m = np.interp(grid, micp_t, micp_y)
        uwb_m = np.interp(grid, reflector.times_s, reflector.displacement_m)
        series.pairs.append(PairSeries(li, ui, grid, lidar_m, uwb_m, methods["micp"], methods,
                                       block_rates(grid, lidar_m, uwb_m, config.grid_hz, config.window_s)))
    return series


def cache_key(sha256: str, config: ScoreConfig) -> str:
    """Changes with the recording's bytes and with any setting of the chain (dataclass reprs are stable)."""
    return hashlib.sha256(f"{CACHE_VERSION}|{sha256}|{config!r}".encode()).hexdigest()


_TARGET_ARRAYS = ("t_s", "icp_z_m", "micp_z_m", "truth_t_s", "truth_m")
_PAIR_ARRAYS = ("grid_t_s", "lidar_m", "uwb_m")


def save_series(path: Path, key: str, series: TrialSeries) -> None:
    """One ``.npz``: arrays by name, the rest as a JSON string under ``meta``."""
    from rig import strict_json

    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {"key": key, "uwb_problem": series.uwb_problem, "truth_problem": series.truth_problem,
                            "has_truth": series.has_truth, "targets": [], "pairs": [],
                            "odometry": series.odometry.source if series.odometry else None}
    for k, t in enumerate(series.targets):
        meta["targets"].append({"target": t.target, "bbox_px": list(t.bbox_px), "rates_bpm": t.rates_bpm,
                                "methods": list(t.signals), "truth_name": t.truth_name,
                                "truth_rate_bpm": t.truth_rate_bpm})
        for name in _TARGET_ARRAYS:
            arrays[f"target{k}_{name}"] = getattr(t, name)
        for method, (grid, y) in t.signals.items():
            arrays[f"target{k}_{method}_t_s"], arrays[f"target{k}_{method}_m"] = grid, y
    for k, p in enumerate(series.pairs):
        meta["pairs"].append({"lidar_target": p.lidar_target, "uwb_target": p.uwb_target, "metrics": p.metrics,
                              "methods": p.methods, "blocks": p.blocks})
        for name in _PAIR_ARRAYS:
            arrays[f"pair{k}_{name}"] = getattr(p, name)
    if series.odometry is not None:
        arrays["odometry_t_s"], arrays["odometry_z_m"] = series.odometry.t_s, series.odometry.z_m
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".tmp.npz")
    np.savez_compressed(temporary, meta=np.array(strict_json.dumps(meta)), **arrays)
    temporary.replace(path)


def _nan(value: Any) -> float:
    """A cached number back as a float (strict JSON stores NaN as null)."""
    return float("nan") if value is None else float(value)


def _restore_nan(metrics: dict[str, Any]) -> dict[str, Any]:
    return {k: (float("nan") if v is None else v) for k, v in metrics.items()}


def load_series(path: Path, key: str) -> TrialSeries | None:
    """The cached series if ``path`` holds them for ``key``; None if absent, stale or unreadable."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("key") != key:
                return None
            targets = []
            for k, t in enumerate(meta["targets"]):
                fields = {name: data[f"target{k}_{name}"] for name in _TARGET_ARRAYS}
                signals = {m: (data[f"target{k}_{m}_t_s"], data[f"target{k}_{m}_m"]) for m in t["methods"]}
                targets.append(TargetSeries(t["target"], tuple(t["bbox_px"]), fields["t_s"], fields["icp_z_m"],
                                            fields["micp_z_m"], signals,
                                            {m: _nan(v) for m, v in t["rates_bpm"].items()}, t["truth_name"],
                                            fields["truth_t_s"], fields["truth_m"], _nan(t["truth_rate_bpm"])))
            pairs = [PairSeries(p["lidar_target"], p["uwb_target"], *(data[f"pair{k}_{n}"] for n in _PAIR_ARRAYS),
                                _restore_nan(p["metrics"]), {m: _restore_nan(v) for m, v in p["methods"].items()},
                                p["blocks"])
                     for k, p in enumerate(meta["pairs"])]
            odometry = (Odometry(meta["odometry"], data["odometry_t_s"], data["odometry_z_m"])
                        if meta.get("odometry") else None)
    except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
        log.warning("%s: unreadable report cache (%s); recomputing", path, exc)
        return None
    return TrialSeries(targets, pairs, meta.get("uwb_problem"), odometry, meta.get("truth_problem"),
                       bool(meta.get("has_truth")))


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


__all__ = ["METHODS", "TargetSeries", "PairSeries", "TrialSeries", "compute_series", "trial_series",
           "save_series", "load_series", "cache_key"]

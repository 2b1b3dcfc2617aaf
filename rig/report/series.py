"""The series a report draws, per trial: computed with the scoring chain's own steps, cached.

Neither the catalog nor ``<trial>.score.json`` keeps the ICP/MICP translations or the LiDAR/UWB
pair on its common grid, so they are computed here (:mod:`rig.score`) and cached in
``<report>/cache/`` under the trial's sha256 and the configuration: a second report is fast.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rig.errors import RigError

if TYPE_CHECKING:
    from rig.score import ScoreConfig

log = logging.getLogger(__name__)

CACHE_VERSION = 1
"""Bump when what the cache holds changes: older entries are then recomputed."""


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

"""Scoring metrics: pure functions over arrays, no files (the chain in :mod:`rig.score.chain` feeds them).

:func:`compare_pair` puts both band-passed signals on one uniform grid and runs the same windowed
rate estimator (:func:`pipeline.respiration.rate_series`) on both, so that a difference in rates is
the sensors', not the estimators'; :func:`associate_targets` decides which LiDAR target is which
radar reflector.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline import respiration
from pipeline.analyze import PipelineConfig, TargetResult
from pipeline.uwb import UwbConfig
from rig.recording import DepthFrame


@dataclass(frozen=True)
class ScoreConfig:
    """How the two sensors are compared."""

    pipeline: PipelineConfig = PipelineConfig()
    uwb: UwbConfig = field(default_factory=UwbConfig)
    grid_hz: float = 10.0
    """Common uniform grid both signals are interpolated onto."""
    window_s: float = 20.0
    """Rate windows: shorter than the pipeline's 30 s so that a 1-minute trial gives enough rate pairs."""
    hop_s: float = 2.0
    max_lag_s: float = 2.0
    """Cross-correlation searches lags within ±this."""
    min_overlap_s: float = 20.0
    """Less common time than this cannot resolve the 0.1 Hz edge of the breathing band (2 periods)."""

    def __post_init__(self) -> None:
        import math

        from rig.errors import RigError

        if not (math.isfinite(self.window_s) and 10.0 <= self.window_s <= 600.0):
            raise RigError(f"--window {self.window_s:g} s: must be 10–600 s (a window needs ≥ 1 breath at 6 bpm)")
        if not (math.isfinite(self.hop_s) and 0.1 <= self.hop_s <= self.window_s):
            raise RigError(f"--hop {self.hop_s:g} s: must be 0.1 s up to the window ({self.window_s:g} s)")



def lidar_target_position(target: TargetResult, frame: DepthFrame) -> np.ndarray | None:
    """World position of a target's bounding-box centre at its median depth in ``frame`` (m), None if no depth."""
    u0, v0, u1, v1 = target.bbox_px
    patch = frame.depth_m[v0 : v1 + 1, u0 : u1 + 1]
    depth = patch[patch > 0]
    if depth.size == 0:
        return None
    z = float(np.median(depth))
    k = frame.intrinsics
    u, v = (u0 + u1) / 2.0, (v0 + v1) / 2.0
    point = np.array([(u - k[0, 2]) * z / k[0, 0], (v - k[1, 2]) * z / k[1, 1], z, 1.0])
    pose = frame.world_from_device if frame.world_from_device is not None else np.eye(4)
    return (pose @ point)[:3]


def associate_targets(lidar_positions: list[np.ndarray | None], uwb_ranges_m: list[float],
                      radar_position: np.ndarray | None) -> tuple[list[tuple[int, int]], str]:
    """Pairs (LiDAR target index, UWB target index) and the rule used.

    One of each: trivially paired. Several, with the radar's position known (scene metadata) and
    every LiDAR target located: the assignment minimising the total |predicted − measured| radar
    range (Hungarian). Otherwise by order: LiDAR targets left to right against UWB reflectors nearest
    first, which holds for the paper's set-up (radar beside the leftmost person). Surplus targets
    on either side stay unpaired.
    """
    n = min(len(lidar_positions), len(uwb_ranges_m))
    if n == 0:
        return [], "none"
    if len(lidar_positions) == 1 and len(uwb_ranges_m) == 1:
        return [(0, 0)], "single"
    if radar_position is not None and all(p is not None for p in lidar_positions):
        from scipy.optimize import linear_sum_assignment

        predicted = np.array([np.linalg.norm(np.asarray(p) - radar_position) for p in lidar_positions])
        cost = np.abs(predicted[:, None] - np.asarray(uwb_ranges_m)[None, :])
        rows, cols = linear_sum_assignment(cost)
        return sorted(zip(rows.tolist(), cols.tolist())), "radar-range"
    return [(k, k) for k in range(n)], "order"


@dataclass
class PairScore:
    """LiDAR (MICP) against UWB for one person."""

    lidar_target: int
    uwb_target: int
    uwb_range_m: float
    lidar_rate_bpm: float
    """Breath-counting rate of the LiDAR signal over the common span."""
    uwb_rate_bpm: float
    rate_error_bpm: float
    """Mean |LiDAR − UWB| over the windows."""
    relative_error_pct: float
    """Mean |LiDAR − UWB| / UWB over the windows, %."""
    bias_bpm: float
    """Bland–Altman: mean of LiDAR − UWB over the windows."""
    loa_low_bpm: float
    loa_high_bpm: float
    """Bland–Altman 95 % limits of agreement: bias ± 1.96 SD of the differences (NaN with < 2 windows)."""
    rate_pearson_r: float
    """Pearson r of the windowed rates (NaN with < 3 windows or constant rates)."""
    waveform_r: float
    """Correlation of the band-passed waveforms at the best lag."""
    waveform_r_zero_lag: float
    lag_s: float
    """How much later the LiDAR signal runs than the UWB signal (s), within ±max_lag_s."""
    windows: int
    window_times_s: list[float] = field(default_factory=list)
    lidar_window_bpm: list[float] = field(default_factory=list)
    uwb_window_bpm: list[float] = field(default_factory=list)


def common_grid(lidar_t: np.ndarray, uwb_t: np.ndarray, grid_hz: float) -> np.ndarray:
    """Uniform times (s) covered by both signals."""
    start, end = max(lidar_t[0], uwb_t[0]), min(lidar_t[-1], uwb_t[-1])
    return start + np.arange(int(np.floor((end - start) * grid_hz)) + 1) / grid_hz


def lagged_correlation(lidar: np.ndarray, uwb: np.ndarray, fs_hz: float, max_lag_s: float) -> tuple[float, float, float]:
    """(best r, lag s, zero-lag r): Pearson r of lidar(t) against uwb(t − lag) for |lag| ≤ max_lag_s.

    The peak is refined by a parabola through its neighbours, so the lag is finer than a sample.
    """
    max_lag = int(round(max_lag_s * fs_hz))
    lags = np.arange(-max_lag, max_lag + 1)
    r = np.full(lags.size, np.nan)
    for k, lag in enumerate(lags):
        a, b = (lidar[lag:], uwb[: uwb.size - lag]) if lag >= 0 else (lidar[:lag], uwb[-lag:])
        if a.size > 8 and np.std(a) > 0 and np.std(b) > 0:
            r[k] = np.corrcoef(a, b)[0, 1]
    zero = float(r[max_lag])
    if not np.any(np.isfinite(r)):
        return float("nan"), float("nan"), zero
    best = int(np.nanargmax(r))
    shift = 0.0
    if 0 < best < r.size - 1 and np.all(np.isfinite(r[best - 1 : best + 2])):
        left, mid, right = r[best - 1 : best + 2]
        curvature = left - 2 * mid + right
        shift = 0.5 * (left - right) / curvature if curvature < 0 else 0.0
    return float(r[best]), float((lags[best] + shift) / fs_hz), zero


def bland_altman(lidar_bpm: np.ndarray, uwb_bpm: np.ndarray) -> tuple[float, float, float]:
    """(bias, lower, upper) 95 % limits of agreement of LiDAR − UWB."""
    diff = lidar_bpm - uwb_bpm
    if diff.size == 0:
        return float("nan"), float("nan"), float("nan")
    bias = float(diff.mean())
    if diff.size < 2:
        return bias, float("nan"), float("nan")
    spread = 1.96 * float(diff.std(ddof=1))
    return bias, bias - spread, bias + spread


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    if a.size < 3 or np.std(a) == 0 or np.std(b) == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def block_rates(grid_t: np.ndarray, lidar: np.ndarray, uwb: np.ndarray, fs_hz: float,
                window_s: float) -> dict[str, list[float]]:
    """Both rates in consecutive, non-overlapping windows of exactly ``window_s`` on a common grid.

    For Bland–Altman: overlapping windows (the scores' hop) share most of their samples, so their
    differences are not independent and the limits of agreement come out narrower than they are.
    A remainder shorter than a window is dropped rather than scored as a shorter window.
    Returns the windows' start and end times (s) and both rates (bpm), finite pairs with UWB > 0 only.
    """
    width = int(round(window_s * fs_hz))
    out: dict[str, list[float]] = {"start_s": [], "end_s": [], "lidar_bpm": [], "uwb_bpm": []}
    if width < 8:
        return out
    for start in range(0, len(grid_t) - width + 1, width):
        stop = start + width
        l_bpm = respiration.best_rate_bpm(lidar[start:stop], fs_hz)
        u_bpm = respiration.best_rate_bpm(uwb[start:stop], fs_hz)
        if np.isfinite(l_bpm) and np.isfinite(u_bpm) and u_bpm > 0:
            out["start_s"].append(float(grid_t[start]))
            out["end_s"].append(float(grid_t[start]) + width / fs_hz)
            out["lidar_bpm"].append(float(l_bpm))
            out["uwb_bpm"].append(float(u_bpm))
    return out


def compare_pair(lidar_t: np.ndarray, lidar_signal: np.ndarray, uwb_t: np.ndarray, uwb_signal: np.ndarray,
                 config: ScoreConfig) -> dict[str, Any]:
    """Rates and waveform agreement of two band-passed signals given on their own time grids (s)."""
    grid = common_grid(lidar_t, uwb_t, config.grid_hz)
    lidar = np.interp(grid, lidar_t, lidar_signal)
    uwb = np.interp(grid, uwb_t, uwb_signal)
    rate_config = respiration.RateConfig(window_s=config.window_s, hop_s=config.hop_s, fs_hz=config.grid_hz)
    lidar_windows = respiration.rate_series(grid, lidar, config.grid_hz, rate_config)
    uwb_windows = respiration.rate_series(grid, uwb, config.grid_hz, rate_config)
    times = np.array([t for t, _ in lidar_windows])
    l_bpm, u_bpm = np.array([r for _, r in lidar_windows]), np.array([r for _, r in uwb_windows])
    ok = np.isfinite(l_bpm) & np.isfinite(u_bpm) & (u_bpm > 0)
    times, l_bpm, u_bpm = times[ok], l_bpm[ok], u_bpm[ok]
    bias, low, high = bland_altman(l_bpm, u_bpm)
    r, lag, r0 = lagged_correlation(lidar, uwb, config.grid_hz, config.max_lag_s)
    return {
        "lidar_rate_bpm": respiration.best_rate_bpm(lidar, config.grid_hz),
        "uwb_rate_bpm": respiration.best_rate_bpm(uwb, config.grid_hz),
        "rate_error_bpm": float(np.mean(np.abs(l_bpm - u_bpm))) if l_bpm.size else float("nan"),
        "relative_error_pct": float(np.mean(np.abs(l_bpm - u_bpm) / u_bpm) * 100) if l_bpm.size else float("nan"),
        "bias_bpm": bias, "loa_low_bpm": low, "loa_high_bpm": high,
        "rate_pearson_r": pearson(l_bpm, u_bpm),
        "waveform_r": r, "waveform_r_zero_lag": r0, "lag_s": lag,
        "windows": int(l_bpm.size),
        "window_times_s": times.tolist(), "lidar_window_bpm": l_bpm.tolist(), "uwb_window_bpm": u_bpm.tolist(),
    }

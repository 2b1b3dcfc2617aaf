"""Irregular human breathing: what the chest and abdomen surfaces do over time.

Real breathing is not a sinusoid: each breath has its own length and depth
(breath-to-breath variability of ~10 %), inhalation is shorter than exhalation,
and the abdomen moves slightly after the chest. The pipeline is scored on rate,
so the truth here is the breath count per unit time, known exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass(frozen=True)
class BreathingConfig:
    rate_bpm: float = 15.0
    """Mean breathing rate (the paper's range of interest: 6–30 bpm)."""
    chest_pp_mm: float = 6.0
    """Mean peak-to-peak chest-wall excursion (2–12 mm for quiet seated breathing)."""
    abdomen_ratio: float = 0.8
    """Abdominal excursion relative to the chest's."""
    abdomen_lag_s: float = 0.25
    """How far the abdomen lags the chest."""
    period_cv: float = 0.08
    """Coefficient of variation of breath durations."""
    depth_cv: float = 0.12
    """Coefficient of variation of breath depths."""
    inhale_fraction: float = 0.4
    """Share of each breath spent inhaling."""
    horizon_s: float = 3600.0
    """How far ahead the breath sequence is drawn (one hour)."""


class BreathingPattern:
    """A seeded sequence of breaths; evaluate displacement and rate at any time."""

    def __init__(self, config: BreathingConfig, seed: int = 0) -> None:
        if not 1.0 <= config.rate_bpm <= 60.0:
            raise ValueError(f"breathing rate_bpm={config.rate_bpm} outside 1–60")
        self.config = config
        rng = np.random.default_rng(seed)
        mean_period = 60.0 / config.rate_bpm
        n = int(config.horizon_s / mean_period * 1.3) + 4
        periods = mean_period * np.clip(1 + config.period_cv * rng.standard_normal(n), 0.6, 1.6)
        # Start mid-breath at a random phase so that two people never start in sync.
        self._starts = np.concatenate([[0.0], np.cumsum(periods)]) - rng.uniform(0, periods[0])
        self._periods = periods
        self._depths = (config.chest_pp_mm * 1e-3) * np.clip(
            1 + config.depth_cv * rng.standard_normal(n), 0.4, 1.8
        )

    def _cycle(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index of the breath containing each time and the phase within it (0..1)."""
        k = np.clip(np.searchsorted(self._starts, t, side="right") - 1, 0, len(self._periods) - 1)
        phase = np.clip((t - self._starts[k]) / self._periods[k], 0.0, 1.0)
        return k, phase

    def _shape(self, phase: np.ndarray) -> np.ndarray:
        """Normalised breath shape (0 at end-expiration, 1 at end-inspiration)."""
        f = self.config.inhale_fraction
        warped = np.where(phase < f, 0.5 * phase / f, 0.5 + 0.5 * (phase - f) / (1 - f))
        return 0.5 * (1 - np.cos(2 * np.pi * warped))

    def chest(self, t: ArrayLike) -> np.ndarray:
        """Chest-wall displacement along the person's forward direction (metres)."""
        t = np.asarray(t, dtype=float)
        k, phase = self._cycle(t)
        return self._depths[k] * self._shape(phase)

    def abdomen(self, t: ArrayLike) -> np.ndarray:
        """Abdominal-wall displacement (metres), lagging the chest."""
        t = np.asarray(t, dtype=float)
        return self.config.abdomen_ratio * self.chest(t - self.config.abdomen_lag_s)

    def displacement(self, t: ArrayLike) -> np.ndarray:
        """The chest displacement, the quantity a radar or LiDAR sees first."""
        return self.chest(t)

    def breaths(self, t: ArrayLike) -> np.ndarray:
        """Continuous breath count since the first breath (the integral of the rate)."""
        t = np.asarray(t, dtype=float)
        k, phase = self._cycle(t)
        return k + phase

    def rate_bpm(self, t: ArrayLike) -> np.ndarray:
        """Instantaneous rate: 60 / the duration of the breath in progress."""
        k, _ = self._cycle(np.asarray(t, dtype=float))
        return 60.0 / self._periods[k]

    def mean_rate_bpm(self, t0: float, t1: float) -> float:
        """True mean rate over [t0, t1]: breaths taken divided by time."""
        if t1 <= t0:
            raise ValueError("empty interval")
        return float((self.breaths(t1) - self.breaths(t0)) / (t1 - t0) * 60.0)

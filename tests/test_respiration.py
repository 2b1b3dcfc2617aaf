"""Respiration signal and rate estimation (paper II.E)."""

import numpy as np
import pytest

from drivers.sim.breathing import BreathingConfig, BreathingPattern
from pipeline import respiration


def test_eq4_signed_and_absolute_forms():
    icp, micp = np.array([0.010, 0.011, -0.002]), np.array([0.009, 0.0105, -0.0025])
    assert np.allclose(respiration.eq4_signal(icp, micp, signed=True), icp - micp)
    assert np.allclose(respiration.eq4_signal(icp, micp, signed=False), [0.001, 0.0005, -0.0005])


@pytest.mark.parametrize("rate", [7.0, 15.0, 28.0])
def test_rate_of_a_clean_sinusoid(rate):
    fs = 10.0
    t = np.arange(0, 60, 1 / fs)
    y = 0.001 * np.sin(2 * np.pi * rate / 60 * t) + 0.01 * t  # plus device drift
    est = respiration.estimate(t, y)
    assert est.rate_bpm == pytest.approx(rate, abs=0.2)
    assert est.spectral_rate_bpm == pytest.approx(rate, abs=0.2)


def test_breath_counting_tracks_the_mean_rate_of_irregular_breathing_better_than_the_peak():
    errs_count, errs_peak = [], []
    for seed in range(8):
        b = BreathingPattern(BreathingConfig(rate_bpm=14, period_cv=0.12), seed=seed)
        t = np.arange(0, 60, 0.1)
        est = respiration.estimate(t, b.chest(t))
        truth = b.mean_rate_bpm(0, 60)
        errs_count.append(abs(est.rate_bpm - truth))
        errs_peak.append(abs(est.spectral_rate_bpm - truth))
    assert np.median(errs_count) < 0.3
    assert np.mean(errs_count) < np.mean(errs_peak)


def test_gaps_and_short_signals():
    t = np.array([0.0, 0.1, 0.2, 1.5, 1.6])  # a run of dropped frames
    grid, y = respiration.to_uniform_grid(t, np.arange(5.0), 10.0)
    assert grid[0] == 0 and len(grid) == 16 and np.all(np.diff(y) >= 0)
    est = respiration.estimate(np.array([0.0, 0.1]), np.array([0.0, 1.0]))
    assert np.isnan(est.rate_bpm)


def test_sliding_window_series_follows_a_rate_change():
    fs = 10.0
    t = np.arange(0, 120, 1 / fs)
    f = np.where(t < 60, 12, 20) / 60
    y = np.sin(2 * np.pi * np.cumsum(f) / fs)
    series = respiration.estimate(t, y, respiration.RateConfig(window_s=20, hop_s=10)).rate_series
    early = [r for c, r in series if c < 45]
    late = [r for c, r in series if c > 75]
    assert np.allclose(early, 12, atol=0.6) and np.allclose(late, 20, atol=0.6)


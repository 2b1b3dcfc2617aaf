"""From ICP and MICP translations to a respiration signal and rate (paper II.E, eq. 4).

Steps, each its own function: put the per-frame translations on a uniform time
grid, form y(t) (eq. 4 with absolute values, or the signed difference),
band-pass it to the breathing band, and estimate the rate from the spectrum
(with parabolic peak interpolation) and by counting breaths, over the whole
recording and in sliding windows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal as sps

BAND_HZ = (0.08, 0.75)
"""Breathing band: 4.8–45 bpm, wider than the 6–30 bpm of interest so the filter edges don't bias rates."""


@dataclass(frozen=True)
class RateConfig:
    band_hz: tuple[float, float] = BAND_HZ
    window_s: float = 30.0
    hop_s: float = 5.0
    fs_hz: float = 10.0
    """Uniform grid the signal is resampled to (well above twice the breathing band)."""


def eq4_signal(icp_z: np.ndarray, micp_z: np.ndarray, signed: bool = True) -> np.ndarray:
    """y(t) = |oo'_ICP·z| − |oo'_MICP·z| (eq. 4), or the signed ICP − MICP difference.

    The signed form is linear in the RoI motion even when the device passes
    through its starting position (where the absolute values fold the signal);
    the rig uses it by default and reports both.
    """
    icp_z, micp_z = np.asarray(icp_z, float), np.asarray(micp_z, float)
    return icp_z - micp_z if signed else np.abs(icp_z) - np.abs(micp_z)


def to_uniform_grid(t_s: np.ndarray, y: np.ndarray, fs_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation onto a uniform grid; dropped frames and skipped frames become interpolated gaps."""
    t_s, y = np.asarray(t_s, float), np.asarray(y, float)
    ok = np.isfinite(y)
    if ok.sum() < 2:
        return np.array([]), np.array([])
    grid = np.arange(t_s[ok][0], t_s[ok][-1], 1.0 / fs_hz)
    return grid, np.interp(grid, t_s[ok], y[ok])


def bandpass(y: np.ndarray, fs_hz: float, band_hz: tuple[float, float] = BAND_HZ) -> np.ndarray:
    """Zero-phase Butterworth band-pass (order 2 per edge) after removing a linear trend."""
    if len(y) < 16:
        return y - np.mean(y) if len(y) else y
    sos = sps.butter(2, band_hz, btype="bandpass", fs=fs_hz, output="sos")
    return sps.sosfiltfilt(sos, sps.detrend(y), padlen=min(3 * 6, len(y) - 1))


def spectral_rate_bpm(y: np.ndarray, fs_hz: float, band_hz: tuple[float, float] = BAND_HZ) -> float:
    """Rate from the strongest spectral peak in the band, refined by parabolic interpolation."""
    n = len(y)
    if n < 8:
        return float("nan")
    nfft = int(2 ** np.ceil(np.log2(max(n * 8, 1024))))
    spectrum = np.abs(np.fft.rfft((y - y.mean()) * np.hanning(n), nfft))
    freqs = np.fft.rfftfreq(nfft, 1.0 / fs_hz)
    in_band = np.nonzero((freqs >= band_hz[0]) & (freqs <= band_hz[1]))[0]
    if not len(in_band) or spectrum[in_band].max() <= 0:
        return float("nan")
    k = in_band[np.argmax(spectrum[in_band])]
    if 0 < k < len(spectrum) - 1:
        a, b, c = np.log(spectrum[k - 1 : k + 2] + 1e-18)
        shift = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) != 0 else 0.0
    else:
        shift = 0.0
    return float((freqs[k] + shift * (freqs[1] - freqs[0])) * 60.0)


def counting_rate_bpm(y: np.ndarray, fs_hz: float, band_hz: tuple[float, float] = BAND_HZ) -> float:
    """Rate from counting breaths: upward zero crossings of the signal, narrowed around its spectral peak.

    Breathing is irregular, so the spectral peak is not the mean rate (breaths
    per minute); counting is. Band-passing tightly around the peak first keeps
    noise from adding crossings. Crossing times are interpolated between samples.
    """
    f0 = spectral_rate_bpm(y, fs_hz, band_hz) / 60.0
    if not np.isfinite(f0) or len(y) < 16:
        return float("nan")
    narrow = (max(0.6 * f0, band_hz[0] * 0.8), min(1.6 * f0, fs_hz / 2 * 0.9))
    if narrow[0] >= narrow[1]:  # the peak sits too close to Nyquist at this sample rate to narrow around it
        return float("nan")
    z = bandpass(y, fs_hz, narrow)
    up = np.nonzero((z[:-1] < 0) & (z[1:] >= 0))[0]
    if len(up) < 3:
        return float("nan")
    frac = -z[up] / (z[up + 1] - z[up])
    times = (up + frac) / fs_hz
    return float(60.0 * (len(times) - 1) / (times[-1] - times[0]))


def rate_series(t: np.ndarray, y: np.ndarray, fs_hz: float, config: RateConfig = RateConfig()) -> list[tuple[float, float]]:
    """Rate in sliding windows (breath counting, spectral where too few breaths): [(centre s, bpm), …]."""
    win, hop = int(config.window_s * fs_hz), int(config.hop_s * fs_hz)
    if len(y) < win:
        return [(float(t[len(t) // 2]), best_rate_bpm(y, fs_hz, config.band_hz))] if len(y) >= 8 else []
    out = []
    for start in range(0, len(y) - win + 1, max(hop, 1)):
        seg = y[start : start + win]
        out.append((float(t[start + win // 2]), best_rate_bpm(seg, fs_hz, config.band_hz)))
    return out


def best_rate_bpm(y: np.ndarray, fs_hz: float, band_hz: tuple[float, float] = BAND_HZ) -> float:
    """The rig's rate: breath counting, or the spectral peak where there are too few breaths to count."""
    counted = counting_rate_bpm(y, fs_hz, band_hz)
    return counted if np.isfinite(counted) else spectral_rate_bpm(y, fs_hz, band_hz)


@dataclass
class RespirationEstimate:
    t_s: np.ndarray
    """Uniform grid, seconds from the first frame."""
    signal_m: np.ndarray
    """Band-passed respiration signal (metres of RoI motion along z, scaled by the RoI's share)."""
    rate_bpm: float
    """Breath counting (the mean rate: breaths per minute), spectral where it cannot count."""
    spectral_rate_bpm: float
    rate_series: list[tuple[float, float]]


def estimate(t_s: np.ndarray, y: np.ndarray, config: RateConfig = RateConfig()) -> RespirationEstimate:
    """The whole chain from per-frame samples to rates."""
    grid, uniform = to_uniform_grid(t_s, y, config.fs_hz)
    if len(grid) < 8:
        return RespirationEstimate(grid, uniform, float("nan"), float("nan"), [])
    filtered = bandpass(uniform, config.fs_hz, config.band_hz)
    return RespirationEstimate(
        t_s=grid, signal_m=filtered,
        rate_bpm=best_rate_bpm(filtered, config.fs_hz, config.band_hz),
        spectral_rate_bpm=spectral_rate_bpm(filtered, config.fs_hz, config.band_hz),
        rate_series=rate_series(grid, filtered, config.fs_hz, config),
    )

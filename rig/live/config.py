"""How the live analysis trades latency, CPU and what it shows (one place for both sensors)."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline import respiration


@dataclass(frozen=True)
class LiveConfig:
    """Windows, update periods and limits of the live analysis (:mod:`rig.live`)."""

    window_s: float = 30.0
    """Sliding window the waveform is band-passed over and the rate counted in (the pipeline's rate window)."""
    min_waveform_s: float = 4.0
    """Signal needed before the first waveform sample (one breath at 15 bpm: the band-pass needs that)."""
    min_rate_s: float = 12.0
    """Signal needed before the first rate (three breaths at 15 bpm)."""
    rate_period_s: float = 1.0
    """A rate this often per person (breath counting over the window is the costly part)."""
    grid_hz: float = respiration.RateConfig().fs_hz
    """Uniform grid the LiDAR samples are put on before the band-pass, as offline."""
    max_points: int = 2000
    """Points per published cloud (all people of a frame together)."""
    points_hz: float = 10.0
    """Point clouds per second and person at most (the cloud is for the eye, and costs disk)."""
    uwb_period_s: float = 0.5
    """The radar's window is re-analysed this often; new waveform samples are written each time."""
    nice: int = 10
    """Niceness of the live threads (Linux: per thread), so the recorder and the devices' readers always come
    first on a busy machine: the live analysis skips frames instead."""

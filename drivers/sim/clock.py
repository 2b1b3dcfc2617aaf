"""Simulated device clocks and transport delays.

Every real device on the rig keeps its own clock: a crystal with an offset from
the host and a drift of tens of ppm, read out over a transport that adds a
positive, jittery delay. The simulators model both so that clock
synchronisation can be measured against the truth they know.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike


@dataclass
class DeviceClock:
    """A device clock: ``device = offset + (1 + drift_ppm·1e-6) · true``.

    ``resets`` lists true times at which the device rebooted: its clock restarts
    from ``reset_to_s`` there, as a real microcontroller's counter does.
    """

    offset_s: float = 0.0
    drift_ppm: float = 0.0
    resets: list[float] = field(default_factory=list)
    reset_to_s: float = 0.0

    @property
    def rate(self) -> float:
        return 1.0 + self.drift_ppm * 1e-6

    def _epoch(self, true_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Start (true time) and start value (device time) of the segment each sample is in."""
        start = np.full(true_t.shape, 0.0)
        value = np.full(true_t.shape, self.offset_s)
        for r in sorted(self.resets):
            after = true_t >= r
            start[after] = r
            value[after] = self.reset_to_s
        return start, value

    def device_time(self, true_t: ArrayLike) -> np.ndarray | float:
        t = np.asarray(true_t, dtype=float)
        start, value = self._epoch(t)
        out = value + self.rate * (t - start)
        return float(out) if out.ndim == 0 else out

    def true_time(self, device_t: ArrayLike, after_true_s: float = 0.0) -> np.ndarray | float:
        """Invert :meth:`device_time` within the segment that contains ``after_true_s``."""
        d = np.asarray(device_t, dtype=float)
        start, value = self._epoch(np.asarray(after_true_s, dtype=float))
        out = start + (d - value) / self.rate
        return float(out) if out.ndim == 0 else out


@dataclass
class TransportDelay:
    """Positive one-way delay of a transport (USB, BLE): a floor plus gamma-distributed jitter.

    Real receive delays are never negative and have a long right tail (USB
    polling, BLE connection events, OS scheduling), which is why the rig fits
    clocks along the lower envelope of the delays.
    """

    mean_s: float = 0.002
    jitter_s: float = 0.001
    seed: int = 0
    outlier_prob: float = 0.0
    outlier_s: float = 0.02

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    @property
    def floor_s(self) -> float:
        return max(self.mean_s - self.jitter_s, 0.0001)

    def sample(self) -> float:
        """One delay in seconds, always > 0."""
        return float(self.samples(1)[0])

    def samples(self, n: int) -> np.ndarray:
        spread = max(self.mean_s - self.floor_s, 1e-6)
        shape = 2.0
        d = self.floor_s + self._rng.gamma(shape, spread / shape, size=n)
        if self.outlier_prob > 0:
            hit = self._rng.random(n) < self.outlier_prob
            d[hit] += self._rng.exponential(self.outlier_s, size=int(hit.sum()))
        return d

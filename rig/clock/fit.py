"""Line fits of host time against device time, one per kind of evidence.

Both fits work on *sheared* coordinates ``x = device - device_ref`` and
``y = host - device`` so that the numbers stay small (offsets and ppm drifts
instead of 10^4-second timestamps) and float64 keeps sub-microsecond
precision.  The model is ``host = device + a + b * x``; the slope of host
against device is ``1 + b``.

* :func:`huber_line_fit` — for NTP-style probe midpoints, whose errors are
  (nearly) symmetric: pyxdf's choice, a Huber M-estimator by iteratively
  reweighted least squares, which keeps the efficiency of least squares for
  the bulk and bounds the pull of the bursts whose best probe still met an
  asymmetric delay.
* :func:`lower_envelope_fit` — for one-way hardware timestamps, whose
  receive delays are only ever positive: the linear program of Moon, Skelly
  and Towsley (1999), "Estimation and removal of clock skew from network
  delay measurements": the line below every point that minimises the summed
  gap.  Its solution is the edge of the lower convex hull spanning the mean
  of x, found by a vectorised bisection on the slope (no LP solver).  A least-squares
  or Huber fit of the same points estimates *mean* delay instead, which is
  biased by the whole (unknown, load-dependent) delay distribution; the
  envelope is biased only by the smallest delay, which is what a fixed
  latency correction can remove.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

HUBER_K = 1.345
"""Huber's tuning constant: 95 % efficiency at the normal distribution."""

MAD_TO_SIGMA = 1.4826
"""Scale factor from the median absolute deviation to a normal sigma."""


@dataclass(frozen=True)
class LineFit:
    """``host = device + intercept_s + drift * (device - device_ref_s)``.

    ``scale_s`` is the fit's own error scale (robust residual sigma for
    probes, the envelope's tightness for stamps); ``cov`` is the covariance of
    (intercept, drift) where the fit provides one.
    """

    device_ref_s: float
    intercept_s: float
    drift: float
    scale_s: float
    device_lo_s: float
    device_hi_s: float
    n_points: int
    cov: tuple[float, float, float] | None = None  # var(intercept), cov, var(drift)

    @property
    def slope(self) -> float:
        """d(host)/d(device)."""
        return 1.0 + self.drift

    def to_host(self, device_s: np.ndarray | float) -> np.ndarray:
        """Map (unwrapped) device seconds to host seconds."""
        device = np.asarray(device_s, dtype=np.float64)
        return device + self.intercept_s + self.drift * (device - self.device_ref_s)

    def to_device(self, host_s: np.ndarray | float) -> np.ndarray:
        """Inverse of :meth:`to_host`, used to unwrap counters and pick segments."""
        host = np.asarray(host_s, dtype=np.float64)
        return (host - self.intercept_s + self.drift * self.device_ref_s) / self.slope

    def uncertainty_s(self, device_s: np.ndarray | float) -> np.ndarray:
        """One-sigma error of the mapped host time, growing away from the data.

        With a covariance: the standard error of the fitted line at x.  Without
        (the envelope): ``scale_s`` at the data's centre growing linearly with
        the distance from it in units of half the span, because the
        envelope's slope error is about its gap divided by the span.
        """
        x = np.asarray(device_s, dtype=np.float64) - self.device_ref_s
        if self.cov is not None:
            var_a, cov_ab, var_b = self.cov
            var_line = var_a + 2.0 * cov_ab * x + var_b * x * x
            return np.sqrt(np.maximum(var_line, 0.0))
        half_span = max((self.device_hi_s - self.device_lo_s) / 2.0, 1e-9)
        return self.scale_s * (1.0 + np.abs(x) / half_span)


def _sheared(device_s: np.ndarray, host_s: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Centre device times and take host−device, the small quantity to fit."""
    device_ref = float(np.mean(device_s))
    return device_ref, device_s - device_ref, host_s - device_s


def _robust_scale(residuals: np.ndarray, floor_s: float) -> float:
    """MAD-based sigma, floored so a perfect fit does not divide by zero."""
    mad = float(np.median(np.abs(residuals - np.median(residuals))))
    return max(MAD_TO_SIGMA * mad, floor_s)


def huber_line_fit(
    device_s: np.ndarray,
    host_s: np.ndarray,
    *,
    fixed_drift: float | None = None,
    max_drift: float = 1e-3,
    scale_floor_s: float = 5e-6,
    iterations: int = 12,
    prior_weights: np.ndarray | None = None,
    drift_prior: tuple[float, float] | None = None,
) -> LineFit:
    """Huber IRLS fit of host against device; ``fixed_drift`` fits the offset only.

    ``prior_weights`` (relative precisions, e.g. from each probe's round trip)
    multiply the Huber weights; residuals are scaled by them so that the
    Huber cut applies to standardised residuals.  ``drift_prior`` = (mean,
    sigma) shrinks the drift towards a crystal's expected rate (ridge): a
    young segment with a few noisy bursts over seconds would otherwise
    extrapolate a slope of hundreds of ppm; as the span grows the data win.

    The drift is clamped to ±``max_drift`` (a crystal beyond that is broken, and a
    two-burst fit must not extrapolate a wild slope).
    """
    device = np.asarray(device_s, dtype=np.float64)
    host = np.asarray(host_s, dtype=np.float64)
    device_ref, x, y = _sheared(device, host)
    n = len(x)
    prior = np.ones(n) if prior_weights is None else np.asarray(prior_weights, dtype=np.float64)
    prior = prior / prior.mean()
    root_prior = np.sqrt(prior)
    huber = np.ones(n)
    weights = prior
    prior_drift, prior_sigma = (0.0, math.inf) if drift_prior is None else drift_prior
    drift = prior_drift if fixed_drift is None else fixed_drift
    intercept = float(np.median(y - drift * x))
    scale = _robust_scale((y - intercept - drift * x) * root_prior, scale_floor_s)
    fit_drift = fixed_drift is None and n >= 2 and np.ptp(x) > 0
    ridge = 0.0
    for _ in range(iterations):
        sw = float(weights.sum())
        xm = float(weights @ x) / sw
        ym = float(weights @ y) / sw
        if fit_drift:
            ridge = (scale / prior_sigma) ** 2
            sxx = float(weights @ ((x - xm) ** 2))
            sxy = float(weights @ ((x - xm) * (y - ym)))
            drift = (sxy + ridge * prior_drift) / (sxx + ridge) if sxx + ridge > 0 else prior_drift
            drift = float(np.clip(drift, -max_drift, max_drift))
        intercept = ym - drift * xm
        standardised = (y - intercept - drift * x) * root_prior
        scale = _robust_scale(standardised, scale_floor_s)
        u = np.abs(standardised) / (HUBER_K * scale)
        new_huber = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-300))
        if float(np.max(np.abs(new_huber - huber))) < 1e-6:
            break
        huber = new_huber
        weights = prior * huber
    cov = _weighted_covariance(x, weights, scale, fit_drift, ridge)
    return LineFit(
        device_ref_s=device_ref,
        intercept_s=intercept,
        drift=drift,
        scale_s=scale,
        device_lo_s=float(device.min()),
        device_hi_s=float(device.max()),
        n_points=n,
        cov=cov,
    )


def _weighted_covariance(
    x: np.ndarray, weights: np.ndarray, scale: float, fit_drift: bool, ridge: float
) -> tuple[float, float, float]:
    """Covariance of (intercept at x = 0, drift) of a weighted (ridge) LS fit with unit sigma ``scale``."""
    s2 = scale * scale
    sw = float(weights.sum())
    xm = float(weights @ x) / sw
    var_mean = s2 / sw  # the line's variance at the weighted centre
    if not fit_drift:
        return (var_mean, 0.0, 0.0)
    var_drift = s2 / (float(weights @ ((x - xm) ** 2)) + ridge)
    return (var_mean + xm * xm * var_drift, -xm * var_drift, var_drift)


def lower_envelope_fit(
    device_s: np.ndarray,
    host_s: np.ndarray,
    *,
    fixed_drift: float | None = None,
    max_drift: float = 1e-3,
    scale_rank: int = 10,
) -> LineFit:
    """The line below all points, highest at their mean device time (the LP optimum).

    ``scale_s`` is the ``scale_rank``-th smallest gap divided by that rank: the
    gaps near the envelope are spaced like ``1 / (n · density of the smallest
    delays)``, which is also about how far the envelope sits above the
    smallest-delay line.
    """
    device = np.asarray(device_s, dtype=np.float64)
    host = np.asarray(host_s, dtype=np.float64)
    device_ref, x, y = _sheared(device, host)
    drift = fixed_drift if fixed_drift is not None else _envelope_drift(x, y, max_drift)
    # For a given drift the best intercept touches the lowest point; with the
    # optimal drift that point is an end of the hull edge spanning the mean.
    gaps = y - drift * x
    intercept = float(np.min(gaps))
    gaps = np.sort(gaps - intercept)
    rank = min(scale_rank, len(gaps) - 1)
    scale = float(gaps[rank]) / rank if rank >= 1 else 0.0
    return LineFit(
        device_ref_s=device_ref,
        intercept_s=intercept,
        drift=drift,
        scale_s=max(scale, 1e-7),
        device_lo_s=float(device.min()),
        device_hi_s=float(device.max()),
        n_points=len(device),
    )


def _envelope_drift(x: np.ndarray, y: np.ndarray, max_drift: float, tolerance: float = 1e-11) -> float:
    """Slope of the lower-hull edge spanning x = 0 (x centred), by bisection on the slope.

    ``a(b) = min_i (y_i − b·x_i)`` is concave in b with slope −x of its
    minimiser, so the optimum is where the minimiser crosses from x < 0 to
    x > 0; bisection brackets that hull edge with two vertices, whose
    connecting slope is the exact answer.  Vectorised, no hull is built.
    """
    if len(x) < 2 or np.ptp(x) == 0:
        return 0.0
    lo, hi = -max_drift, max_drift
    i_lo = int(np.argmin(y - lo * x))
    if x[i_lo] >= 0:  # a(b) already falls at the lower bound: the optimum is at or below it
        return lo
    i_hi = int(np.argmin(y - hi * x))
    if x[i_hi] <= 0:  # a(b) still rises at the upper bound
        return hi
    while hi - lo > tolerance:
        mid = 0.5 * (lo + hi)
        i = int(np.argmin(y - mid * x))
        if x[i] < 0:  # a(b) rising: the optimum is to the right
            lo, i_lo = mid, i
        elif x[i] > 0:
            hi, i_hi = mid, i
        else:  # the minimiser sits at the mean: mid is optimal
            return mid
    edge = (y[i_lo] - y[i_hi]) / (x[i_lo] - x[i_hi])
    return float(np.clip(edge, lo, hi))

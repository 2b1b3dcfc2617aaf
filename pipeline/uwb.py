"""Respiration from X4M05 UWB baseband: the rig's ground-truth reference.

Each step is one small function, applied in this order by
:func:`respiration_from_baseband`:

1. :func:`resample_uniform` – put frames on an even time grid (dropped frames are interpolated).
2. :func:`remove_clutter` – subtract each bin's mean (walls, furniture, antenna leakage are static).
3. :func:`respiration_band_energy` – how much 0.1–0.7 Hz motion each bin carries.
4. :func:`select_bins` – the strongest bin inside the range window, one per person, kept apart.
5. :func:`fit_circle_center` – the IQ samples of a moving reflector lie on an arc around the
   static part; its centre is the DC offset to remove before taking the angle (the mean is not,
   because breathing sweeps only part of the circle).
6. :func:`unwrapped_phase` → :func:`phase_to_displacement` – 4π·d/λ back to metres.
7. :func:`bandpass` – 0.1–0.7 Hz (6–42 bpm).
8. rates with :mod:`pipeline.respiration` (whole signal and :func:`sliding_rates`), the same estimators as the LiDAR's.

Displacement is positive toward the radar.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field

import numpy as np

from pipeline import respiration

from rig import strict_json
from rig.errors import RigError

SPEED_OF_LIGHT_M_S = 299_792_458.0


@dataclass
class UwbConfig:
    """Where to look and what counts as breathing."""

    range_min_m: float = 0.3
    range_max_m: float = 5.5
    band_hz: tuple[float, float] = (0.1, 0.7)
    people: int = 1
    """How many separate reflectors (people) to extract, strongest first."""
    min_separation_m: float = 0.3
    """Two selected bins closer than this are the same person."""
    window_s: float = 30.0
    step_s: float = 5.0
    filter_order: int = 2


@dataclass
class UwbRespiration:
    """One person's respiration as the radar saw it."""

    times_s: np.ndarray
    """Frame times (the device clock the frames were stamped with), uniform."""
    displacement_m: np.ndarray
    """Band-passed chest displacement toward the radar."""
    rate_bpm: float
    """The rig's rate over the whole signal (breath counting, spectral peak where it cannot count)."""
    breath_count_bpm: float
    """Breath counting alone (NaN when there are too few breaths)."""
    rate_series_times_s: np.ndarray
    """Centres of the sliding windows."""
    rate_series_bpm: np.ndarray
    selected_bin: int
    selected_range_m: float
    frame_rate_hz: float
    raw_displacement_m: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    """Displacement before band-pass (DC and drift included)."""


def resample_uniform(times_s: np.ndarray, baseband: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Interpolate frames onto an even grid at the median frame period: (times, baseband, rate)."""
    times_s = np.asarray(times_s, dtype=float)
    if times_s.ndim != 1 or times_s.size < 2 or baseband.shape[0] != times_s.size:
        raise RigError("need at least two frames with one time each")
    if np.any(np.diff(times_s) <= 0):
        raise RigError("frame times must increase strictly")
    period = float(np.median(np.diff(times_s)))
    grid = times_s[0] + period * np.arange(int(np.floor((times_s[-1] - times_s[0]) / period + 1e-6)) + 1)
    if grid.size == times_s.size and np.allclose(grid, times_s, atol=period * 0.25):
        return times_s, baseband, 1.0 / period
    real = np.stack([np.interp(grid, times_s, baseband[:, b].real) for b in range(baseband.shape[1])], axis=1)
    imag = np.stack([np.interp(grid, times_s, baseband[:, b].imag) for b in range(baseband.shape[1])], axis=1)
    return grid, (real + 1j * imag).astype(np.complex64), 1.0 / period


def remove_clutter(baseband: np.ndarray) -> np.ndarray:
    """Subtract each bin's time mean: static returns vanish, moving ones remain."""
    return baseband - baseband.mean(axis=0, keepdims=True)


def respiration_band_energy(baseband: np.ndarray, frame_rate_hz: float, band_hz: tuple[float, float]) -> np.ndarray:
    """Per-bin spectral energy of the (clutter-free) slow-time signal inside the breathing band."""
    spectrum = np.fft.fft(baseband * np.hanning(baseband.shape[0])[:, None], axis=0)
    freqs = np.abs(np.fft.fftfreq(baseband.shape[0], d=1.0 / frame_rate_hz))
    in_band = (freqs >= band_hz[0]) & (freqs <= band_hz[1])
    return (np.abs(spectrum[in_band]) ** 2).sum(axis=0)


def select_bins(energy: np.ndarray, range_m: np.ndarray, config: UwbConfig) -> list[int]:
    """Indices of the strongest bins in the range window, at least ``min_separation_m`` apart."""
    candidates = np.flatnonzero((range_m >= config.range_min_m) & (range_m <= config.range_max_m))
    if candidates.size == 0:
        raise RigError(
            f"range window {config.range_min_m}–{config.range_max_m} m holds no bin "
            f"(frames cover {range_m[0]:.2f}–{range_m[-1]:.2f} m)"
        )
    chosen: list[int] = []
    for index in candidates[np.argsort(energy[candidates])[::-1]]:
        if all(abs(range_m[index] - range_m[c]) >= config.min_separation_m for c in chosen):
            chosen.append(int(index))
        if len(chosen) == config.people:
            break
    return sorted(chosen, key=lambda i: range_m[i])


def fit_circle_center(iq: np.ndarray) -> complex:
    """Least-squares (Kasa) circle through the IQ samples; falls back to the mean if degenerate."""
    x, y = iq.real.astype(float), iq.imag.astype(float)
    scale = max(float(np.std(x) + np.std(y)), 1e-30)
    xs, ys = (x - x.mean()) / scale, (y - y.mean()) / scale
    design = np.column_stack([xs, ys, np.ones_like(xs)])
    (a, b, _), *_ = np.linalg.lstsq(design, xs**2 + ys**2, rcond=None)
    center = complex(x.mean() + scale * a / 2, y.mean() + scale * b / 2)
    radius = float(np.median(np.abs(iq - center)))
    spread = float(np.max(np.abs(iq - iq.mean())))
    # An almost straight arc (tiny motion or low SNR) puts the centre far away: the angle
    # about it would be ~0. The mean is then the better reference.
    if not np.isfinite(radius) or radius > 50.0 * max(spread, 1e-30):
        return complex(iq.mean())
    return center


def unwrapped_phase(iq: np.ndarray, center: complex) -> np.ndarray:
    """Angle of the samples about the arc centre, unwrapped over time (rad)."""
    return np.unwrap(np.angle(iq - center))


def phase_to_displacement(phase_rad: np.ndarray, carrier_hz: float) -> np.ndarray:
    """Two-way path: a phase of 4π·d/λ is a displacement d toward the radar (m)."""
    wavelength = SPEED_OF_LIGHT_M_S / carrier_hz
    return (phase_rad - phase_rad[0]) * wavelength / (4.0 * np.pi)


def bandpass(x: np.ndarray, frame_rate_hz: float, band_hz: tuple[float, float], order: int = 2) -> np.ndarray:
    """The pipeline's breathing band-pass (:func:`pipeline.respiration.bandpass`), so both sensors match."""
    return respiration.bandpass(x, frame_rate_hz, band_hz)


def sliding_rates(
    x: np.ndarray, times_s: np.ndarray, frame_rate_hz: float, config: UwbConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Rates in windows of ``window_s`` every ``step_s``: (window centres, bpm), as the LiDAR side computes them."""
    rate_config = respiration.RateConfig(band_hz=config.band_hz, window_s=config.window_s, hop_s=config.step_s,
                                         fs_hz=frame_rate_hz)
    if x.size < int(config.window_s * frame_rate_hz):
        return np.zeros(0), np.zeros(0)
    series = respiration.rate_series(times_s, x, frame_rate_hz, rate_config)
    return np.array([c for c, _ in series]), np.array([r for _, r in series])


def displacement_at_bin(baseband: np.ndarray, index: int, carrier_hz: float) -> np.ndarray:
    """Raw displacement (m) of the reflector in one bin: circle-centred, unwrapped phase."""
    iq = baseband[:, index]
    return phase_to_displacement(unwrapped_phase(iq, fit_circle_center(iq)), carrier_hz)


def respiration_from_baseband(
    times_s: np.ndarray,
    baseband: np.ndarray,
    range_m: np.ndarray,
    carrier_hz: float,
    config: UwbConfig | None = None,
) -> list[UwbRespiration]:
    """Run the whole chain on (T, bins) complex baseband; one result per person, nearest first."""
    config = config or UwbConfig()
    times_s, baseband, rate_hz = resample_uniform(times_s, np.asarray(baseband))
    if times_s[-1] - times_s[0] < 2.0 / config.band_hz[0]:
        raise RigError(
            f"{times_s[-1] - times_s[0]:.1f} s of frames; at least {2.0 / config.band_hz[0]:.0f} s are needed "
            f"to resolve {config.band_hz[0]} Hz"
        )
    energy = respiration_band_energy(remove_clutter(baseband), rate_hz, config.band_hz)
    results = []
    for index in select_bins(energy, np.asarray(range_m), config):
        raw = displacement_at_bin(baseband, index, carrier_hz)
        filtered = bandpass(raw, rate_hz, config.band_hz, config.filter_order)
        centres, rates = sliding_rates(filtered, times_s, rate_hz, config)
        results.append(
            UwbRespiration(
                times_s=times_s,
                displacement_m=filtered,
                rate_bpm=respiration.best_rate_bpm(filtered, rate_hz, config.band_hz),
                breath_count_bpm=respiration.counting_rate_bpm(filtered, rate_hz, config.band_hz),
                rate_series_times_s=centres,
                rate_series_bpm=rates,
                selected_bin=index,
                selected_range_m=float(range_m[index]),
                frame_rate_hz=rate_hz,
                raw_displacement_m=raw,
            )
        )
    return results


# --- benchmark: rig bench uwb -----------------------------------------------------------


@dataclass
class UwbTrial:
    distance_m: float
    true_rate_bpm: float
    seed: int
    rate_bpm: float
    breath_count_bpm: float
    selected_range_m: float
    true_range_m: float

    @property
    def error_bpm(self) -> float:
        return self.rate_bpm - self.true_rate_bpm


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rig bench uwb``."""
    parser.add_argument("--distances", type=float, nargs="+", default=[0.5, 1.0, 2.0, 3.0, 4.0, 5.0],
                        help="radar-to-chest distances (m)")
    parser.add_argument("--rates", type=float, nargs="+", default=[8.0, 15.0, 24.0], help="mean breathing rates (bpm)")
    parser.add_argument("--seeds", type=int, default=2, help="seeds per distance and rate")
    parser.add_argument("--duration", type=float, default=60.0, help="simulated time per trial, s (default 60)")
    parser.add_argument("--rate", type=int, default=17, help="requested X4 frame rate, Hz (1–34)")


add_bench_uwb_arguments = add_arguments


def simulate_trial(distance_m: float, rate_bpm: float, seed: int, duration_s: float, fps: int) -> UwbTrial:
    """Synthesise one trial with the emulator's own synthesis function (no pty) and score it."""
    from drivers.sim.breathing import BreathingConfig
    from drivers.sim.people import Person, PersonConfig
    from drivers.x4m05 import messages as msg
    from drivers.x4m05.emulator import RadarSynthesisConfig, person_targets, synthesize_frames

    rng = np.random.default_rng(seed)
    person = Person(
        PersonConfig(distance_m=2.0, breathing=BreathingConfig(rate_bpm=rate_bpm, chest_pp_mm=float(rng.uniform(4, 10)))),
        floor_y=0.85,
        seed=seed,
    )
    radar_position = person.chest_point(0.0) + person.forward * distance_m
    synthesis = RadarSynthesisConfig(seed=seed)
    frame_rate = msg.actual_frame_rate(fps)
    times = np.arange(int(duration_s * frame_rate)) / frame_rate
    area_start, _, bins = msg.quantise_frame_area(0.3, 5.6)
    range_m = area_start + msg.BIN_LENGTH_M * np.arange(bins)

    targets = [person_targets([person], t, radar_position, synthesis)[0] for t in times]
    ranges = np.array([[tg.range_m] for tg in targets])
    amplitudes = np.array([[tg.amplitude] for tg in targets])
    baseband = synthesize_frames(range_m, ranges, amplitudes, synthesis, rng)
    result = respiration_from_baseband(times, baseband, range_m, synthesis.carrier_hz)[0]
    return UwbTrial(
        distance_m=distance_m,
        true_rate_bpm=person.breathing.mean_rate_bpm(float(times[0]), float(times[-1])),
        seed=seed,
        rate_bpm=result.rate_bpm,
        breath_count_bpm=result.breath_count_bpm,
        selected_range_m=result.selected_range_m,
        true_range_m=float(np.mean(ranges)),
    )


def bench_uwb(args: argparse.Namespace) -> int:
    """``rig bench uwb``: rate error against the scene's truth over radar distances."""
    trials = [
        simulate_trial(d, r, s, args.duration, args.rate)
        for d in args.distances
        for r in args.rates
        for s in range(args.seeds)
    ]
    rows = []
    for d in args.distances:
        group = [t for t in trials if t.distance_m == d]
        spectral = np.array([abs(t.error_bpm) for t in group])
        counted = np.array([abs(t.breath_count_bpm - t.true_rate_bpm) for t in group])
        rows.append({
            "distance_m": d,
            "trials": len(group),
            "mean_abs_error_bpm": float(spectral.mean()),
            "max_abs_error_bpm": float(spectral.max()),
            "within_0_5_bpm": float(np.mean(spectral <= 0.5)),
            "count_mean_abs_error_bpm": float(np.nanmean(counted)) if np.any(np.isfinite(counted)) else None,
            "range_error_m": float(np.mean([abs(t.selected_range_m - t.true_range_m) for t in group])),
        })
    report = {
        "bench": "uwb",
        "method": "emulator synthesis (drivers.x4m05.emulator.synthesize_frames), no pty",
        "duration_s": args.duration,
        "fps_requested": args.rate,
        "rates_bpm": args.rates,
        "seeds": args.seeds,
        "rows": rows,
        "trials": [asdict(t) | {"error_bpm": t.error_bpm} for t in trials],
    }
    if args.json:
        strict_json.emit(report)
        return 0
    _print_table(report)
    return 0


def _print_table(report: dict) -> None:
    from rig import terminal
    from rich.table import Table

    table = Table(title=f"UWB respiration rate error ({report['duration_s']:g} s trials, emulator synthesis)")
    for column in ("distance m", "trials", "mean |err| bpm", "max |err| bpm", "≤0.5 bpm", "count |err| bpm", "range err m"):
        table.add_column(column, justify="right")
    for row in report["rows"]:
        count = row["count_mean_abs_error_bpm"]
        table.add_row(
            f"{row['distance_m']:.1f}", str(row["trials"]), f"{row['mean_abs_error_bpm']:.3f}",
            f"{row['max_abs_error_bpm']:.3f}", f"{row['within_0_5_bpm']:.0%}",
            "–" if count is None else f"{count:.3f}", f"{row['range_error_m']:.3f}",
        )
    terminal.console().print(table)

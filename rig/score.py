"""`rig score`: LiDAR respiration against the UWB reference, per person, on the host timeline.

Steps, each one function, applied in this order by :func:`score_recording`:

1. :func:`read_uwb_stream` – the file's X4M05 baseband frames (``/uwb/baseband``), protobuf
   ``lidar_rig.UwbBasebandFrame`` from the recorder or the JSON fallback with the same fields.
2. :func:`check_overlap` – both streams must share enough of the synchronised timeline.
3. LiDAR respiration: the pipeline (:func:`pipeline.analyze.analyze_frames`) on the depth frames;
   UWB respiration: :func:`pipeline.uwb.respiration_from_baseband` on the overlapping frames.
4. :func:`associate_targets` – which LiDAR target is which radar reflector.
5. :func:`compare_pair` – both band-passed signals on one uniform grid; the same windowed rate
   estimator (:func:`pipeline.respiration.rate_series`) on both, so that a difference in rates is the
   sensors', not the estimators'; rate error, Bland–Altman, Pearson r, lag-aligned waveform correlation.

Both times are ``log_time`` (capture time on the synchronised host timeline), so a residual lag
is the synchronisation error plus the sensors' different views of the chest.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from pipeline import respiration
from pipeline.analyze import AnalysisResult, PipelineConfig, TargetResult, analyze_frames
from pipeline.uwb import UwbConfig, UwbRespiration, respiration_from_baseband
from rig import recording
from rig.errors import RigError
from rig.recording import DepthFrame

TOPIC_UWB = "/uwb/baseband"
UWB_SCHEMA_NAME = "lidar_rig.UwbBasebandFrame"
SCORE_SUFFIX = ".score.json"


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


# -- 1. reading the UWB stream ------------------------------------------------------------------
@dataclass
class UwbStream:
    """The radar frames of one recording, ready for :mod:`pipeline.uwb`."""

    log_time_ns: np.ndarray
    """int64 capture times on the synchronised host timeline."""
    baseband: np.ndarray
    """(frames, bins) complex64."""
    range_m: np.ndarray
    carrier_hz: float
    device_time_us: np.ndarray


def _field(message: Any, name: str) -> Any:
    """A field of a decoded protobuf message or JSON dict, None if absent."""
    if isinstance(message, dict):
        return message.get(name)
    return getattr(message, name, None)


def _decode_uwb_frame(message: Any, where: str) -> tuple[np.ndarray, float, float, float, int]:
    """(iq, range_offset_m, bin_length_m, carrier_hz, device_time_us) of one frame; RigError naming the field."""
    i, q = _field(message, "i"), _field(message, "q")
    if i is None or q is None:
        raise RigError(f"{where}: field 'i' or 'q' missing")
    i, q = np.asarray(list(i), np.float32), np.asarray(list(q), np.float32)
    if i.size == 0 or i.size != q.size:
        raise RigError(f"{where}: field 'i' has {i.size} values and 'q' {q.size}; expected the same, > 0")
    values = []
    for name in ("range_offset_m", "bin_length_m", "carrier_hz"):
        value = _field(message, name)
        if not isinstance(value, (int, float)) or not np.isfinite(value):
            raise RigError(f"{where}: field {name!r} is {value!r}, expected a number")
        values.append(float(value))
    if values[1] <= 0 or values[2] <= 0:
        raise RigError(f"{where}: fields 'bin_length_m' and 'carrier_hz' must be > 0")
    device_us = _field(message, "device_time_us")
    return (i + 1j * q).astype(np.complex64), values[0], values[1], values[2], int(device_us or 0)


def read_uwb_stream(path: Path) -> UwbStream:
    """All ``/uwb/baseband`` frames in log-time order; one-line RigError if there are none or one is bad."""
    info = recording.read_info(path)
    if not info.topics.get(TOPIC_UWB):
        raise RigError(f"{path}: no UWB frames (topic {TOPIC_UWB} missing or empty): nothing to score the LiDAR against")
    times: list[int] = []
    frames: list[np.ndarray] = []
    device_us: list[int] = []
    geometry: tuple[float, float, float] | None = None
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=recording.decoders())
        try:
            for _schema, _channel, message, decoded in reader.iter_decoded_messages(topics=[TOPIC_UWB]):
                where = f"{path}: {TOPIC_UWB} frame {len(frames)}"
                iq, offset, bin_length, carrier, dev = _decode_uwb_frame(decoded, where)
                if geometry is None:
                    geometry = (offset, bin_length, carrier)
                elif not np.allclose(geometry, (offset, bin_length, carrier)) or iq.size != frames[0].size:
                    raise RigError(f"{where}: frame area or carrier changed mid-recording "
                                   f"({frames[0].size} bins from {geometry[0]:.3f} m before, {iq.size} from {offset:.3f} m now)")
                times.append(message.log_time)
                frames.append(iq)
                device_us.append(dev)
        except McapError as exc:
            raise RigError(f"{path}: corrupt MCAP in {TOPIC_UWB} after frame {len(frames)} ({exc})") from exc
        except Exception as exc:  # the decoder factories' own errors (unknown encoding, bad protobuf)
            if isinstance(exc, RigError):
                raise
            raise RigError(f"{path}: {TOPIC_UWB} frame {len(frames)} cannot be decoded ({exc})") from exc
    assert geometry is not None
    log_ns = np.asarray(times, np.int64)
    order = np.argsort(log_ns, kind="stable")
    offset, bin_length, carrier = geometry
    return UwbStream(
        log_time_ns=log_ns[order], baseband=np.stack(frames)[order],
        range_m=offset + bin_length * np.arange(frames[0].size), carrier_hz=carrier,
        device_time_us=np.asarray(device_us, np.int64)[order],
    )


def depth_log_times_ns(path: Path) -> np.ndarray:
    """log_time of every depth frame (no image decoding), to check overlap before the costly pipeline."""
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        try:
            return np.sort(np.fromiter((m.log_time for _s, _c, m in reader.iter_messages(topics=[recording.TOPIC_DEPTH])),
                                       np.int64))
        except McapError as exc:
            raise RigError(f"{path}: corrupt MCAP in {recording.TOPIC_DEPTH} ({exc})") from exc


# -- 2. overlap ---------------------------------------------------------------------------------
def check_overlap(path: Path, lidar_ns: np.ndarray, uwb_ns: np.ndarray, min_overlap_s: float) -> tuple[int, int]:
    """The common [start, end] (ns) of both streams; RigError if they share less than ``min_overlap_s``."""
    if lidar_ns.size < 2:
        raise RigError(f"{path}: {lidar_ns.size} depth frames on {recording.TOPIC_DEPTH}; need at least 2")
    start, end = max(lidar_ns[0], uwb_ns[0]), min(lidar_ns[-1], uwb_ns[-1])
    span = (end - start) * 1e-9

    def clock(ns: int) -> str:
        return f"{(ns - lidar_ns[0]) * 1e-9:+.1f} s"

    streams = (f"LiDAR {clock(lidar_ns[0])}…{clock(lidar_ns[-1])}, UWB {clock(uwb_ns[0])}…{clock(uwb_ns[-1])} "
               f"from the first depth frame")
    if span <= 0:
        raise RigError(f"{path}: LiDAR and UWB streams do not overlap in time ({streams})")
    if span < min_overlap_s:
        raise RigError(f"{path}: LiDAR and UWB streams overlap for only {span:.1f} s ({streams}); "
                       f"scoring needs ≥ {min_overlap_s:g} s")
    return int(start), int(end)


# -- 4. association -----------------------------------------------------------------------------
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


# -- 5. comparing one pair ----------------------------------------------------------------------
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


# -- the whole chain ----------------------------------------------------------------------------
@dataclass
class ScoreReport:
    path: str
    overlap_s: float
    association: str
    lidar_targets: int
    uwb_targets: int
    pairs: list[PairScore]
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        def clean(value: Any) -> Any:
            if isinstance(value, float):
                return None if not np.isfinite(value) else round(value, 4)
            if isinstance(value, list):
                return [clean(v) for v in value]
            if isinstance(value, dict):
                return {k: clean(v) for k, v in value.items()}
            return value

        return clean({**asdict(self), "pairs": [asdict(p) for p in self.pairs]})


def _radar_position(info: recording.RecordingInfo) -> np.ndarray | None:
    """The radar's position in the world frame (the LiDAR at the base's start pose), if recorded.

    From the rig profile's geometry (``rig`` metadata, written by every recording session);
    recordings made before the profile existed carried it in ``scene`` or ``trial`` metadata.
    """
    geometry = info.metadata.get("rig", {}).get("geometry", {})
    candidates = [geometry.get("radar_position_m")] + [info.metadata.get(r, {}).get("radar_position")
                                                        for r in ("scene", "trial")]
    for value in candidates:
        if isinstance(value, list) and len(value) == 3 and all(isinstance(v, (int, float)) for v in value):
            return np.asarray(value, float)
    return None


class _FirstFrame:
    """Passes frames through, keeping the first (its stamp is the LiDAR signal's t = 0)."""

    def __init__(self, frames: Iterator[DepthFrame]) -> None:
        self.frames = frames
        self.first: DepthFrame | None = None

    def __iter__(self) -> Iterator[DepthFrame]:
        for frame in self.frames:
            if self.first is None:
                self.first = frame
            yield frame


def analyze_lidar(path: Path, config: PipelineConfig) -> tuple[AnalysisResult, DepthFrame]:
    """The pipeline over the file's depth frames, and its first frame."""
    frames = _FirstFrame(recording.iter_depth_frames(path, with_truth=config.truth_masks))
    result = analyze_frames(frames, config)
    assert frames.first is not None  # iter_depth_frames raises on a file without depth
    return result, frames.first


@dataclass
class MatchedRespiration:
    """Both sensors' respiration of one recording on the LiDAR's time axis, and who is paired with whom."""

    lidar: AnalysisResult
    first: DepthFrame
    radar: list[UwbRespiration]
    pairs: list[tuple[int, int]]
    """(LiDAR target index, UWB reflector index)."""
    rule: str
    overlap_s: float


def match_respiration(path: str | Path, config: ScoreConfig = ScoreConfig(),
                      lidar: tuple[AnalysisResult, DepthFrame] | None = None) -> MatchedRespiration:
    """Steps 1–4 of scoring: read the UWB stream, check the overlap, run (or take) the LiDAR pipeline,
    run the radar pipeline over the common span and associate targets. One-line RigError when a step
    cannot be done (no UWB, no overlap, no person)."""
    path = Path(path)
    info = recording.read_info(path)
    uwb = read_uwb_stream(path)
    start_ns, end_ns = check_overlap(path, depth_log_times_ns(path), uwb.log_time_ns, config.min_overlap_s)
    result, first = lidar if lidar is not None else analyze_lidar(path, config.pipeline)
    if not result.targets:
        raise RigError(f"{path}: the pipeline found no person in the depth frames; nothing to score")
    keep = (uwb.log_time_ns >= start_ns) & (uwb.log_time_ns <= end_ns)
    uwb_t = (uwb.log_time_ns[keep] - first.stamp_ns) * 1e-9
    uwb_config = UwbConfig(**{**asdict(config.uwb), "people": len(result.targets)})
    radar = respiration_from_baseband(uwb_t, uwb.baseband[keep], uwb.range_m, uwb.carrier_hz, uwb_config)
    positions = [lidar_target_position(t, first) for t in result.targets]
    pairs, rule = associate_targets(positions, [r.selected_range_m for r in radar], _radar_position(info))
    return MatchedRespiration(result, first, radar, pairs, rule, (end_ns - start_ns) * 1e-9)


def score_recording(path: str | Path, config: ScoreConfig = ScoreConfig()) -> ScoreReport:
    """Score one recording's LiDAR respiration against its UWB reference (see the module docstring)."""
    matched = match_respiration(path, config)
    lidar, radar = matched.lidar, matched.radar
    warnings = list(lidar.warnings)
    if len(lidar.targets) != len(radar):
        warnings.append(f"{len(lidar.targets)} LiDAR targets but {len(radar)} UWB reflectors; unpaired ones are not scored")
    scores = [_score_pair(lidar.targets[li], radar[ui], li, ui, config) for li, ui in matched.pairs]
    return ScoreReport(path=str(path), overlap_s=matched.overlap_s, association=matched.rule,
                       lidar_targets=len(lidar.targets), uwb_targets=len(radar), pairs=scores, warnings=warnings)


def _score_pair(target: TargetResult, radar: UwbRespiration, li: int, ui: int, config: ScoreConfig) -> PairScore:
    # The LiDAR's y(t) = ICP − MICP along the optical axis grows as the chest comes toward the camera,
    # as the radar's displacement does toward the radar (both face the person): same sign, no flip.
    metrics = compare_pair(target.micp.t_s, target.micp.signal_m, radar.times_s, radar.displacement_m, config)
    return PairScore(lidar_target=li, uwb_target=ui, uwb_range_m=radar.selected_range_m, **metrics)


# -- simulated UWB for recordings (until the recorder writes them) ------------------------------
def write_uwb_frames(writer: recording.RecordingWriter, scene: Any, start_ns: int, duration_s: float, fps: int = 17,
                     shift_s: float = 0.0, seed: int = 0, area_m: tuple[float, float] = (0.4, 5.0)) -> int:
    """Synthesise the scene's X4M05 frames (the emulator's own synthesis) onto ``/uwb/baseband`` as JSON.

    Frame *k* is captured at true time k / rate + ``shift_s``; its ``log_time`` is that on the host
    timeline of ``start_ns`` (a perfect synchronisation), ``device_time_us`` the radar's drifting
    clock. Fields are those of the recorder's protobuf ``lidar_rig.UwbBasebandFrame``. Returns the count.
    """
    from drivers.sim.clock import DeviceClock
    from drivers.x4m05 import messages as msg
    from drivers.x4m05.emulator import RadarSynthesisConfig, person_targets, synthesize_frames

    frame_rate = msg.actual_frame_rate(fps)
    true_t = np.arange(int(np.floor(duration_s * frame_rate))) / frame_rate + shift_s
    offset, _, bins = msg.quantise_frame_area(*area_m)
    range_m = offset + msg.BIN_LENGTH_M * np.arange(bins)
    synthesis = RadarSynthesisConfig(seed=seed)
    targets = [person_targets(scene.people, float(t), scene.radar_position, synthesis) for t in true_t]
    ranges = np.array([[tg.range_m for tg in frame] for frame in targets])
    amplitudes = np.array([[tg.amplitude for tg in frame] for frame in targets])
    baseband = synthesize_frames(range_m, ranges, amplitudes, synthesis, np.random.default_rng(seed))
    clock = DeviceClock(offset_s=12.5, drift_ppm=20.0)
    schema = {"title": UWB_SCHEMA_NAME, "type": "object"}
    for k, t in enumerate(true_t):
        stamp = start_ns + int(round(t * 1e9))
        device_us = int(round(float(clock.device_time(float(t))) * 1e6))
        writer.write_json(TOPIC_UWB, {
            "timestamp": {"sec": stamp // 1_000_000_000, "nsec": stamp % 1_000_000_000},
            "frame_counter": k, "range_offset_m": float(offset), "bin_length_m": float(msg.BIN_LENGTH_M),
            "carrier_hz": float(synthesis.carrier_hz), "sampling_hz": float(msg.BASEBAND_HZ),
            "i": baseband[k].real.tolist(), "q": baseband[k].imag.tolist(), "device_time_us": device_us,
        }, stamp, publish_time_ns=device_us * 1000, schema=schema)
    return len(true_t)


def add_simulated_uwb(source: str | Path, output: str | Path, shift_s: float = 0.0, fps: int = 17, seed: int = 0) -> Path:
    """Copy a ``rig simulate`` recording to ``output`` with the same scene's UWB frames added.

    The scene is rebuilt from the file's ``trial`` metadata (the simulator is deterministic in its
    seed), so the radar sees exactly the people the LiDAR saw, on the same timeline: frame 0 of the
    depth is scene time 0. ``shift_s`` moves the radar frames in time (to test overlap handling).
    """
    from dataclasses import fields

    from rig.simulate import SimulatedTrial, build_scene

    source, output = Path(source), Path(output)
    info = recording.read_info(source)
    trial = info.metadata.get("trial", {})
    if trial.get("source") != "simulator":
        raise RigError(f"{source}: metadata trial.source is {trial.get('source')!r}; only simulated recordings "
                       "can be given simulated UWB frames")
    if info.topics.get(TOPIC_UWB):
        raise RigError(f"{source}: already has {TOPIC_UWB} frames")
    scene = build_scene(SimulatedTrial(**{f.name: trial[f.name] for f in fields(SimulatedTrial) if f.name in trial}))
    start_ns = int(depth_log_times_ns(source)[0])
    with open(source, "rb") as stream, recording.RecordingWriter(output) as writer:
        reader = make_reader(stream)
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, dict(record.metadata))
        raw = writer._writer  # the underlying mcap Writer: records are copied verbatim, ids remapped
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in channel_ids:
                if schema is not None and schema.id not in schema_ids:
                    schema_ids[schema.id] = raw.register_schema(schema.name, schema.encoding, schema.data)
                channel_ids[channel.id] = raw.register_channel(
                    channel.topic, channel.message_encoding, schema_ids.get(schema.id, 0) if schema else 0,
                    dict(channel.metadata))
            raw.add_message(channel_ids[channel.id], message.log_time, message.data, message.publish_time,
                            message.sequence)
        write_uwb_frames(writer, scene, start_ns, float(trial.get("duration_s", 0.0)), fps=fps, shift_s=shift_s,
                         seed=seed)
    return output


# -- catalog and files --------------------------------------------------------------------------
def score_path(recording_path: Path) -> Path:
    """``<trial>.score.json`` beside ``<trial>.mcap``."""
    return recording_path.with_name(recording_path.stem + SCORE_SUFFIX)


def catalog_scores(report: ScoreReport) -> dict[str, Any]:
    """The summary stored in the catalog: one entry per pair, no per-window series."""
    series = {"window_times_s", "lidar_window_bpm", "uwb_window_bpm"}
    data = report.to_json()
    return {"overlap_s": data["overlap_s"], "association": data["association"],
            "pairs": [{k: v for k, v in p.items() if k not in series} for p in data["pairs"]]}


def _targets(target: str, root: str | None) -> tuple[list[Path], Any]:
    """Recording paths for ``target`` (a file, or a session in the archive) and the archive, if any."""
    from rig.archive import Archive, default_root

    archive_root = Path(root) if root else default_root()
    archive = Archive(archive_root) if (archive_root / "catalog.sqlite").exists() else None
    path = Path(target)
    if path.suffix == ".mcap" or path.exists():
        return [path], archive
    if archive is None:
        raise RigError(f"{target}: no such file, and no archive catalog at {archive_root} to look a session up in")
    return [archive.trial_path(t) for t in archive.trials(session=archive.session(target).id)], archive


def run_score(args: argparse.Namespace) -> int:
    """``rig score FILE|SESSION`` (options declared in rig/cli.py): score, write ``<trial>.score.json``,
    store the summary in the catalog when the file is archived, print a table or ``--json``."""
    defaults = ScoreConfig()
    config = ScoreConfig(pipeline=PipelineConfig(truth_masks=args.truth_masks),
                         window_s=args.window or defaults.window_s, hop_s=args.hop or defaults.hop_s)
    paths, archive = _targets(args.target, getattr(args, "root", None))
    reports = []
    for path in paths:
        report = score_recording(path, config)
        data = report.to_json()
        score_path(path).write_text(json.dumps(data, indent=1))
        trial = archive.find_trial(path) if archive is not None else None
        if trial is not None:
            archive.set_scores(trial.id, catalog_scores(report))
        reports.append(data)
        if not args.json:
            _print_report(report, stored=trial is not None)
    if args.json:
        print(json.dumps(reports[0] if len(reports) == 1 else {"reports": reports}))
    return 0


def _print_report(report: ScoreReport, stored: bool) -> None:
    from rich.console import Console
    from rich.table import Table

    def num(value: float, digits: int = 2) -> str:
        return "–" if not np.isfinite(value) else f"{value:.{digits}f}"

    # One column per person, one row per metric: stays readable in an 80-column terminal.
    table = Table(title=f"{Path(report.path).name}: LiDAR (MICP) vs UWB, {report.overlap_s:.0f} s in common, "
                        f"association: {report.association}")
    table.add_column("metric")
    for p in report.pairs:
        table.add_column(f"LiDAR {p.lidar_target} ↔ UWB {p.uwb_target}", justify="right")
    rows = [
        ("UWB range, m", lambda p: num(p.uwb_range_m)),
        ("rate LiDAR / UWB, bpm", lambda p: f"{num(p.lidar_rate_bpm)} / {num(p.uwb_rate_bpm)}"),
        ("windowed |error|, bpm", lambda p: num(p.rate_error_bpm, 3)),
        ("windowed relative error, %", lambda p: num(p.relative_error_pct)),
        ("Bland–Altman bias, bpm", lambda p: num(p.bias_bpm, 3)),
        ("95 % limits of agreement, bpm", lambda p: f"{num(p.loa_low_bpm)} … {num(p.loa_high_bpm)}"),
        ("Pearson r of windowed rates", lambda p: num(p.rate_pearson_r, 3)),
        ("waveform r (at lag / at 0)", lambda p: f"{num(p.waveform_r, 3)} / {num(p.waveform_r_zero_lag, 3)}"),
        ("lag (LiDAR later), s", lambda p: num(p.lag_s, 3)),
        ("rate windows", lambda p: str(p.windows)),
    ]
    for label, cell in rows:
        table.add_row(label, *(cell(p) for p in report.pairs))
    console = Console()
    console.print(table)
    for warning in report.warnings:
        console.print(f"warning: {warning}")
    console.print(f"wrote {score_path(Path(report.path))}" + ("; scores stored in the catalog" if stored else ""))


__all__ = ["ScoreConfig", "ScoreReport", "PairScore", "score_recording", "write_uwb_frames", "read_uwb_stream",
           "associate_targets", "compare_pair", "lagged_correlation", "bland_altman", "TOPIC_UWB"]

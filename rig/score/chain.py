"""The scoring chain of one recording: streams → overlap → both pipelines → association → metrics.

Steps, applied in this order by :func:`score_recording`:

1. :func:`rig.score.streams.read_uwb_stream` – the file's X4M05 baseband frames.
2. :func:`check_overlap` – both streams must share enough of the synchronised timeline.
3. LiDAR respiration: the pipeline (:func:`pipeline.analyze.analyze_frames`) on the depth frames;
   UWB respiration: :func:`pipeline.uwb.respiration_from_baseband` on the overlapping frames.
4. :func:`rig.score.metrics.associate_targets` – which LiDAR target is which radar reflector.
5. :func:`rig.score.metrics.compare_pair` – rate error, Bland–Altman, Pearson r, lag-aligned
   waveform correlation.

Both times are ``log_time`` (capture time on the synchronised host timeline), so a residual lag
is the synchronisation error plus the sensors' different views of the chest.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.analyze import AnalysisResult, PipelineConfig, TargetResult, analyze_frames
from pipeline.uwb import UwbConfig, UwbRespiration, respiration_from_baseband
from rig import recording
from rig.errors import RigError
from rig.format import topics
from rig.recording import DepthFrame
from rig.score.metrics import PairScore, ScoreConfig, associate_targets, compare_pair, lidar_target_position
from rig.score.streams import depth_log_times_ns, read_uwb_stream


def check_overlap(path: Path, lidar_ns: np.ndarray, uwb_ns: np.ndarray, min_overlap_s: float) -> tuple[int, int]:
    """The common [start, end] (ns) of both streams; RigError if they share less than ``min_overlap_s``."""
    if lidar_ns.size < 2:
        raise RigError(f"{path}: {lidar_ns.size} depth frames on {topics.DEPTH}; need at least 2")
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


@dataclass
class ScoreReport:
    path: str
    overlap_s: float
    association: str
    lidar_targets: int
    uwb_targets: int
    pairs: list[PairScore]
    warnings: list[str] = field(default_factory=list)
    tracking: list[dict[str, int]] = field(default_factory=list)
    """Per scored LiDAR target: frames registered, re-seeds, failed frames, RoI points (the quality gates' input)."""
    lag_note: str = ""
    """Why the LiDAR waveform runs later than the UWB one (see :func:`lag_note`)."""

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


def analyze_lidar(path: Path, config: PipelineConfig, parallel: bool = True,
                  segmenter: Any = None) -> tuple[AnalysisResult, DepthFrame]:
    """The pipeline over the file's depth frames, and its first frame. ``parallel=False`` keeps it to one
    thread (a Dask worker that owns one core); ``segmenter`` reuses an already opened model."""
    frames = _FirstFrame(recording.iter_depth_frames(path, with_truth=config.truth_masks))
    result = analyze_frames(frames, config, segmenter=segmenter, parallel=parallel)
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
                      lidar: tuple[AnalysisResult, DepthFrame] | None = None, parallel: bool = True,
                      segmenter: Any = None) -> MatchedRespiration:
    """Steps 1–4 of scoring: read the UWB stream, check the overlap, run (or take) the LiDAR pipeline,
    run the radar pipeline over the common span and associate targets. One-line RigError when a step
    cannot be done (no UWB, no overlap, no person). ``parallel`` and ``segmenter``: as :func:`analyze_lidar`."""
    path = Path(path)
    info = recording.read_info(path)
    uwb = read_uwb_stream(path)
    start_ns, end_ns = check_overlap(path, depth_log_times_ns(path), uwb.log_time_ns, config.min_overlap_s)
    result, first = lidar if lidar is not None else analyze_lidar(path, config.pipeline, parallel, segmenter)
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
    return score_matched(path, match_respiration(path, config), config)


def score_matched(path: str | Path, matched: MatchedRespiration, config: ScoreConfig = ScoreConfig()) -> ScoreReport:
    """Step 5 on respiration already matched (a caller that also writes the pipeline outputs keeps ``matched``)."""
    lidar, radar = matched.lidar, matched.radar
    warnings = list(lidar.warnings)
    if len(lidar.targets) != len(radar):
        warnings.append(f"{len(lidar.targets)} LiDAR targets but {len(radar)} UWB reflectors; unpaired ones are not scored")
    scores = [_score_pair(lidar.targets[li], radar[ui], li, ui, config) for li, ui in matched.pairs]
    tracking = [{"target": li, "frames_total": lidar.frames, "frames": lidar.targets[li].frames,
                 "reseeds": lidar.targets[li].reseeds, "failed_frames": lidar.targets[li].failed_frames,
                 "roi_points": lidar.targets[li].roi_points} for li, _ui in matched.pairs]
    return ScoreReport(path=str(path), overlap_s=matched.overlap_s, association=matched.rule,
                       lidar_targets=len(lidar.targets), uwb_targets=len(radar), pairs=scores, warnings=warnings,
                       tracking=tracking, lag_note=lag_note(recording.read_info(Path(path))))


def lag_note(info: recording.RecordingInfo) -> str:
    """The LiDAR–UWB lag is physics, not timing: say so, with the scene's own number in simulation.

    Measured (``rig bench sync --end-to-end``): every stream's log_time is within 1 ms of the true
    capture time, and both band-passes are zero-phase (``sosfiltfilt``), so neither timestamps nor
    filter group delay make the 0.1–0.2 s. The radar ranges the chest (the reflector nearest it);
    the LiDAR's y(t) = ICP − MICP comes from the chest *and abdomen* RoI, and the abdomen moves
    later than the chest in thoraco-abdominal breathing. A 40 s simulated trial: the scene's
    abdomen lags its chest by 0.25 s (ratio 0.8), chest + w·abdomen lags the chest by 0.04 s
    (w = 0.25) to 0.16 s (w = 2); the score measured 0.09 s. (Before the L515 clock fix, late
    depth log_times added 20–60 ms: the 0.12–0.18 s of the demo.)
    """
    people = info.metadata.get("scene", {}).get("people")
    lags = sorted({round(float(p["breathing"]["abdomen_lag_s"]), 3) for p in people or []
                   if isinstance(p, dict) and isinstance(p.get("breathing"), dict)
                   and isinstance(p["breathing"].get("abdomen_lag_s"), (int, float))})
    scene = (f"; in this simulated scene the abdomen moves {', '.join(f'{v:g}' for v in lags)} s after the chest"
             if lags else "")
    return ("a positive lag is expected: the radar sees the chest, the LiDAR's RoI the chest and the abdomen, "
            "which moves later than the chest" + scene + ", so LiDAR lags by a fraction of that; "
            "timestamps (sync error < 1 ms) and the zero-phase filters add none")


def _score_pair(target: TargetResult, radar: UwbRespiration, li: int, ui: int, config: ScoreConfig) -> PairScore:
    # The LiDAR's y(t) = ICP − MICP along the optical axis grows as the chest comes toward the camera,
    # as the radar's displacement does toward the radar (both face the person): same sign, no flip.
    metrics = compare_pair(target.micp.t_s, target.micp.signal_m, radar.times_s, radar.displacement_m, config)
    return PairScore(lidar_target=li, uwb_target=ui, uwb_range_m=radar.selected_range_m, **metrics)

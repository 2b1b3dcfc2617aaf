"""Depth-image enhancement (paper III.E, Table I): person masks from raw depth, from CLAHE depth
and from the aligned colour image (the reference) at 1–4 m.

Each distance is one trial recorded with the colour camera on (this protocol only). After the
trial is scored, :func:`evaluate_trial` compares the masks on frames spread over the recording
(``pipeline.segmentation_eval.evaluate_masks``: details lost %, environment %) and adds the
Table I column "Rel. error < 5 %" for both inputs by scoring the recording a second time with
raw-depth segmentation (the first score used CLAHE, the pipeline's default). The result is stored
in the trial's catalog scores under ``segmentation``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocols.api import CommonParams, Person, RigAPI, TrialConditions, standard_trial
from rig.errors import RigError
from rig.format import topics

DESCRIPTION = "masks from raw depth, CLAHE depth and colour (reference) at 1–4 m, Table I metrics (paper III.E)"
REL_ERROR_LIMIT_PCT = 5.0


@dataclass
class SegmentationParams(CommonParams):
    distances_m: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0)
    speed_m_s: float = 0.20
    """The paper's typical condition; 0 records the person still."""
    eval_frames: int = 10
    """Frames, spread evenly over the trial, on which the masks are compared."""


def segmentation_eval_available() -> str | None:
    """None when ``pipeline.segmentation_eval`` can be imported, else why not (one line)."""
    try:
        from pipeline import segmentation_eval  # noqa: F401
    except ImportError as exc:
        return f"pipeline.segmentation_eval is not available ({exc})"
    return None


def run(rig: RigAPI, p: SegmentationParams) -> None:
    who = rig.participants[0]
    analyses = [lambda path, conditions, report: evaluate_trial(path, conditions, report, p.eval_frames)]
    for d in p.distances_m:
        standard_trial(rig, f"segmentation_{d:g}m", [Person(who, d)], p.speed_m_s, p.span_m, p.trial_s,
                       p.countdown_s, setup=f"seat {who} at {d:g} m facing the LiDAR, press Enter",
                       color=True, analyses=analyses)


def paired_frames(path: Path, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` (depth m, aligned colour rgb) pairs spread over the recording (depth and colour share log_time)."""
    from mcap.reader import make_reader

    from rig import recording

    colour: dict[int, np.ndarray] = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=recording.decoders())
        for _schema, _channel, message, img in reader.iter_decoded_messages(topics=[topics.COLOR]):
            colour[message.log_time] = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width, 3)
    if not colour:
        raise RigError(f"{path}: no colour frames on {topics.COLOR}; the segmentation protocol records colour")
    depth = [f for f in recording.iter_depth_frames(path, with_truth=False) if f.stamp_ns in colour]
    if not depth:
        raise RigError(f"{path}: no depth frame has a colour frame of the same capture")
    picks = np.unique(np.linspace(0, len(depth) - 1, min(count, len(depth))).round().astype(int))
    return [(depth[i].depth_m, colour[depth[i].stamp_ns]) for i in picks]


def _mean_metrics(results: list[dict[str, Any]], key: str) -> dict[str, float]:
    names = ("details_lost_pct", "environment_pct")
    return {n: round(float(np.mean([r[key][n] for r in results])), 3) for n in names}


def raw_depth_relative_error(path: Path) -> float:
    """The respiration relative error (%) when the masks come from raw (not CLAHE) depth."""
    from pipeline.analyze import PipelineConfig
    from rig.score import ScoreConfig, score_recording

    pipeline = PipelineConfig()
    raw = dataclasses.replace(pipeline, segmentation=dataclasses.replace(pipeline.segmentation, use_clahe=False))
    try:
        report = score_recording(path, ScoreConfig(pipeline=raw))
    except RigError:
        return float("inf")  # no person found from raw depth: as bad as it gets
    return report.pairs[0].relative_error_pct if report.pairs else float("inf")


def evaluate_trial(path: Path, conditions: TrialConditions, report: dict[str, Any], eval_frames: int) -> dict[str, Any]:
    """Table I for one distance: mean mask metrics over the sampled frames, and rel. error < 5 % for both inputs."""
    from pipeline.segmentation_eval import evaluate_masks
    from pipeline.segmentation_model import PersonSegmenter

    segmenter = PersonSegmenter()
    results = [evaluate_masks(depth, rgb, segmenter) for depth, rgb in paired_frames(path, eval_frames)]
    pairs = report.get("pairs") or []
    clahe_rel = pairs[0].get("relative_error_pct") if pairs else None
    clahe_rel = float("inf") if clahe_rel is None else float(clahe_rel)
    raw_rel = raw_depth_relative_error(path)
    return {"segmentation": {
        "distance_m": conditions.distance_m,
        "frames": len(results),
        "reference": results[0].get("reference", "color"),
        "raw": {**_mean_metrics(results, "raw"), "rel_err_pct": _finite(raw_rel),
                "rel_err_below_5pct": raw_rel < REL_ERROR_LIMIT_PCT},
        "clahe": {**_mean_metrics(results, "clahe"), "rel_err_pct": _finite(clahe_rel),
                  "rel_err_below_5pct": clahe_rel < REL_ERROR_LIMIT_PCT},
    }}


def _finite(value: float) -> float | None:
    return round(value, 3) if np.isfinite(value) else None

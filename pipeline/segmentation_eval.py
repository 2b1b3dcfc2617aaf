"""Table I of the paper (III.E): is depth enhancement (CLAHE) necessary for person segmentation?

A depth-based person mask, from raw or CLAHE-enhanced depth, is compared with
a reference mask of the same person, at two stages (:data:`STAGES`):

* *model*: the network's own mask, its probability thresholded — what the paper's Table I compares;
* *final*: the rig's mask, that mask split into 3-D instances and completed over the depth surface.
  The split drops leaks and false detections and the completion fills missed parts, which can
  hide a difference between raw and CLAHE input that the network's own output shows.

Both are one frame's (no temporal averaging). The metrics:

* *Details Lost*: reference pixels missing from the depth-based mask, as % of the reference;
* *Environment*: depth-mask pixels outside the reference (room, furniture), as % of the reference.

The paper's reference is the RGB model's mask of the aligned colour image;
with the simulator the exact truth (its instance labels) is available too.
At the final stage only the instance that overlaps the reference person best
is scored, so that a mask leaking onto a chair or desk counts as environment,
while a separate false detection elsewhere (which tracking would treat as
another target) does not; at the model stage the whole thresholded mask is.
*Rel. error < 5 %* asks whether the respiration rate from the whole pipeline,
with raw or CLAHE input, stays within 5 % of the truth (the same trials for both stages).
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from typing import Any

import cv2
import numpy as np

from pipeline.segmentation import SegmentationConfig, person_mask, segment_probability, split_instances
from rig import strict_json
from rig.errors import RigError

VARIANTS: dict[str, bool] = {"raw": False, "clahe": True}
"""Table I's two columns per metric: the paper's "Origin" (raw depth) and "Enhanced" (CLAHE), → use_clahe."""

REL_ERR_LIMIT_PCT = 5.0

STAGES: dict[str, str] = {
    "model": "the model's own mask: its probability >= threshold on one frame; no instance split, no completion, "
             "no temporal averaging (what the paper's Table I compares)",
    "final": "the rig's final mask: that mask split into 3-D instances and completed by depth, the instance "
             "overlapping the reference best (one frame, no temporal averaging)",
}
"""The two mask stages Table I is reported at; ``final`` is the one the rig tracks (and trials store)."""

_BOTH_PASS, _ONLY_CLAHE_PASSES = {"raw": True, "clahe": True}, {"raw": False, "clahe": True}
PAPER_TABLE_I: list[dict[str, Any]] = [
    {"distance_m": 1, "raw": {"details_lost_pct": 3.285, "environment_pct": 3.115},
     "clahe": {"details_lost_pct": 2.219, "environment_pct": 2.034}, "rel_err_below_5pct": _BOTH_PASS},
    {"distance_m": 2, "raw": {"details_lost_pct": 7.684, "environment_pct": 8.530},
     "clahe": {"details_lost_pct": 13.739, "environment_pct": 5.281}, "rel_err_below_5pct": _BOTH_PASS},
    {"distance_m": 3, "raw": {"details_lost_pct": 18.878, "environment_pct": 19.296},
     "clahe": {"details_lost_pct": 11.548, "environment_pct": 7.940}, "rel_err_below_5pct": _ONLY_CLAHE_PASSES},
    {"distance_m": 4, "raw": {"details_lost_pct": 21.653, "environment_pct": 90.315},
     "clahe": {"details_lost_pct": 13.071, "environment_pct": 5.682}, "rel_err_below_5pct": _ONLY_CLAHE_PASSES},
]
"""The paper's Table I (iPhone 13 Pro Max, one participant), for comparison in the benchmark."""


@dataclass(frozen=True)
class MaskEvalConfig:
    segmentation: SegmentationConfig = SegmentationConfig()
    """The pipeline's segmentation settings; ``use_clahe`` is overridden per variant."""
    valid_depth_only: bool = True
    """Score only pixels with a depth return: a no-return pixel gives no point to the cloud whichever mask
    holds it, so it is neither a lost detail nor environment (the depth mask drops such pixels by design)."""


# ------------------------------------------------------------------ metrics ---


def _require_same_shape(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if array.shape[:2] != shape:
        raise RigError(f"{name}: shape {array.shape} does not match depth_m's {shape} (align it to depth first)")


def details_lost_pct(depth_mask: np.ndarray, reference: np.ndarray) -> float:
    """Share (%) of the reference person's pixels the depth-based mask misses."""
    _require_same_shape("depth mask", depth_mask, reference.shape)
    ref = int(np.count_nonzero(reference))
    if ref == 0:
        raise RigError("reference mask: no person pixels to compare against")
    return 100.0 * np.count_nonzero(reference & ~depth_mask) / ref


def environment_pct(depth_mask: np.ndarray, reference: np.ndarray) -> float:
    """Depth-mask pixels outside the reference person, as % of the reference's size (can exceed 100)."""
    _require_same_shape("depth mask", depth_mask, reference.shape)
    ref = int(np.count_nonzero(reference))
    if ref == 0:
        raise RigError("reference mask: no person pixels to compare against")
    return 100.0 * np.count_nonzero(depth_mask & ~reference) / ref


def mask_scores(depth_mask: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """Both Table I metrics of one depth-based mask."""
    return {"details_lost_pct": details_lost_pct(depth_mask, reference),
            "environment_pct": environment_pct(depth_mask, reference)}


# ------------------------------------------------------- reference masks ---


def _best_overlap(candidates: list[np.ndarray], target: np.ndarray) -> np.ndarray | None:
    """The candidate sharing the most pixels with ``target``; None if none touches it."""
    if not candidates:
        return None
    overlaps = [int(np.count_nonzero(c & target)) for c in candidates]
    best = int(np.argmax(overlaps))
    return candidates[best] if overlaps[best] > 0 else None


def _components(mask: np.ndarray) -> list[np.ndarray]:
    """8-connected components of a binary mask, largest first."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    order = np.argsort(-stats[1:, cv2.CC_STAT_AREA]) + 1
    return [labels == k for k in order]


def truth_person(truth_mask: np.ndarray) -> np.ndarray:
    """The person a truth mask shows: a bool mask as is; in a label image (0 = background), the largest label."""
    if truth_mask.dtype == bool:
        return truth_mask.copy()
    if not np.issubdtype(truth_mask.dtype, np.integer):
        raise RigError(f"truth_mask: expected bool or integer labels, got {truth_mask.dtype}")
    labels, counts = np.unique(truth_mask[truth_mask > 0], return_counts=True)
    if not len(labels):
        return np.zeros(truth_mask.shape, bool)
    return truth_mask == labels[int(np.argmax(counts))]


def _color_as_float_rgb(color_rgb: np.ndarray) -> np.ndarray:
    """rgb8 or float RGB in [0, 1] → what the segmenter takes (float32 H×W×3)."""
    if color_rgb.ndim != 3 or color_rgb.shape[2] != 3:
        raise RigError(f"color_rgb: expected an H×W×3 RGB image, got shape {color_rgb.shape}")
    if color_rgb.dtype == np.uint8:
        return color_rgb.astype(np.float32) * np.float32(1.0 / 255.0)
    if np.issubdtype(color_rgb.dtype, np.floating):
        return np.clip(color_rgb, 0.0, 1.0).astype(np.float32)
    raise RigError(f"color_rgb: expected uint8 or float in [0, 1], got {color_rgb.dtype}")


def color_reference(color_rgb: np.ndarray, segmenter, threshold: float, hint: np.ndarray | None = None) -> np.ndarray:
    """The paper's ground truth: the RGB model's mask of the aligned colour image, one person of it.

    The person is the component overlapping ``hint`` (the truth) best, else the largest component.
    """
    mask = segmenter.predict(_color_as_float_rgb(color_rgb)) >= threshold
    parts = _components(mask)
    if hint is not None and hint.any():
        chosen = _best_overlap(parts, hint)
        return chosen if chosen is not None else np.zeros(mask.shape, bool)
    return parts[0] if parts else np.zeros(mask.shape, bool)


# ------------------------------------------------------ depth-based masks ---


@dataclass
class DepthMask:
    """One variant's depth-based segmentation of a frame."""

    model_mask: np.ndarray
    """The thresholded model output before the instance split (what the paper's Fig. 13 shows)."""
    instances: list[np.ndarray]
    """The pipeline's person instances (split_instances), largest first."""


def depth_masks(depth_m: np.ndarray, segmenter, config: SegmentationConfig,
                intrinsics: np.ndarray | None = None) -> dict[str, DepthMask]:
    """Raw-depth and CLAHE segmentation of one frame, exactly as the pipeline does it (one frame, no averaging)."""
    out = {}
    for variant, use_clahe in VARIANTS.items():
        cfg = replace(config, use_clahe=use_clahe)
        probability = segment_probability(depth_m, segmenter, cfg)
        mask = person_mask(probability, depth_m, cfg)
        out[variant] = DepthMask(mask, split_instances(mask, depth_m, cfg, probability, intrinsics))
    return out


def score_variants(masks: dict[str, DepthMask], reference: np.ndarray, valid: np.ndarray) -> dict[str, dict[str, Any]]:
    """Table I metrics of each variant at both stages.

    Per variant: the final stage's (its best-overlapping instance) at the top level, where trials'
    stored scores read them, and the model stage's (its whole thresholded mask) under ``model``.
    """
    scores = {}
    for variant, dm in masks.items():
        instance = _best_overlap(dm.instances, reference)
        instance = np.zeros(reference.shape, bool) if instance is None else instance & valid
        model = dm.model_mask & valid
        scores[variant] = {**mask_scores(instance, reference), "pixels": int(np.count_nonzero(instance)),
                           "model": {**mask_scores(model, reference), "pixels": int(np.count_nonzero(model))}}
    return scores


def stage_rows(rows: list[dict], stage: str) -> list[dict]:
    """Per-frame rows of :func:`evaluate_masks` with each variant's metrics from ``stage``, for :func:`table_one`."""
    if stage not in STAGES:
        raise RigError(f"stage: expected one of {', '.join(STAGES)}, got {stage!r}")
    if stage == "final":
        return rows
    out = []
    for i, row in enumerate(rows):
        try:
            out.append({**row, **{v: row[v]["model"] for v in VARIANTS}})
        except (KeyError, TypeError):
            raise RigError(f"rows[{i}]: no model-stage scores ('<variant>.model')") from None
    return out


def stage_tables(rows: list[dict]) -> dict[str, list[dict]]:
    """Table I of per-frame rows at each stage: ``{"model": [...], "final": [...]}``."""
    return {stage: table_one(stage_rows(rows, stage)) for stage in STAGES}


def _check_depth(depth_m: np.ndarray) -> None:
    if not isinstance(depth_m, np.ndarray) or depth_m.ndim != 2 or not np.issubdtype(depth_m.dtype, np.floating):
        raise RigError(f"depth_m: expected a 2-D float array in metres, got "
                       f"{getattr(depth_m, 'shape', type(depth_m))} {getattr(depth_m, 'dtype', '')}".rstrip())


def evaluate_masks(depth_m: np.ndarray, color_rgb: np.ndarray | None, segmenter, truth_mask: np.ndarray | None = None,
                   config: MaskEvalConfig = MaskEvalConfig(), *, intrinsics: np.ndarray | None = None) -> dict[str, Any]:
    """Details Lost and Environment of raw-depth and CLAHE masks of one frame, at both stages (:func:`score_variants`).

    Reference: the model's mask of ``color_rgb`` (aligned to depth) when given,
    else ``truth_mask`` (bool, or instance labels). ``intrinsics`` enables the
    pipeline's metric person-size check in the instance split.
    """
    _check_depth(depth_m)
    truth = None
    if truth_mask is not None:
        _require_same_shape("truth_mask", truth_mask, depth_m.shape)
        truth = truth_person(np.asarray(truth_mask))
    if color_rgb is not None:
        _require_same_shape("color_rgb", color_rgb, depth_m.shape)
        reference, kind = color_reference(color_rgb, segmenter, config.segmentation.threshold, truth), "color"
    elif truth is not None:
        reference, kind = truth, "truth"
    else:
        raise RigError("evaluate_masks: no reference — give color_rgb (aligned colour image) or truth_mask")
    valid = depth_m > 0 if config.valid_depth_only else np.ones(depth_m.shape, bool)
    reference = reference & valid
    if not reference.any():
        raise RigError(f"{kind} reference: no person pixels with depth in this frame")
    scores = score_variants(depth_masks(depth_m, segmenter, config.segmentation, intrinsics), reference, valid)
    return {**scores, "reference": kind, "reference_pixels": int(np.count_nonzero(reference))}


# ------------------------------------------------------------------ Table I ---


def _row_value(row: dict, index: int, variant: str, metric: str) -> float:
    try:
        return float(row[variant][metric])
    except (KeyError, TypeError, ValueError):
        raise RigError(f"rows[{index}]: missing or non-numeric '{variant}.{metric}'") from None


def _passes(row: dict, variant: str) -> bool | None:
    """A row's Rel. error < 5 % verdict: given directly, or from its relative error; None if neither."""
    if isinstance(row.get("rel_err_below_5pct"), dict) and variant in row["rel_err_below_5pct"]:
        return bool(row["rel_err_below_5pct"][variant])
    if isinstance(row.get("rel_err_pct"), dict) and variant in row["rel_err_pct"]:
        return float(row["rel_err_pct"][variant]) < REL_ERR_LIMIT_PCT
    return None


def table_one(rows: list[dict]) -> list[dict]:
    """Per-frame (or per-seed) results → Table I rows: medians per distance, nearest first.

    Rel. error < 5 % passes when more than half of the distance's rows pass (a tie fails);
    the median relative error is kept too where rows carry ``rel_err_pct``.
    """
    by_distance: dict[float, list[tuple[int, dict]]] = {}
    for i, row in enumerate(rows):
        if not isinstance(row, dict) or "distance_m" not in row:
            raise RigError(f"rows[{i}]: missing 'distance_m'")
        by_distance.setdefault(float(row["distance_m"]), []).append((i, row))
    table = []
    for distance, group in sorted(by_distance.items()):
        out: dict[str, Any] = {"distance_m": distance, "n": len(group)}
        for variant in VARIANTS:
            out[variant] = {m: float(np.median([_row_value(r, i, variant, m) for i, r in group]))
                            for m in ("details_lost_pct", "environment_pct")}
        verdicts = {v: [p for _, r in group if (p := _passes(r, v)) is not None] for v in VARIANTS}
        out["rel_err_below_5pct"] = {v: (sum(ps) > len(ps) / 2 if ps else None) for v, ps in verdicts.items()}
        errors = {v: [float(r["rel_err_pct"][v]) for _, r in group
                      if isinstance(r.get("rel_err_pct"), dict) and v in r["rel_err_pct"]] for v in VARIANTS}
        out["rel_err_pct"] = {v: (float(np.median(e)) if e else None) for v, e in errors.items()}
        table.append(out)
    return table


def _mark(verdict: bool | None) -> str:
    return "-" if verdict is None else ("✓" if verdict else "✗")


def format_table_one(rows: list[dict]) -> str:
    """Table I rows as plain text in the paper's layout (Origin = raw depth, Enhanced = CLAHE)."""
    header = [("Distance", "(m)"), ("Details Lost (%)", "Origin"), ("", "Enhanced"), ("Environment (%)", "Origin"),
              ("", "Enhanced"), ("Rel. error < 5%", "Origin"), ("", "Enhanced")]
    body = []
    for r in rows:
        below = r.get("rel_err_below_5pct") or {}
        body.append([f"{r['distance_m']:g}",
                     f"{r['raw']['details_lost_pct']:.3f}", f"{r['clahe']['details_lost_pct']:.3f}",
                     f"{r['raw']['environment_pct']:.3f}", f"{r['clahe']['environment_pct']:.3f}",
                     _mark(below.get("raw")), _mark(below.get("clahe"))])
    widths = [max(len(h[0]), len(h[1]), *(len(b[k]) for b in body)) for k, h in enumerate(header)]
    lines = ["  ".join(h[0].ljust(w) for h, w in zip(header, widths)).rstrip(),
             "  ".join(h[1].ljust(w) for h, w in zip(header, widths)).rstrip()]
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths)) for b in body]
    return "\n".join(lines)


# --------------------------------------------------------- respiration rate ---


def rate_with_masks(frames: Iterable, use_clahe: bool, segmenter=None, truth_bbox: tuple[int, int, int, int] | None = None,
                    config: Any = None) -> float:
    """The pipeline's respiration rate (bpm) with raw-depth or CLAHE masks; NaN if it reports no such target.

    The target is the one whose first box overlaps ``truth_bbox`` best (default: the first frame's
    simulator truth when frames carry it), else the longest-tracked one.
    """
    from pipeline.analyze import PipelineConfig, analyze_frames, target_in_box

    base = config or PipelineConfig(baselines=False)
    cfg = replace(base, segmentation=replace(base.segmentation, use_clahe=use_clahe))
    first: list = []

    def remember_first(stream: Iterable) -> Iterable:
        for frame in stream:
            if not first:
                first.append(frame)
            yield frame

    result = analyze_frames(remember_first(frames), cfg, segmenter, parallel=False)
    if truth_bbox is None and first and first[0].truth:
        truth_bbox = first[0].truth[0].get("bbox_px")
    if truth_bbox is not None:
        target = target_in_box(result.targets, truth_bbox)
    else:
        target = max(result.targets, key=lambda t: t.frames, default=None)
    return float("nan") if target is None else float(target.micp.rate_bpm)


# ---------------------------------------------------------------- benchmark ---


@dataclass(frozen=True)
class SegtableCase:
    """One simulated trial of the benchmark: a person at one distance, the base moving."""

    distance_m: float
    seed: int
    frames: int = 5
    """Frames scored for the mask metrics, spread evenly over the trial."""
    trial_s: float = 30.0
    """Length of the trial, s; its rate is measured only if ``rate``."""
    fps: float = 10.0
    speed_m_s: float = 0.2
    rate: bool = True
    color_reference: bool = True


def _sensor_frame(scene, sensor, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth as the L515 delivers it (quantised to its unit), the truth labels, and the aligned colour image.

    The L515 simulator's colour camera is co-located with the depth camera (zero extrinsics), so its
    image aligned to depth is its colour synthesis rendered with the depth camera's geometry.
    """
    from drivers.l515.simulator import color_image

    rendered = scene.render(sensor, t)
    depth = sensor.to_raw(rendered.depth_m).astype(np.float32) * np.float32(sensor.depth_unit_m)
    ideal = scene.render(sensor, t, ideal=True)
    return depth, rendered.instances, color_image(ideal.depth_m, ideal.instances)


def _trial_rate_errors(case: SegtableCase, scene, sensor, segmenter) -> dict[str, Any]:
    """Relative rate error (%) of raw and CLAHE masks over the case's trial; 100 % where no rate came out."""
    from rig.simulate import iter_simulated_frames

    n = math.floor(case.trial_s * case.fps)
    truth = scene.people[0].breathing.mean_rate_bpm(0.0, n / case.fps)
    errors, estimates, failures = {}, {}, {}
    for variant, use_clahe in VARIANTS.items():
        try:
            bpm = rate_with_masks(iter_simulated_frames(scene, sensor, case.fps, case.trial_s), use_clahe, segmenter)
        except (RigError, ValueError) as exc:  # a pipeline failure on this trial counts as a failed rate
            bpm, failures[variant] = float("nan"), f"{type(exc).__name__}: {exc}"
        estimates[variant] = None if not math.isfinite(bpm) else bpm
        errors[variant] = 100.0 if not math.isfinite(bpm) else min(abs(bpm - truth) / truth * 100.0, 100.0)
    return {"truth_bpm": truth, "estimates_bpm": estimates, "rel_err_pct": errors, "failures": failures}


def run_segtable_case(case: SegtableCase) -> dict[str, Any]:
    """Mask metrics of a few frames (against truth and colour references) and the trial's rate errors."""
    from drivers.sim.scene import scene_for_trial
    from drivers.sim.sensors import L515
    from pipeline.segmentation_model import PersonSegmenter

    segmenter = PersonSegmenter()
    scene = scene_for_trial(case.distance_m, case.speed_m_s, 1, None, seed=case.seed)
    truth_rows, color_rows, color_missing = [], [], 0
    for k in range(case.frames):  # masks first: cheap, and they fail early if something is wrong
        depth, labels, color = _sensor_frame(scene, L515, k * case.trial_s / case.frames)
        extra = {"distance_m": case.distance_m, "seed": case.seed, "frame": k}
        truth_rows.append({**evaluate_masks(depth, None, segmenter, labels, intrinsics=L515.intrinsics), **extra})
        if case.color_reference:
            try:
                color_rows.append({**evaluate_masks(depth, color, segmenter, labels, intrinsics=L515.intrinsics),
                                   **extra})
            except RigError:  # the RGB model saw no person in the synthetic colour image: no reference
                color_missing += 1
    rate = _trial_rate_errors(case, scene, L515, segmenter) if case.rate else None
    if rate is not None:
        for row in truth_rows + color_rows:
            row["rel_err_pct"] = rate["rel_err_pct"]
    return {"case": asdict(case), "rate": rate, "truth_rows": truth_rows, "color_rows": color_rows,
            "color_reference_missing": color_missing}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rig bench segtable``."""
    parser.add_argument("--distances", type=float, nargs="+", default=[1, 2, 3, 4], help="person distances, m (default 1 2 3 4)")
    parser.add_argument("--seeds", type=int, default=2, help="simulated trials per distance (default 2)")
    parser.add_argument("--frames", type=int, default=5, help="frames scored per trial for the mask metrics (default 5)")
    parser.add_argument("--rate-trial-s", type=float, default=30.0,
                        help="length of each trial whose rate is measured, s (default 30; 0 skips the rate column)")
    parser.add_argument("--rate", type=float, default=10.0, help="frame rate of the rate trials, Hz (default 10)")
    parser.add_argument("--speed", type=float, default=0.2, help="base speed, m/s (default 0.2)")
    parser.add_argument("--no-color", action="store_true", help="skip the colour-image reference")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel worker processes")


def _cases(args: argparse.Namespace) -> list[SegtableCase]:
    if args.seeds < 1 or args.frames < 1 or args.rate_trial_s < 0 or args.rate <= 0:
        raise RigError("--seeds and --frames must be ≥ 1, --rate-trial-s ≥ 0 and --rate > 0")
    if any(d <= 0 for d in args.distances):
        raise RigError(f"--distances: must be positive metres, got {args.distances}")
    rate = args.rate_trial_s > 0
    return [SegtableCase(distance_m=float(d), seed=1000 * s + int(round(d * 10)), frames=args.frames,
                         trial_s=args.rate_trial_s if rate else 30.0, fps=args.rate, speed_m_s=args.speed, rate=rate,
                         color_reference=not args.no_color)
            for d in args.distances for s in range(args.seeds)]


def _run_all(cases: list[SegtableCase], jobs: int) -> list[dict[str, Any]]:
    from rig.progress import progress_bar

    results = []
    with progress_bar("bench segtable", len(cases)) as advance:
        if jobs > 1 and len(cases) > 1:
            os.environ.setdefault("OMP_NUM_THREADS", "1")
            with ProcessPoolExecutor(max_workers=min(jobs, len(cases))) as pool:
                for r in pool.map(run_segtable_case, cases):
                    results.append(r)
                    advance()
        else:
            for c in cases:
                results.append(run_segtable_case(c))
                advance()
    return results


def bench_segtable(args: argparse.Namespace) -> int:
    """``rig bench segtable``: the paper's Table I on simulated L515 trials."""
    results = _run_all(_cases(args), args.jobs)
    report = {
        "sensor": "l515 (simulated)",
        "speed_m_s": args.speed,
        "stages": STAGES,
        "reference_truth": {"tables": stage_tables([r for res in results for r in res["truth_rows"]])},
        "reference_color": ({"tables": stage_tables([r for res in results for r in res["color_rows"]])}
                            if not args.no_color else None),
        "paper": PAPER_TABLE_I,
        "color_reference_missing_frames": sum(res["color_reference_missing"] for res in results),
        "trials": [{"case": res["case"], "rate": res["rate"]} for res in results],
    }
    if args.json:
        strict_json.emit(report)
    else:
        _print_report(report)
    return 0


def _rich_table(title: str, rows: list[dict], with_rate: bool):
    from rich.table import Table

    table = Table(title=title)
    table.add_column("Distance (m)", justify="right")
    for metric in ("Details Lost (%)", "Environment (%)") + (("Rel. error < 5%",) if with_rate else ()):
        table.add_column(f"{metric}\nOrigin", justify="right")
        table.add_column(f"{metric}\nEnhanced", justify="right")
    for r in rows:
        cells = [f"{r['distance_m']:g}", f"{r['raw']['details_lost_pct']:.3f}", f"{r['clahe']['details_lost_pct']:.3f}",
                 f"{r['raw']['environment_pct']:.3f}", f"{r['clahe']['environment_pct']:.3f}"]
        if with_rate:
            errs = r.get("rel_err_pct") or {}
            cells += [f"{_mark(r['rel_err_below_5pct'].get(v))} {errs[v]:.1f}" if errs.get(v) is not None
                      else _mark(r["rel_err_below_5pct"].get(v)) for v in VARIANTS]
        table.add_row(*cells)
    return table


def _print_report(report: dict) -> None:
    from rig import terminal

    console = terminal.console()
    titles = {"model": "model's own masks (thresholded network output, no split/completion — as in the paper)",
              "final": "rig's final masks (instance split + depth completion)"}
    for stage, title in titles.items():
        console.print(_rich_table(f"Table I — {title}; simulated L515, reference = simulator truth "
                                  "(Rel. error: whole pipeline, verdict and median %)",
                                  report["reference_truth"]["tables"][stage], with_rate=True))
    if report["reference_color"] is not None:
        console.print(f"colour reference: {report['color_reference_missing_frames']} frame(s) without a person "
                      "in the model's mask of the colour image, left out")
        for stage, title in titles.items():
            console.print(_rich_table(f"Table I — {title}; reference = model mask of the simulated aligned colour "
                                      "image (a synthetic depth/person encoding, not a photograph)",
                                      report["reference_color"]["tables"][stage], with_rate=False))
    console.print(_rich_table("Table I as published (iPhone 13 Pro Max)", report["paper"], with_rate=True))
    for trial in report["trials"]:
        rate = trial["rate"]
        if rate and rate["failures"]:
            console.print(f"d={trial['case']['distance_m']:g} m seed {trial['case']['seed']}: {rate['failures']}")


__all__ = ["MaskEvalConfig", "STAGES", "evaluate_masks", "stage_rows", "stage_tables", "table_one", "format_table_one",
           "rate_with_masks", "details_lost_pct", "environment_pct", "add_arguments", "bench_segtable", "PAPER_TABLE_I"]

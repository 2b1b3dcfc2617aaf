"""`rig bench projection`: the paper's two open questions, measured on people turned from the camera.

1. Onto which axis is the ICP − MICP difference projected: the camera's z (the
   paper), the RoI surface's normal, or the difference's own principal axis
   (pipeline/projection.py)?
2. Does the automatic RoI do as well as one an operator draws by hand?

Each simulated trial (one person at ``--distance``, turned by a yaw, the base
moving at a speed) is analysed once per RoI choice; every projection is scored
from the same per-frame translations, so ICP runs once per trial and RoI. The
"manual" RoI emulates an operator: a rectangle on the reference frame over the
chest and abdomen, the simulator's true torso front projected into the image.
Scores: relative rate error against the scene's true mean rate, the Pearson
correlation of y(t) with the true chest + abdomen motion (both band-passed),
and the angle of each axis from the person's true forward direction.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from rig import strict_json
from rig.errors import RigError

YAWS_DEG = (0.0, 15.0, 30.0, 45.0, 60.0)
SPEEDS_M_S = (0.0, 0.1, 0.2)
ROI_KINDS = ("auto", "manual")
FAILED_PCT = 100.0
"""Relative error charged when an option gives no rate (no person found, no signal)."""
TIE_PCT = 0.1
"""Paired rate errors closer than this count as a tie in the verdict."""
VARIANTS = ("z", "normal", "principal", "oracle", "normal_raw", "principal_raw")
"""Scored per trial and RoI; the first three are ``PipelineConfig.projection``'s options (see :func:`variants`)."""
TABLE_VARIANTS = VARIANTS[:4]
MANUAL_HALF_WIDTH_M = 0.12
"""Half width of the operator's rectangle across the torso front: the chest, not the arms."""


@dataclass(frozen=True)
class Case:
    yaw_deg: float
    speed_m_s: float
    distance_m: float
    seed: int
    rate_bpm: float
    duration_s: float
    fps: float
    truth_masks: bool = False
    sensor: str = "l515"


def build_scene(case: Case) -> Any:
    """One person turned by ``yaw_deg``, otherwise as ``scene_for_trial``'s one-person set-up."""
    from drivers.sim.breathing import BreathingConfig
    from drivers.sim.motion import BackAndForth, Disturbance
    from drivers.sim.people import PersonConfig
    from drivers.sim.scene import Scene, SceneConfig

    rng = np.random.default_rng(case.seed)
    person = PersonConfig(pseudonym="S01", distance_m=case.distance_m, yaw_deg=case.yaw_deg,
                          breathing=BreathingConfig(rate_bpm=case.rate_bpm, chest_pp_mm=float(rng.uniform(4, 10))))
    motion = (BackAndForth(case.speed_m_s, span_m=0.5, disturbance=Disturbance(seed=case.seed))
              if case.speed_m_s > 0 else None)
    return Scene(SceneConfig(people=[person], motion=motion, seed=case.seed))


def camera_from_world(scene: Any, t: float) -> np.ndarray:
    """4 × 4 camera-from-world transform of the device at time ``t``."""
    return np.linalg.inv(scene.motion.pose(t))


def manual_rect(scene: Any, sensor: Any, t: float) -> tuple[int, int, int, int]:
    """The rectangle (u0, v0, u1, v1) an operator would draw over the chest and abdomen on the frame at ``t``:
    the true torso front, from the top of the chest zone to the bottom of the abdomen zone and
    ±``MANUAL_HALF_WIDTH_M`` across, projected into the image."""
    from drivers.sim.people import ABDOMEN_HEIGHT_M, CHEST_HEIGHT_M, ZONE_HALF_HEIGHT_M

    person = scene.people[0]
    chest = person.chest_point(t)
    down = np.array([0.0, 1.0, 0.0])  # world y points down
    across = np.cross(down, person.forward)
    across /= np.linalg.norm(across)
    scale = person.config.scale
    top, bottom = -ZONE_HALF_HEIGHT_M * scale, (CHEST_HEIGHT_M - ABDOMEN_HEIGHT_M + ZONE_HALF_HEIGHT_M) * scale
    corners = np.array([chest + s * MANUAL_HALF_WIDTH_M * across + dy * down for s in (-1, 1) for dy in (top, bottom)])
    cam = corners @ camera_from_world(scene, t)[:3, :3].T + camera_from_world(scene, t)[:3, 3]
    u = sensor.fx * cam[:, 0] / cam[:, 2] + sensor.cx
    v = sensor.fy * cam[:, 1] / cam[:, 2] + sensor.cy
    u0, u1 = int(np.clip(np.floor(u.min()), 0, sensor.width - 1)), int(np.clip(np.ceil(u.max()), 0, sensor.width - 1))
    v0, v1 = int(np.clip(np.floor(v.min()), 0, sensor.height - 1)), int(np.clip(np.ceil(v.max()), 0, sensor.height - 1))
    return u0, v0, u1, v1


def _rel_err(estimate: float | None, truth: float) -> float:
    if estimate is None or not math.isfinite(estimate):
        return FAILED_PCT
    return min(abs(estimate - truth) / truth * 100.0, FAILED_PCT)


def _correlation(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    norm = float(np.linalg.norm(a) * np.linalg.norm(b))
    return float(a @ b / norm) if norm > 0 else float("nan")


def variants(target: Any, forward_cam: np.ndarray, config: Any) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(axis, ICP, MICP translations) of every variant scored: the pipeline's projections as it runs them,
    ``oracle`` (the person's true forward axis, referred to the RoI centroid: what the best axis estimate
    could do), and ``normal_raw``/``principal_raw`` (those axes on the raw, unreferred translations)."""
    from pipeline import projection

    raw = (target.icp_translation, target.micp_translation)
    referred = tuple(projection.refer(t, r, target.roi_centroid) for t, r in
                     ((target.icp_translation, target.icp_rotation), (target.micp_translation, target.micp_rotation)))
    out = {name: (target.axes[name], *(raw if name == "z" else referred)) for name in projection.PROJECTIONS}
    out["oracle"] = (projection.orient(forward_cam, target.roi_centroid), *referred)
    out["normal_raw"] = (target.axes["normal"], *raw)
    out["principal_raw"] = (projection.principal_axis(target.t_s, raw[0] - raw[1], target.roi_centroid, config.rate), *raw)
    return out


def score_projections(target: Any, scene: Any, t_ref: float, config: Any) -> dict[str, dict]:
    """Rate error, waveform correlation and axis angle of every variant from one analysed target."""
    from pipeline import projection, respiration

    person = scene.people[0]
    truth_rate = person.breathing.mean_rate_bpm(float(target.t_s[0]), float(target.t_s[-1]))
    forward_cam = camera_from_world(scene, t_ref)[:3, :3] @ person.forward
    out = {}
    for name, (axis, icp, micp) in variants(target, forward_cam, config).items():
        y = respiration.eq4_signal(projection.project(icp, axis), projection.project(micp, axis), signed=config.signed)
        est = respiration.estimate(target.t_s, y, config.rate)
        if len(est.t_s) >= 16:
            motion = person.breathing.chest(est.t_s) + person.breathing.abdomen(est.t_s)
            r = _correlation(est.signal_m, respiration.bandpass(motion, config.rate.fs_hz, config.rate.band_hz))
        else:
            r = float("nan")
        out[name] = {"rate_bpm": est.rate_bpm, "truth_bpm": truth_rate, "rel_err_pct": _rel_err(est.rate_bpm, truth_rate),
                     "r": r, "amplitude_mm": float(np.std(est.signal_m) * 1e3) if len(est.signal_m) else float("nan"),
                     "axis": [float(x) for x in axis], "axis_from_forward_deg": projection.angle_deg(axis, forward_cam)}
    return out


def run_case(case: Case) -> dict:
    """Simulate one trial, analyse it once per RoI choice, and score every projection of each."""
    from drivers.sim.sensors import SENSORS
    from pipeline.analyze import PipelineConfig, analyze_frames, target_in_box
    from pipeline.roi import RoiSpec
    from rig.simulate import iter_simulated_frames

    sensor = SENSORS[case.sensor]
    scene = build_scene(case)
    base = PipelineConfig(truth_masks=case.truth_masks, baselines=False)
    t_ref = (base.reference_after_frames - 1) / case.fps  # the person is seen from the first frame
    rect = manual_rect(scene, sensor, t_ref)
    truth_bbox = scene.truth(0.0, scene.render(sensor, 0.0, ideal=True).instances)[0]["bbox_px"]
    rois = {"auto": RoiSpec(), "manual": RoiSpec(kind="rect", rect=rect)}
    out: dict[str, Any] = {"case": asdict(case), "manual_rect_px": list(rect), "roi": {}}
    for kind in ROI_KINDS:
        config = PipelineConfig(truth_masks=case.truth_masks, baselines=False, roi=rois[kind])
        result = analyze_frames(iter_simulated_frames(scene, sensor, case.fps, case.duration_s), config, parallel=False)
        target = target_in_box(result.targets, truth_bbox)
        if target is None:
            scores = {name: {"rate_bpm": None, "rel_err_pct": FAILED_PCT, "r": None, "amplitude_mm": None,
                             "axis": None, "axis_from_forward_deg": None} for name in VARIANTS}
        else:
            scores = score_projections(target, scene, t_ref, config)
        out["roi"][kind] = {"found": target is not None, "roi_points": target.roi_points if target else None,
                            "reseeds": target.reseeds if target else None, "warnings": result.warnings,
                            "projections": scores}
    return out


def make_cases(yaws: list[float], speeds: list[float], distance_m: float, seeds: int, duration_s: float,
               fps: float, truth_masks: bool, first_seed: int = 0) -> list[Case]:
    cases = []
    for yaw in yaws:
        for v in speeds:
            for s in range(first_seed, first_seed + seeds):
                rng = np.random.default_rng([int(round(yaw)), int(round(v * 100)), s])
                cases.append(Case(yaw, v, distance_m, seed=1000 * s + int(round(yaw)) * 10 + int(round(v * 100)),
                                  rate_bpm=float(rng.uniform(8, 24)), duration_s=duration_s, fps=fps,
                                  truth_masks=truth_masks))
    return cases


def _options(names: tuple[str, ...] = VARIANTS) -> list[tuple[str, str]]:
    return [(roi, p) for roi in ROI_KINDS for p in names]


def _median(values: list[float | None]) -> float:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.median(finite)) if finite else float("nan")


def _paired(results: list[dict], option: tuple[str, str], baseline: tuple[str, str]) -> dict:
    """Trial by trial against ``baseline``: wins/ties/losses in rate error, median differences."""
    d_err, d_r, wins, losses = [], [], 0, 0
    for res in results:
        a = res["roi"][option[0]]["projections"][option[1]]
        b = res["roi"][baseline[0]]["projections"][baseline[1]]
        diff = a["rel_err_pct"] - b["rel_err_pct"]
        d_err.append(diff)
        wins += diff < -TIE_PCT
        losses += diff > TIE_PCT
        if a["r"] is not None and b["r"] is not None and math.isfinite(a["r"]) and math.isfinite(b["r"]):
            d_r.append(a["r"] - b["r"])
    return {"wins": int(wins), "losses": int(losses), "ties": len(results) - int(wins) - int(losses),
            "median_err_diff_pct": _median(d_err), "median_r_diff": _median(d_r)}


def _clear_win(p: dict, option: dict, baseline: dict, trials: int) -> bool:
    """An option beats the baseline clearly when its median error is lower, it is better in at least half the
    trials and in twice as many as it is worse, and its waveform correlates no worse."""
    return (option["median_rel_err_pct"] < baseline["median_rel_err_pct"] and 2 * p["wins"] >= trials
            and p["wins"] >= 2 * max(p["losses"], 1) and not p["median_r_diff"] < 0)


def summarise(results: list[dict]) -> dict:
    options = _options()
    cells = []
    groups: dict[tuple[float, float], list[dict]] = {}
    for res in results:
        groups.setdefault((res["case"]["yaw_deg"], res["case"]["speed_m_s"]), []).append(res)
    for (yaw, v), rs in sorted(groups.items()):
        for roi, p in options:
            scores = [r["roi"][roi]["projections"][p] for r in rs]
            cells.append({"yaw_deg": yaw, "speed_m_s": v, "roi": roi, "projection": p,
                          "median_rel_err_pct": _median([s["rel_err_pct"] for s in scores]),
                          "median_r": _median([s["r"] for s in scores]),
                          "median_axis_from_forward_deg": _median([s["axis_from_forward_deg"] for s in scores])})
    summary = {}
    for roi, p in options:
        scores = [r["roi"][roi]["projections"][p] for r in results]
        summary[f"{roi}/{p}"] = {"roi": roi, "projection": p,
                                 "median_rel_err_pct": _median([s["rel_err_pct"] for s in scores]),
                                 "mean_rel_err_pct": float(np.mean([s["rel_err_pct"] for s in scores])),
                                 "trials_over_5pct": int(sum(s["rel_err_pct"] > 5.0 for s in scores)),
                                 "median_r": _median([s["r"] for s in scores]),
                                 "median_amplitude_mm": _median([s["amplitude_mm"] for s in scores]),
                                 "median_axis_from_forward_deg": _median([s["axis_from_forward_deg"] for s in scores])}
    from pipeline.projection import PROJECTIONS

    # Projection: each option against z on the same RoI (the default's decision is on the automatic RoI).
    paired = {f"{roi}/{p}": _paired(results, (roi, p), (roi, "z"))
              for roi in ROI_KINDS for p in VARIANTS if p != "z"}
    paired["manual/z"] = _paired(results, ("manual", "z"), ("auto", "z"))
    lines, winners = [], []
    for roi in ROI_KINDS:
        base = f"{roi}/z"
        wins = [f"{roi}/{p}" for p in PROJECTIONS if p != "z"
                and _clear_win(paired[f"{roi}/{p}"], summary[f"{roi}/{p}"], summary[base], len(results))]
        winners += wins
        best = min((f"{roi}/{p}" for p in PROJECTIONS), key=lambda k: (summary[k]["median_rel_err_pct"],
                                                                       summary[k]["mean_rel_err_pct"]))
        lines.append(f"projection on the {roi} RoI: " + (
            f"{', '.join(wins)} beat{'s' if len(wins) == 1 else ''} z clearly" if wins else
            f"nothing beats z clearly (lowest median error {best} {summary[best]['median_rel_err_pct']:.2f} %, "
            f"z {summary[base]['median_rel_err_pct']:.2f} %)"))
    roi_win = _clear_win(paired["manual/z"], summary["manual/z"], summary["auto/z"], len(results))
    roi_loss = _clear_win(_paired(results, ("auto", "z"), ("manual", "z")), summary["auto/z"], summary["manual/z"],
                          len(results))
    pm = paired["manual/z"]
    lines.append(f"RoI (z): manual {summary['manual/z']['median_rel_err_pct']:.2f} % vs auto "
                 f"{summary['auto/z']['median_rel_err_pct']:.2f} % median error, manual better in {pm['wins']} trials, "
                 f"worse in {pm['losses']}: " + ("the hand-drawn RoI is clearly better" if roi_win else
                                                 "the automatic RoI is clearly better" if roi_loss else "no clear difference"))
    default = next((w for w in winners if w.startswith("auto/")), None)
    lines.append(f"default: {'switch to ' + default.split('/')[1] if default else 'keep z'}")
    verdict = {"projection_winners": winners, "manual_roi_clearly_better": roi_win,
               "auto_roi_clearly_better": roi_loss, "default_projection": default.split("/")[1] if default else "z",
               "lines": lines}
    return {"cells": cells, "summary": summary, "paired": paired, "verdict": verdict, "cases": results}


def _floats(text: str, flag: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise RigError(f"{flag} {text!r}: expected comma-separated numbers") from exc
    if not values or not all(math.isfinite(v) for v in values):
        raise RigError(f"{flag} {text!r}: expected comma-separated finite numbers")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--yaws", default="0,15,30,45,60",
                        help="how far the person is turned from facing the camera, degrees, comma-separated (default 0,15,30,45,60)")
    parser.add_argument("--speeds", default="0,0.1,0.2", help="base speeds, m/s, comma-separated (default 0,0.1,0.2)")
    parser.add_argument("--distance", type=float, default=2.0, help="distance to the person's back, m (default 2)")
    parser.add_argument("--seeds", type=int, default=1, help="trials per yaw × speed (default 1)")
    parser.add_argument("--first-seed", type=int, default=0,
                        help="index of the first trial seed (another run's --seeds continues where it stopped)")
    parser.add_argument("--duration", type=float, default=30.0, help="per trial, s (default 30)")
    parser.add_argument("--rate", type=float, default=10.0, help="frames analysed per second, Hz (default 10)")
    parser.add_argument("--truth-masks", action="store_true",
                        help="the simulator's person masks instead of the segmentation model")
    parser.add_argument("--jobs", type=int, default=1, help="parallel worker processes (default 1)")
    parser.add_argument("--log", default=None,
                        help="append each trial's result to this JSON-lines file as it finishes (kept if interrupted)")
    parser.add_argument("--replay", default=None, metavar="LOG",
                        help="summarise the trials of an earlier --log file instead of simulating (the grid flags are ignored)")


def _replay(path: str) -> list[dict]:
    """The trials of a ``--log`` file (one JSON object a line; a line cut off by an interrupt is skipped)."""
    import json
    from pathlib import Path

    if not Path(path).is_file():
        raise RigError(f"--replay {path}: no such file")
    results = []
    for line in Path(path).read_text().splitlines():
        try:
            results.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    if not results:
        raise RigError(f"--replay {path}: no trials in it")
    return results


def _report(results: list[dict]) -> dict:
    results = sorted(results, key=lambda r: (r["case"]["yaw_deg"], r["case"]["speed_m_s"], r["case"]["seed"]))
    report = summarise(results)
    cases = [r["case"] for r in results]
    report["config"] = {"yaws_deg": sorted({c["yaw_deg"] for c in cases}),
                        "speeds_m_s": sorted({c["speed_m_s"] for c in cases}),
                        "distance_m": cases[0]["distance_m"], "trials": len(cases),
                        "duration_s": cases[0]["duration_s"], "rate_hz": cases[0]["fps"],
                        "truth_masks": cases[0]["truth_masks"]}
    return report


def bench_projection(args: argparse.Namespace) -> int:
    from rig.bench.runner import run_cases
    from rig.simulate import SimulatedTrial

    if args.replay:
        report = _report(_replay(args.replay))
        strict_json.emit(report) if args.json else _print_tables(report)
        return 0

    yaws, speeds = _floats(args.yaws, "--yaws"), _floats(args.speeds, "--speeds")
    if not all(0 <= y <= 90 for y in yaws):
        raise RigError(f"--yaws {args.yaws}: each in 0–90 deg")
    if args.seeds < 1 or args.jobs < 1 or args.first_seed < 0:
        raise RigError("--seeds and --jobs must be ≥ 1, --first-seed ≥ 0")
    for v in speeds:  # the simulator's own limits, one clear line each
        SimulatedTrial(speed_m_s=v, distance_m=args.distance, duration_s=args.duration, rate_hz=args.rate).validate()
    cases = make_cases(yaws, speeds, args.distance, args.seeds, args.duration, args.rate, args.truth_masks,
                       args.first_seed)
    results = run_cases("bench projection", cases, run_case, args.jobs, args.log)
    report = _report(results)
    if args.json:
        strict_json.emit(report)
    else:
        _print_tables(report)
    return 0


def _fmt(value: float | None, spec: str) -> str:
    return "—" if value is None or not math.isfinite(value) else format(value, spec)


def _print_tables(report: dict) -> None:
    from rich.table import Table

    from rig import terminal

    options = _options(TABLE_VARIANTS)
    console = terminal.console()
    table = Table(title="Rate error % / waveform r per yaw × speed (RoI/projection) — simulated L515, "
                        f"{report['config']['distance_m']:g} m")
    table.add_column("yaw deg", justify="right")
    table.add_column("speed m/s", justify="right")
    for roi, p in options:
        table.add_column(f"{roi}/{p}", justify="right")
    by_cell: dict[tuple, dict] = {}
    for c in report["cells"]:
        by_cell.setdefault((c["yaw_deg"], c["speed_m_s"]), {})[(c["roi"], c["projection"])] = c
    for (yaw, v), row in by_cell.items():
        table.add_row(f"{yaw:g}", f"{v:g}", *(f"{_fmt(row[o]['median_rel_err_pct'], '.2f')} / "
                                               f"{_fmt(row[o]['median_r'], '.2f')}" for o in options))
    console.print(table)
    angles = Table(title="Axis angle from the person's true forward direction, deg (median over speeds and seeds)")
    angles.add_column("yaw deg", justify="right")
    for roi, p in options:
        angles.add_column(f"{roi}/{p}", justify="right")
    for yaw in sorted({c["yaw_deg"] for c in report["cells"]}):
        row = [c for c in report["cells"] if c["yaw_deg"] == yaw]
        angles.add_row(f"{yaw:g}", *(_fmt(_median([c["median_axis_from_forward_deg"] for c in row
                                                    if (c["roi"], c["projection"]) == o]), ".1f") for o in options))
    console.print(angles)
    summary = Table(title="Summary over all trials (better/worse: paired against z on the same RoI; manual/z "
                          "against auto/z)")
    for col in ("RoI/projection", "median err %", "mean err %", "trials > 5 %", "median r", "amp. mm", "better", "worse",
                "median Δerr pp", "median Δr"):
        summary.add_column(col, justify="right")
    for key, s in report["summary"].items():
        pr = report["paired"].get(key)
        summary.add_row(key, _fmt(s["median_rel_err_pct"], ".2f"), _fmt(s["mean_rel_err_pct"], ".2f"),
                        str(s["trials_over_5pct"]), _fmt(s["median_r"], ".3f"), _fmt(s["median_amplitude_mm"], ".3f"),
                        *((str(pr["wins"]), str(pr["losses"]), _fmt(pr["median_err_diff_pct"], "+.2f"),
                           _fmt(pr["median_r_diff"], "+.3f")) if pr else ("—",) * 4))
    console.print(summary)
    for line in report["verdict"]["lines"]:
        console.print(f"verdict: {line}")

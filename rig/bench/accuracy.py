"""`rig bench accuracy`: respiration-rate error over the simulated speed × distance grid.

For each cell (base speed × distance) several seeded trials with different
breathing rates are simulated and run through the full pipeline, segmentation
model included; MICP is scored against the scene's true mean rate next to the
paper's two baselines (ICP translation alone, direct RoI depth). Goal: MICP
median relative error < 2 %, every cell up to 4 m < 5 %, and MICP better than
both baselines at ≥ 10 cm/s.
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass

import numpy as np

from rig import strict_json

SPEEDS_CM_S = (0, 5, 10, 15, 20, 30)
DISTANCES_M = (1, 2, 3, 4, 5)
QUICK_SPEEDS_CM_S = (0, 10, 20)
QUICK_DISTANCES_M = (1, 2, 4)
METHODS = ("micp", "icp", "direct")
FAILED_PCT = 100.0
"""Relative error charged when a method gives no rate (no person found, no signal)."""


@dataclass(frozen=True)
class Case:
    speed_cm_s: float
    distance_m: float
    seed: int
    rate_bpm: float
    duration_s: float
    fps: float
    sensor: str = "l515"


def _rel_err(estimate: float | None, truth: float) -> float:
    if estimate is None or not math.isfinite(estimate):
        return FAILED_PCT
    return min(abs(estimate - truth) / truth * 100.0, FAILED_PCT)


def run_case(case: Case) -> dict:
    """Simulate one trial, analyse it, and score every method against the truth."""
    from drivers.sim.scene import scene_for_trial
    from drivers.sim.sensors import SENSORS
    from pipeline.analyze import PipelineConfig, analyze_frames, target_in_box
    from rig.simulate import iter_simulated_frames

    scene = scene_for_trial(case.distance_m, case.speed_cm_s / 100.0, 1, case.rate_bpm, seed=case.seed)
    frames = iter_simulated_frames(scene, SENSORS[case.sensor], case.fps, case.duration_s)
    result = analyze_frames(frames, PipelineConfig(), parallel=False)
    truth = scene.people[0].breathing.mean_rate_bpm(0.0, math.floor(case.duration_s * case.fps) / case.fps)
    truth_bbox = scene.truth(0.0, scene.render(SENSORS[case.sensor], 0.0, ideal=True).instances)[0]["bbox_px"]
    target = target_in_box(result.targets, truth_bbox)
    est = {
        "micp": target.micp.rate_bpm if target else None,
        "micp_eq4_abs": target.micp_abs.rate_bpm if target else None,
        "icp": target.icp_only.rate_bpm if target and target.icp_only else None,
        "direct": target.direct.rate_bpm if target and target.direct else None,
    }
    return {
        "case": case.__dict__, "truth_bpm": truth, "estimates_bpm": est,
        "rel_err_pct": {m: _rel_err(v, truth) for m, v in est.items()},
        "reseeds": target.reseeds if target else None, "targets": len(result.targets),
        "frames_without_person": result.frames_without_person,
    }


def make_cases(quick: bool, seeds: int, duration_s: float, fps: float) -> list[Case]:
    speeds, distances = (QUICK_SPEEDS_CM_S, QUICK_DISTANCES_M) if quick else (SPEEDS_CM_S, DISTANCES_M)
    cases = []
    for v in speeds:
        for d in distances:
            for s in range(seeds):
                rng = np.random.default_rng([int(v), int(d * 10), s])
                cases.append(Case(v, d, seed=1000 * s + int(v) * 10 + int(d), rate_bpm=float(rng.uniform(8, 24)),
                                  duration_s=duration_s, fps=fps))
    return cases


def summarise(results: list[dict]) -> dict:
    cells: dict[tuple[float, float], list[dict]] = {}
    for r in results:
        cells.setdefault((r["case"]["speed_cm_s"], r["case"]["distance_m"]), []).append(r)
    out_cells = []
    for (v, d), rs in sorted(cells.items()):
        for m in METHODS + ("micp_eq4_abs",):
            out_cells.append({"speed_cm_s": v, "distance_m": d, "method": m,
                              "median_rel_err_pct": float(np.median([r["rel_err_pct"][m] for r in rs])),
                              "max_rel_err_pct": float(np.max([r["rel_err_pct"][m] for r in rs]))})
    summary = {}
    for m in METHODS + ("micp_eq4_abs",):
        errs = [r["rel_err_pct"][m] for r in results]
        upto4 = [c["median_rel_err_pct"] for c in out_cells if c["method"] == m and c["distance_m"] <= 4]
        moving = [c["median_rel_err_pct"] for c in out_cells if c["method"] == m and c["speed_cm_s"] >= 10]
        summary[m] = {"median_rel_err_pct": float(np.median(errs)),
                      "max_rel_err_pct_upto_4m": float(np.max(upto4)) if upto4 else None,
                      "median_rel_err_pct_moving": float(np.median(moving)) if moving else None}
    goals = {
        "micp_median_below_2pct": summary["micp"]["median_rel_err_pct"] < 2.0,
        "micp_every_cell_upto_4m_below_5pct": (summary["micp"]["max_rel_err_pct_upto_4m"] or 0) < 5.0,
        "micp_beats_baselines_at_10cm_s_and_faster": all(
            summary["micp"]["median_rel_err_pct_moving"] < summary[b]["median_rel_err_pct_moving"]
            for b in ("icp", "direct")),
    }
    return {"cells": [c for c in out_cells if c["method"] in METHODS], "summary": summary, "goals": goals,
            "eq4_abs_cells": [c for c in out_cells if c["method"] == "micp_eq4_abs"], "cases": results}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--grid", choices=("paper", "hard"), default="paper",
                        help="paper: one still person, speed × distance (default); hard: sideways drift and yaw, "
                             "sway, posture, arms, plant and coat, re-entry, 1–3 people, with identity figures")
    parser.add_argument("--quick", action="store_true",
                        help="reduced grid (paper: 3 speeds × 3 distances, 1 seed, 30 s; hard: 3 cells, 1 seed)")
    parser.add_argument("--seeds", type=int, default=None, help="trials per cell (default paper 3, hard 2; quick 1)")
    parser.add_argument("--duration", type=float, default=None, help="per trial, s (default 60, quick and hard 30)")
    parser.add_argument("--rate", type=float, default=10.0, help="frames analysed per second, Hz (default 10)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel worker processes")
    parser.add_argument("--log", default=None,
                        help="append each trial's result to this JSON-lines file as it finishes (kept if interrupted)")


def bench_accuracy(args: argparse.Namespace) -> int:
    hard = args.grid == "hard"
    seeds = args.seeds or (1 if args.quick else 2 if hard else 3)
    duration = args.duration or (30.0 if args.quick or hard else 60.0)
    if hard:
        from rig.bench.hard_grid import make_hard_cases, print_hard_table, run_hard_case, summarise_hard

        cases, run, summarise_all, print_report = (make_hard_cases(args.quick, seeds, duration, args.rate),
                                                   run_hard_case, summarise_hard, print_hard_table)
    else:
        cases, run, summarise_all, print_report = (make_cases(args.quick, seeds, duration, args.rate), run_case,
                                                   summarise, _print_table)
    from rig.bench.runner import run_cases

    results = run_cases("bench accuracy", cases, run, args.jobs, args.log)
    report = summarise_all(results)
    if args.json:
        strict_json.emit(report)
    else:
        print_report(report)
    return 0


def _print_table(report: dict) -> None:
    from rig import terminal
    from rich.table import Table

    table = Table(title="Respiration-rate relative error (%, median over seeds) — simulated L515")
    table.add_column("speed cm/s", justify="right")
    table.add_column("distance m", justify="right")
    for m in METHODS + ("micp_eq4_abs",):
        table.add_column(m, justify="right")
    by_cell: dict[tuple, dict] = {}
    for c in report["cells"] + report["eq4_abs_cells"]:
        by_cell.setdefault((c["speed_cm_s"], c["distance_m"]), {})[c["method"]] = c["median_rel_err_pct"]
    for (v, d), ms in by_cell.items():
        table.add_row(f"{v:g}", f"{d:g}", *(f"{ms[m]:.2f}" for m in METHODS + ("micp_eq4_abs",)))
    console = terminal.console()
    console.print(table)
    for m, s in report["summary"].items():
        console.print(f"{m}: median {s['median_rel_err_pct']:.2f} %, worst cell ≤ 4 m "
                      f"{s['max_rel_err_pct_upto_4m']:.2f} %, median at ≥ 10 cm/s {s['median_rel_err_pct_moving']:.2f} %")
    for goal, ok in report["goals"].items():
        console.print(f"{'✓' if ok else '✗'} {goal}")

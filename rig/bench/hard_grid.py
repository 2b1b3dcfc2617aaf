"""`rig bench accuracy --grid hard`: rate error *and* identity over the harder simulated grid.

Cells are (people, base speed, distance): one person at 1–5 m, two and three side by side at 2–3 m (the
first turned 60°). Every trial adds what :mod:`drivers.sim.scenarios` draws from its seed: the base's
sideways drift and yaw, each person's sway, a posture shift and an arm movement, a plant and a coat on a
chair beside the group, and in every other trial one person leaving for 4 s. Per trial the reported targets are
matched to the people present (Hungarian on box overlap); per cell the bench gives the MICP rate error of
every matched person, the people found exactly once, the targets that match nobody (phantoms: fragments,
plants, coats), and the share of frames each person was tracked. Goals (issue 12): every person found
once and only once in every trial up to 4 m, median error < 1 %, every cell up to 4 m < 3 %.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

PEOPLE_DISTANCES_M = {1: (1, 2, 3, 4, 5), 2: (2, 3), 3: (2, 3)}
SPEEDS_M_S = (0.0, 0.1, 0.2)
QUICK_PEOPLE_DISTANCES_M = {1: (2, 4), 3: (3,)}
QUICK_SPEEDS_M_S = (0.1,)
MIN_MATCH_IOU = 0.1
FAILED_PCT = 100.0


@dataclass(frozen=True)
class HardCase:
    people: int
    speed_m_s: float
    distance_m: float
    seed: int
    duration_s: float
    rate_hz: float


def make_hard_cases(quick: bool, seeds: int, duration_s: float, rate_hz: float) -> list[HardCase]:
    grid, speeds = (QUICK_PEOPLE_DISTANCES_M, QUICK_SPEEDS_M_S) if quick else (PEOPLE_DISTANCES_M, SPEEDS_M_S)
    return [HardCase(n, v, float(d), s, duration_s, rate_hz)
            for n, distances in grid.items() for d in distances for v in speeds for s in range(seeds)]


def match_targets(target_boxes: list[list[int]], person_boxes: list[list[int] | None]) -> dict[int, int]:
    """Person index → target index, one to one, by box overlap (at least ``MIN_MATCH_IOU``)."""
    from pipeline.analyze import box_iou

    if not target_boxes or not person_boxes:
        return {}
    iou = np.array([[box_iou(t, p) if p is not None else 0.0 for t in target_boxes] for p in person_boxes])
    rows, cols = linear_sum_assignment(-iou)
    return {int(r): int(c) for r, c in zip(rows, cols) if iou[r, c] >= MIN_MATCH_IOU}


def _rel_err(estimate: float | None, truth: float) -> float:
    if estimate is None or not math.isfinite(estimate):
        return FAILED_PCT
    return min(abs(estimate - truth) / truth * 100.0, FAILED_PCT)


def run_hard_case(case: HardCase) -> dict:
    """Simulate one harder trial, analyse it, match targets to people and score each person."""
    from drivers.sim.scenarios import HardTrial, hard_scene
    from drivers.sim.sensors import SENSORS
    from pipeline.analyze import PipelineConfig, analyze_frames
    from rig.simulate import iter_simulated_frames

    scene = hard_scene(HardTrial(people=case.people, speed_m_s=case.speed_m_s, distance_m=case.distance_m,
                                 seed=case.seed, duration_s=case.duration_s))
    sensor = SENSORS["l515"]
    result = analyze_frames(iter_simulated_frames(scene, sensor, case.rate_hz, case.duration_s), PipelineConfig(),
                            parallel=False)
    end_s = math.floor(case.duration_s * case.rate_hz) / case.rate_hz
    first = scene.render(sensor, 0.0, ideal=True)
    truth_boxes = [item["bbox_px"] for item in scene.truth(0.0, first.instances)]
    targets = [t.summary() for t in result.targets]
    matched = match_targets([t["bbox_px"] for t in targets], truth_boxes)
    people = []
    for i, person in enumerate(scene.people):
        truth = person.breathing.mean_rate_bpm(0.0, end_s)
        target = targets[matched[i]] if i in matched else None
        people.append({
            "pseudonym": person.config.pseudonym, "truth_bpm": truth, "turned": person.config.yaw_deg != 0,
            "leaves": bool(person.config.motion.absences),
            "found": target is not None, "estimate_bpm": target["respiration_rate_bpm"] if target else None,
            "rel_err_pct": _rel_err(target["respiration_rate_bpm"] if target else None, truth),
            "tracked_share": target["tracked_share"] if target else 0.0,
            "reseeds": target["reseeds"] if target else None,
        })
    return {"case": asdict(case), "people": people, "targets": len(targets),
            "phantoms": len(targets) - len(matched), "rejected": len(result.rejected),
            "frames_without_person": result.frames_without_person}


def summarise_hard(results: list[dict]) -> dict:
    cells: dict[tuple, list[dict]] = {}
    for r in results:
        c = r["case"]
        cells.setdefault((c["people"], c["speed_m_s"], c["distance_m"]), []).append(r)
    out = []
    for (n, v, d), rs in sorted(cells.items()):
        persons = [p for r in rs for p in r["people"]]
        out.append({
            "people": n, "speed_m_s": v, "distance_m": d, "trials": len(rs),
            "median_rel_err_pct": float(np.median([p["rel_err_pct"] for p in persons])),
            "max_rel_err_pct": float(np.max([p["rel_err_pct"] for p in persons])),
            "people_present": len(persons), "people_found": sum(p["found"] for p in persons),
            "phantoms": sum(r["phantoms"] for r in rs), "rejected": sum(r["rejected"] for r in rs),
            "trials_everyone_once": sum(all(p["found"] for p in r["people"]) and r["phantoms"] == 0 for r in rs),
            "median_tracked_share": float(np.median([p["tracked_share"] for p in persons])),
        })
    upto4 = [c for c in out if c["distance_m"] <= 4]
    errs = [p["rel_err_pct"] for r in results for p in r["people"]]
    summary = {
        "median_rel_err_pct": float(np.median(errs)) if errs else None,
        "worst_cell_upto_4m_pct": max((c["median_rel_err_pct"] for c in upto4), default=None),
        "trials_upto_4m": sum(c["trials"] for c in upto4),
        "trials_everyone_once_upto_4m": sum(c["trials_everyone_once"] for c in upto4),
        "phantoms_upto_4m": sum(c["phantoms"] for c in upto4),
    }
    goals = {
        "everyone_found_once_upto_4m": summary["trials_everyone_once_upto_4m"] == summary["trials_upto_4m"],
        "median_below_1pct": summary["median_rel_err_pct"] is not None and summary["median_rel_err_pct"] < 1.0,
        "every_cell_upto_4m_below_3pct": summary["worst_cell_upto_4m_pct"] is not None
        and summary["worst_cell_upto_4m_pct"] < 3.0,
    }
    return {"grid": "hard", "cells": out, "summary": summary, "goals": goals, "cases": results}


def print_hard_table(report: dict) -> None:
    from rich.table import Table

    from rig import terminal

    table = Table(title="Harder grid: MICP rate error (%) and identity — simulated L515 "
                        "(sideways drift + yaw, sway, posture, arms, plant + coat, re-entry in every other trial)")
    for name in ("people", "speed m/s", "distance m", "trials", "median err %", "max err %", "found / present",
                 "phantoms", "rejected", "everyone once", "tracked (median)"):
        table.add_column(name, justify="right")
    for c in report["cells"]:
        table.add_row(str(c["people"]), f"{c['speed_m_s']:g}", f"{c['distance_m']:g}", str(c["trials"]),
                      f"{c['median_rel_err_pct']:.2f}", f"{c['max_rel_err_pct']:.2f}",
                      f"{c['people_found']} / {c['people_present']}", str(c["phantoms"]), str(c["rejected"]),
                      f"{c['trials_everyone_once']} / {c['trials']}", f"{c['median_tracked_share']:.0%}")
    console = terminal.console()
    console.print(table)
    s = report["summary"]
    console.print(f"median error {s['median_rel_err_pct']:.2f} %, worst cell ≤ 4 m {s['worst_cell_upto_4m_pct']:.2f} %, "
                  f"everyone found once in {s['trials_everyone_once_upto_4m']} of {s['trials_upto_4m']} trials ≤ 4 m, "
                  f"{s['phantoms_upto_4m']} phantom targets ≤ 4 m")
    for goal, ok in report["goals"].items():
        console.print(f"{'✓' if ok else '✗'} {goal}")

"""``rig bench reanalyze`` and ``rig bench roi-weight``: re-analysis on Dask, measured on simulated archives.

``reanalyze``: trials per minute of ``rig reanalyze`` with 1 and with 2 local worker processes on the same
archive (simulated here, or ``--root``'s), and their ratio as ``speedup`` (goal ≥ 1.8 from the second
worker). The clusters are started and their workers have imported the pipeline before the clock
starts; each worker's first trial still opens the model. On a machine shared with other work the
second worker competes for its core: the load average is reported beside the numbers.

``roi-weight``: the paper's RoI weight (0.2) against others, as a ``--sweep roi_weight=…`` over a
simulated speed × distance grid with UWB: MICP's relative rate error against the simulator's true
rate (and against UWB) per weight and cell, the median and spread per weight, the best weight and
how flat the optimum is. A trial without a rate is charged 100 %, as in ``rig bench accuracy``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from rig import strict_json
from rig.errors import RigError

GOAL_SPEEDUP = 1.8
FAILED_PCT = 100.0
"""Relative error charged when MICP gives no rate (as rig bench accuracy does)."""
FLAT_PCT = 0.25
"""Weights whose median error is within this many percentage points of the best count as the optimum's plateau."""


# -- a simulated archive ---------------------------------------------------------------------------
def _make_trial(trial: Any, folder: str, name: str) -> str:
    """One simulated trial with its UWB (runs on a worker: the simulation is most of building an archive)."""
    from rig.score import add_simulated_uwb
    from rig.simulate import simulate_to_mcap

    lidar = simulate_to_mcap(trial, Path(folder) / f"{name}.lidar.mcap", force=True, show_progress=False)
    full = add_simulated_uwb(lidar, Path(folder) / f"{name}.mcap")
    lidar.unlink()
    return str(full)


def simulated_archive(root: Path, trials: list[Any], client: Any | None) -> str:
    """An archive at ``root`` with one session holding ``trials`` (SimulatedTrial), simulated on ``client``'s
    workers when given. Returns the session id."""
    from rig.archive import Archive

    staging = root / "staging"
    staging.mkdir(parents=True, exist_ok=True)
    names = [f"v{t.speed_m_s * 100:g}cm_s_d{t.distance_m:g}m_s{t.seed}" for t in trials]
    if client is not None:
        paths = client.gather([client.submit(_make_trial, t, str(staging), n, pure=False)
                               for t, n in zip(trials, names)])
    else:
        paths = [_make_trial(t, str(staging), n) for t, n in zip(trials, names)]
    with Archive(root) as archive:
        session = archive.create_session("S01", "bench")
        for path, name in zip(paths, names):
            archive.add_trial(session.id, path, name=name.replace(".", "p"), move=True)
    shutil.rmtree(staging)
    return session.id


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def _config(truth_masks: bool) -> Any:
    from pipeline.analyze import PipelineConfig
    from rig.score import ScoreConfig

    return ScoreConfig(pipeline=PipelineConfig(truth_masks=truth_masks))


# -- rig bench reanalyze -----------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=int, default=6, help="simulated trials in the archive (default 6)")
    parser.add_argument("--duration", type=float, default=22.0, help="per simulated trial, s (default 22)")
    parser.add_argument("--rate", type=float, default=10.0, help="simulated frame rate, Hz (default 10)")
    parser.add_argument("--truth-masks", action="store_true", help="the simulator's masks instead of the model")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2],
                        help="worker counts to time (default 1 2; the speed-up is the last over the first)")


def _bench_trials(count: int, duration_s: float, rate_hz: float) -> list[Any]:
    from rig.simulate import SimulatedTrial

    speeds = (0.0, 0.1, 0.2)
    return [SimulatedTrial(speed_m_s=speeds[k % 3], distance_m=2.0, duration_s=duration_s,
                           rate_hz=rate_hz, seed=k + 1, rate_bpm=12.0 + k % 7) for k in range(count)]


def time_reanalysis(root: Path, workers: int, config: Any) -> dict[str, Any]:
    """Every finished trial of the archive once, on a fresh local cluster of ``workers`` processes."""
    from rig.archive import Archive
    from rig.reanalyze.engine import ClusterSpec, dask_client, reanalyse, warm
    from rig.reanalyze.settings import variant

    started = time.perf_counter()
    with dask_client(ClusterSpec(workers=workers)) as client, Archive(root, create=False) as archive:
        warm(client)
        ready = time.perf_counter()
        trials = [t for t in archive.trials() if t.status in ("complete", "degraded", "recovered")]
        load_before = _load()
        summary = reanalyse(archive, trials, [variant(config)], client, redo=True)
        wall = time.perf_counter() - ready
    return {"workers": workers, "trials": len(trials), "failed": [o.error for o in summary.failed],
            "startup_s": ready - started, "wall_s": wall, "trials_per_min": len(trials) / wall * 60.0,
            "task_s_mean": float(np.mean([o.elapsed_s for o in summary.outcomes])),
            "task_cpu_s_mean": float(np.mean([o.cpu_s for o in summary.outcomes])),
            "load_before": load_before, "load_after": _load()}


def bench_reanalyze(args: argparse.Namespace) -> int:
    from rig.archive import Archive, archive_root

    if args.trials < 2 or min(args.workers) < 1:
        raise RigError("--trials ≥ 2 and --workers ≥ 1")
    config = _config(args.truth_masks)
    with tempfile.TemporaryDirectory(prefix="rig-bench-reanalyze-") as folder:
        if args.root is not None:
            root = Path(folder) / "archive"  # a copy: the bench's results never land in the real catalog
            source = archive_root(args.root, args.rig)
            Archive(source, create=False).close()
            shutil.copytree(source, root)
            built_s = 0.0
        else:
            root = Path(folder) / "archive"
            from rig.reanalyze.engine import ClusterSpec, dask_client

            started = time.perf_counter()
            with dask_client(ClusterSpec(workers=max(args.workers))) as client:
                simulated_archive(root, _bench_trials(args.trials, args.duration, args.rate), client)
            built_s = time.perf_counter() - started
        runs = [time_reanalysis(root, w, config) for w in args.workers]
    speedup = runs[-1]["trials_per_min"] / runs[0]["trials_per_min"]
    report = {"archive": "simulated" if args.root is None else str(args.root), "trials": runs[0]["trials"],
              "duration_s": args.duration if args.root is None else None,
              "rate_hz": args.rate if args.root is None else None,
              "segmentation": "truth masks" if args.truth_masks else "model", "cpus": os.cpu_count(),
              "archive_built_s": built_s, "runs": runs, "speedup": speedup, "goal_speedup": GOAL_SPEEDUP,
              "goal_met": speedup >= GOAL_SPEEDUP, "load_average": _load()}
    if args.json:
        strict_json.emit(report)
    else:
        _print_speed(report)
    return 0 if report["goal_met"] else 1


def _print_speed(report: dict[str, Any]) -> None:
    from rich.table import Table

    from rig import terminal

    table = Table(title=f"rig reanalyze on {report['trials']} trials ({report['archive']}, {report['segmentation']}), "
                        f"{report['cpus']} CPUs")
    for name in ("workers", "cluster start s", "wall s", "trials/min", "failed", "task s (mean)", "task CPU s (mean)",
                 "load before", "load after"):
        table.add_column(name, justify="right")
    for r in report["runs"]:
        table.add_row(str(r["workers"]), f"{r['startup_s']:.1f}", f"{r['wall_s']:.1f}", f"{r['trials_per_min']:.1f}",
                      str(len(r["failed"])), f"{r['task_s_mean']:.2f}", f"{r['task_cpu_s_mean']:.2f}",
                      " ".join(f"{v:g}" for v in r["load_before"]),
                      " ".join(f"{v:g}" for v in r["load_after"]))
    console = terminal.console()
    console.print(table)
    console.print(f"speedup {report['speedup']:.2f}× (goal ≥ {GOAL_SPEEDUP:g}: "
                  f"{'met' if report['goal_met'] else 'missed'}); load average now "
                  f"{' '.join(f'{v:g}' for v in report['load_average'])} (1, 5, 15 min)")


# -- rig bench roi-weight ---------------------------------------------------------------------------
def add_roi_weight_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--weights", default="0,0.05,0.1,0.2,0.5,1.0",
                        help="RoI weights swept, comma-separated (default 0,0.05,0.1,0.2,0.5,1.0)")
    parser.add_argument("--speeds", type=float, nargs="+", default=[0.0, 0.1, 0.2], help="base speeds, m/s")
    parser.add_argument("--distances", type=float, nargs="+", default=[2.0, 4.0], help="distances, m")
    parser.add_argument("--seeds", type=int, default=1, help="trials per cell (default 1)")
    parser.add_argument("--duration", type=float, default=30.0, help="per trial, s (default 30)")
    parser.add_argument("--rate", type=float, default=10.0, help="simulated frame rate, Hz (default 10)")
    parser.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    parser.add_argument("--truth-masks", action="store_true", help="the simulator's masks instead of the model")


def _roi_trials(args: argparse.Namespace) -> list[Any]:
    from rig.simulate import SimulatedTrial

    out = []
    for v in args.speeds:
        for d in args.distances:
            for s in range(args.seeds):
                rng = np.random.default_rng([int(round(v * 100)), int(round(d * 10)), s])
                out.append(SimulatedTrial(speed_m_s=v, distance_m=d, duration_s=args.duration, rate_hz=args.rate,
                                          seed=1000 * s + int(round(v * 1000)) + int(round(d)),
                                          rate_bpm=float(rng.uniform(10, 22))))
    return out


def summarise_weights(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per weight: every cell's median error, the median and IQR over trials, the best weight, the plateau."""
    weights = sorted({r["roi_weight"] for r in rows})
    cells = sorted({(r["speed_m_s"], r["distance_m"]) for r in rows})
    table = []
    for w in weights:
        mine = [r for r in rows if r["roi_weight"] == w]
        truth = np.array([r["truth_error_pct"] for r in mine])
        uwb = np.array([r["uwb_error_pct"] for r in mine])
        table.append({
            "roi_weight": w,
            "cells": [{"speed_m_s": v, "distance_m": d,
                       "median_truth_error_pct": float(np.median([r["truth_error_pct"] for r in mine
                                                                  if (r["speed_m_s"], r["distance_m"]) == (v, d)]))}
                      for v, d in cells],
            "median_truth_error_pct": float(np.median(truth)),
            "iqr_truth_error_pct": float(np.subtract(*np.percentile(truth, [75, 25]))),
            "median_uwb_error_pct": float(np.median(uwb)),
            "no_rate": int(sum(r["no_rate"] for r in mine)), "trials": len(mine)})
    best = min(table, key=lambda r: r["median_truth_error_pct"])
    plateau = [r["roi_weight"] for r in table
               if r["median_truth_error_pct"] <= best["median_truth_error_pct"] + FLAT_PCT]
    paper = next((r for r in table if r["roi_weight"] == 0.2), None)
    return {"weights": table, "best_weight": best["roi_weight"],
            "best_median_truth_error_pct": best["median_truth_error_pct"],
            "plateau_weights": plateau, "plateau_pct": FLAT_PCT,
            "paper_weight_0_2_median_truth_error_pct": paper["median_truth_error_pct"] if paper else None,
            "paper_weight_is_best": bool(paper is not None and best["roi_weight"] == 0.2),
            "paper_weight_on_plateau": bool(paper is not None and 0.2 in plateau)}


def _rows_from(archive: Any, variants: list[Any], conditions: dict[str, tuple[float, float]]) -> list[dict[str, Any]]:
    rows = []
    for v in variants:
        for a in archive.analyses(settings_hash=v.hash):
            scores = a.scores or {}
            truth = [t.get("relative_error_pct") for t in scores.get("truth", [])]
            uwb = [p.get("relative_error_pct") for p in scores.get("pairs", [])]
            finite_truth = [float(x) for x in truth if isinstance(x, (int, float)) and np.isfinite(x)]
            finite_uwb = [float(x) for x in uwb if isinstance(x, (int, float)) and np.isfinite(x)]
            speed, distance = conditions[a.trial_id]
            rows.append({"trial": a.trial_id, "roi_weight": v.config.pipeline.roi_weight, "speed_m_s": speed,
                         "distance_m": distance, "status": a.status,
                         "truth_error_pct": min(finite_truth[0], FAILED_PCT) if finite_truth else FAILED_PCT,
                         "uwb_error_pct": min(finite_uwb[0], FAILED_PCT) if finite_uwb else FAILED_PCT,
                         "no_rate": not finite_truth})
    return rows


def bench_roi_weight(args: argparse.Namespace) -> int:
    from rig.archive import Archive
    from rig.reanalyze.engine import ClusterSpec, dask_client, reanalyse
    from rig.reanalyze.settings import parse_sweeps, sweep_variants

    variants = sweep_variants(_config(args.truth_masks), parse_sweeps([f"roi_weight={args.weights}"]))
    trials = _roi_trials(args)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="rig-bench-roi-weight-") as folder, \
            dask_client(ClusterSpec(workers=args.workers)) as client:
        root = Path(folder) / "archive"
        session = simulated_archive(root, trials, client)
        with Archive(root, create=False) as archive:
            catalogued = archive.trials(session)
            simulated = _sorted_like(catalogued, trials)
            conditions = {t.id: (c.speed_m_s, c.distance_m) for t, c in zip(catalogued, simulated)}
            summary = reanalyse(archive, catalogued, variants, client)
            rows = _rows_from(archive, variants, conditions)
    report = {"trials": len(trials), "speeds_m_s": args.speeds, "distances_m": args.distances, "seeds": args.seeds,
              "duration_s": args.duration, "rate_hz": args.rate,
              "segmentation": "truth masks" if args.truth_masks else "model", "workers": args.workers,
              "analyses": len(summary.outcomes), "failed": [o.error for o in summary.failed],
              "wall_s": time.perf_counter() - started, "load_average": _load(),
              "settings": {str(v.config.pipeline.roi_weight): v.hash for v in variants},
              **summarise_weights(rows), "rows": rows}
    if args.json:
        strict_json.emit(report)
    else:
        _print_weights(report)
    return 0


def _sorted_like(catalogued: list[Any], trials: list[Any]) -> list[Any]:
    """The SimulatedTrial of each catalogued trial (matched by the name simulated_archive gave it)."""
    by_name = {f"v{t.speed_m_s * 100:g}cm_s_d{t.distance_m:g}m_s{t.seed}".replace(".", "p"): t for t in trials}
    return [by_name[t.name] for t in catalogued]


def _print_weights(report: dict[str, Any]) -> None:
    from rich.table import Table

    from rig import terminal

    table = Table(title=f"MICP relative rate error vs the simulator's truth (%), per RoI weight — {report['trials']} "
                        f"simulated trials, {report['duration_s']:g} s at {report['rate_hz']:g} Hz, "
                        f"{report['segmentation']}")
    table.add_column("RoI weight", justify="right")
    for c in report["weights"][0]["cells"]:
        table.add_column(f"{c['speed_m_s'] * 100:g} cm/s {c['distance_m']:g} m", justify="right")
    for name in ("median", "IQR", "vs UWB median", "no rate"):
        table.add_column(name, justify="right")
    for r in report["weights"]:
        table.add_row(f"{r['roi_weight']:g}", *(f"{c['median_truth_error_pct']:.2f}" for c in r["cells"]),
                      f"{r['median_truth_error_pct']:.2f}", f"{r['iqr_truth_error_pct']:.2f}",
                      f"{r['median_uwb_error_pct']:.2f}", str(r["no_rate"]))
    console = terminal.console()
    console.print(table)
    plateau = ", ".join(f"{w:g}" for w in report["plateau_weights"])
    console.print(f"best weight {report['best_weight']:g} (median {report['best_median_truth_error_pct']:.3f} %); "
                  f"within {report['plateau_pct']:g} percentage points of it: {plateau}; "
                  f"0.2 is {'the best' if report['paper_weight_is_best'] else 'not the best'} and "
                  f"{'on' if report['paper_weight_on_plateau'] else 'off'} the plateau "
                  f"({report['wall_s']:.0f} s, load {' '.join(f'{v:g}' for v in report['load_average'])})")


__all__ = ["bench_reanalyze", "bench_roi_weight", "add_arguments", "add_roi_weight_arguments", "simulated_archive",
           "summarise_weights"]

"""``rig reanalyze SESSION… | --all``: which trials, which settings, where; the progress line; the summary.

Trials are chosen by session or trial id (or ``--all``), then filtered by protocol, participant,
session date and status (default: every trial recorded to the end: complete, degraded, recovered).
The settings are ``rig score``'s (``--truth-masks``, ``--window``, ``--hop``, ``--model``) and, with
``--sweep``, every combination of the swept values. Each result is stored in the catalog under its
settings hash as it arrives; the trial's own score is never touched. Exit 1 if any trial failed.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from rig import strict_json
from rig.errors import RigError

if TYPE_CHECKING:
    from rig.archive import Archive, Trial
    from rig.reanalyze.engine import ClusterSpec, RunSummary
    from rig.reanalyze.settings import Variant

DEFAULT_STATUSES = ("complete", "degraded", "recovered")
"""Trials whose recording went to its end (an aborted or interrupted one is incomplete by definition)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from rig.archive import STATUSES

    p.add_argument("targets", nargs="*", metavar="SESSION|TRIAL",
                   help="session ids (rig sessions list) or trial ids SESSION/TRIAL; or --all")
    p.add_argument("--all", action="store_true", help="every session in the archive")
    p.add_argument("--protocol", help="only sessions of this protocol")
    p.add_argument("--participant", help="only this participant's sessions (a pseudonym)")
    p.add_argument("--since", metavar="YYYY-MM-DD", help="only sessions recorded on or after this date")
    p.add_argument("--until", metavar="YYYY-MM-DD", help="only sessions recorded on or before this date")
    p.add_argument("--status", action="append", choices=[s for s in STATUSES if s != "recording"],
                   help=f"only trials of this status (repeatable; default {', '.join(DEFAULT_STATUSES)})")
    p.add_argument("--sweep", action="append", metavar="KEY=V1,V2,…",
                   help="analyse under each value of a PipelineConfig field, dotted for nested ones (e.g. "
                        "roi_weight=0,0.05,0.1,0.2,0.5,1.0 or icp.max_iterations=8,16; repeatable: the cross product)")
    p.add_argument("--truth-masks", action="store_true", help="use the simulator's masks instead of segmentation")
    p.add_argument("--model", default=None, help="another ONNX person-segmentation model (default: rig models build's)")
    p.add_argument("--window", type=float, default=None, help="rate window, s (default 20, as rig score)")
    p.add_argument("--hop", type=float, default=None, help="rate window hop, s (default 2, as rig score)")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes, one thread each (default: the profile's [dask] workers, "
                        "else one per core)")
    p.add_argument("--worker-memory", default=None, metavar="BYTES",
                   help="memory limit of each local worker, bytes or with Dask's units (4GiB, 3.5GB; default: 90 %% "
                        "of the memory shared among them)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="an existing Dask scheduler (default: the profile's [dask] scheduler, else a local cluster)")
    p.add_argument("--send-data", action="store_true",
                   help="send each recording's bytes to its worker instead of the worker reading the archive path "
                        "(for workers that do not see the archive's filesystem)")
    p.add_argument("--serial", action="store_true",
                   help="no Dask: every trial in this process, one after another (debugging; same results)")
    p.add_argument("--redo", action="store_true",
                   help="analyse again what is already stored under the same settings (replacing it)")


def _date(text: str | None, flag: str) -> str | None:
    if text is None:
        return None
    try:
        return dt.date.fromisoformat(text).isoformat()
    except ValueError:
        raise RigError(f"{flag} {text!r}: expected a date YYYY-MM-DD") from None


def select_trials(archive: Archive, targets: Sequence[str], every: bool, protocol: str | None = None,
                  participant: str | None = None, since: str | None = None, until: str | None = None,
                  statuses: Sequence[str] | None = None) -> list[Trial]:
    """The trials named (sessions, trials, or all), filtered; RigError naming a target the catalog lacks."""
    if not targets and not every:
        raise RigError("name sessions or trials to re-analyse (rig sessions list shows them), or --all")
    if targets and every:
        raise RigError("give sessions and trials, or --all, not both")
    since, until = _date(since, "--since"), _date(until, "--until")
    wanted = set(statuses or DEFAULT_STATUSES)
    sessions = {s.id: s for s in archive.sessions()}
    chosen: dict[str, Trial] = {}
    if every:
        for session_id in sessions:
            chosen.update({t.id: t for t in archive.trials(session_id)})
    for target in targets:
        if target in sessions:
            chosen.update({t.id: t for t in archive.trials(target)})
        elif "/" in target:
            trial = archive.trial(target)
            chosen[trial.id] = trial
        else:
            archive.session(target)  # the one-line error naming the catalog and the latest sessions
    out = []
    for trial in sorted(chosen.values(), key=lambda t: t.id):
        session = sessions[trial.session_id]
        if (protocol and session.protocol != protocol) or (participant and session.participant != participant):
            continue
        if (since and session.date < since) or (until and session.date > until) or trial.status not in wanted:
            continue
        out.append(trial)
    return out


def base_config(args: argparse.Namespace) -> Any:
    from pipeline.analyze import PipelineConfig
    from rig.score import ScoreConfig

    defaults = ScoreConfig()
    return ScoreConfig(pipeline=PipelineConfig(truth_masks=args.truth_masks, model=args.model),
                       window_s=args.window or defaults.window_s, hop_s=args.hop or defaults.hop_s)


def cluster_spec(args: argparse.Namespace) -> ClusterSpec:
    """``--scheduler``, else ``--workers`` (local), else the profile's ``[dask]``, else a local cluster per core."""
    from rig.profile import find_profile
    from rig.reanalyze.engine import ClusterSpec

    if args.workers is not None and args.workers < 1:
        raise RigError(f"--workers {args.workers}: at least 1 (--serial runs without Dask)")
    if args.scheduler is not None and args.workers is not None:
        raise RigError("--scheduler uses that scheduler's workers; --workers sizes a local cluster: give one")
    profile = find_profile(args.rig).dask
    scheduler = args.scheduler or (profile.scheduler if args.workers is None else None)
    if scheduler is not None and "://" not in scheduler:
        raise RigError(f"--scheduler {scheduler}: expected an address such as tcp://HOST:8786")
    memory = args.worker_memory or profile.worker_memory
    return ClusterSpec(scheduler=scheduler, workers=args.workers or profile.workers,
                       memory_bytes=memory_bytes(memory, "--worker-memory" if args.worker_memory else
                                                 "[dask] worker_memory") if memory else None)


def memory_bytes(text: str, what: str) -> int:
    """``4GiB``, ``3.5GB``, ``4e9`` → bytes (Dask's own parser); RigError naming ``what`` otherwise."""
    from dask.utils import parse_bytes

    try:
        value = parse_bytes(text)
    except (ValueError, TypeError):
        raise RigError(f"{what} {text!r}: expected bytes, or a size such as 4GiB or 3.5GB") from None
    if value < 256 * 2**20:
        raise RigError(f"{what} {text!r}: at least 256MiB (a worker holds a recording and the pipeline)")
    return int(value)


def _pair(outcome_scores: dict[str, Any] | None) -> dict[str, Any]:
    pairs = (outcome_scores or {}).get("pairs") or []
    return pairs[0] if pairs else {}


def settings_table(archive: Archive, variants: list[Variant], trials: list[Trial]) -> list[dict[str, Any]]:
    """Per settings: trials stored ok / failed and the MICP error against UWB over them (median, IQR)."""
    import numpy as np

    ids = {t.id for t in trials}
    rows = []
    for v in variants:
        stored = [a for a in archive.analyses(settings_hash=v.hash) if a.trial_id in ids]
        errors = np.array([p.get("relative_error_pct") for a in stored if a.status == "ok"
                           for p in (a.scores or {}).get("pairs", [])], dtype=float)
        errors = errors[np.isfinite(errors)]
        rows.append({"settings_hash": v.hash, "overrides": v.overrides, "label": v.label(),
                     "ok": sum(a.status == "ok" for a in stored), "failed": sum(a.status == "failed" for a in stored),
                     "median_relative_error_pct": float(np.median(errors)) if errors.size else None,
                     "iqr_relative_error_pct": (float(np.subtract(*np.percentile(errors, [75, 25])))
                                                if errors.size else None)})
    return rows


def run_reanalyze(args: argparse.Namespace) -> int:
    """``rig reanalyze`` (see the module docstring)."""
    from rig.archive import Archive, archive_root
    from rig.progress import counts_bar
    from rig.reanalyze.engine import dask_client, local_workers, reanalyse
    from rig.reanalyze.settings import parse_sweeps, sweep_variants

    sweeps = parse_sweeps(args.sweep)  # every bad key or value is refused before a trial is looked at
    variants = sweep_variants(base_config(args), sweeps)
    spec = None if args.serial else cluster_spec(args)
    with Archive(archive_root(args.root, args.rig), create=False) as archive:
        trials = select_trials(archive, args.targets, args.all, args.protocol, args.participant, args.since,
                               args.until, args.status)
        if not trials:
            raise RigError("no trials match (check the sessions, --status and the filters)")
        where = ("this process (--serial)" if spec is None else f"the scheduler at {spec.scheduler}"
                 if spec.scheduler else f"a local cluster of {local_workers(spec)} worker process(es)")
        print(f"re-analysing {len(trials)} trial(s) × {len(variants)} settings on {where}", flush=True)
        for v in variants:
            print(f"  settings {v.hash[:12]}: {v.label()}", flush=True)
        with (dask_client(spec) if spec is not None else contextlib.nullcontext()) as client, \
                counts_bar("reanalyze", len(trials) * len(variants), enabled=not args.json) as bar:
            def started(summary: RunSummary) -> None:
                bar.set_total(summary.total - len(summary.skipped))
                if summary.skipped:
                    bar.line(f"{len(summary.skipped)} already stored under the same settings: skipped (--redo "
                             "analyses them again)")
                if client is not None:
                    bar.line(f"{summary.workers} worker(s) at {summary.scheduler}; dashboard: "
                             + (summary.dashboard or "none (a local cluster serves one when bokeh is installed)"))

            def arrived(outcome: Any, summary: RunSummary) -> None:
                if not outcome.ok:
                    bar.line(f"failed: {outcome.trial_id} [settings {outcome.settings_hash[:12]}]: {outcome.error}")
                bar.update(len(summary.done), len(summary.failed))

            summary = reanalyse(archive, trials, variants, client, on_outcome=arrived, send_data=args.send_data,
                                redo=args.redo, on_start=started, local=spec is not None and spec.scheduler is None)
        rows = settings_table(archive, variants, trials)
    print(f"{len(summary.done)} done, {len(summary.failed)} failed, {len(summary.skipped)} skipped "
          f"(already stored) of {summary.total}", flush=True)
    if not args.json:
        _print_rows(rows)
    else:
        strict_json.emit({
            "total": summary.total, "done": len(summary.done), "skipped": len(summary.skipped),
            "failed": [{"trial": o.trial_id, "settings_hash": o.settings_hash, "error": o.error}
                       for o in summary.failed],
            "workers": summary.workers, "scheduler": summary.scheduler, "dashboard": summary.dashboard,
            "settings": rows,
            "results": [{"trial": o.trial_id, "settings_hash": o.settings_hash, "ok": o.ok,
                         "elapsed_s": o.elapsed_s, "worker": o.worker,
                         "rate_error_bpm": _pair(o.scores).get("rate_error_bpm"),
                         "relative_error_pct": _pair(o.scores).get("relative_error_pct")}
                        for o in summary.outcomes]})
    return 1 if summary.failed else 0


def _print_rows(rows: list[dict[str, Any]]) -> None:
    from rich.table import Table

    from rig import terminal

    table = Table(title="stored results per settings (MICP against UWB, relative rate error over the trials' pairs)")
    for name in ("settings", "overrides", "trials ok", "failed", "median %", "IQR %"):
        table.add_column(name, justify="left" if name in ("settings", "overrides") else "right")

    def num(value: float | None) -> str:
        return "–" if value is None else f"{value:.2f}"

    for r in rows:
        table.add_row(r["settings_hash"][:12], r["label"], str(r["ok"]), str(r["failed"]),
                      num(r["median_relative_error_pct"]), num(r["iqr_relative_error_pct"]))
    terminal.console().print(table)

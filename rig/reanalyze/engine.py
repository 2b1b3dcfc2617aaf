"""The Dask side of ``rig reanalyze``: a cluster, the trials as tasks, each result committed as it arrives.

Every (trial, settings) pair is one task (:func:`rig.reanalyze.task.run_job`) submitted through a
``distributed.Client``: to a ``LocalCluster`` of worker *processes* (one thread each, one per core
by default, each with a memory limit), or to an existing scheduler (``--scheduler tcp://HOST:PORT``,
e.g. one started by dask-jobqueue on a SLURM cluster). Only the main process writes the catalog:
a result is stored (and committed) the moment its task finishes, so a run that is killed keeps
every finished trial and a restart skips the (trial, settings) pairs already stored.

At most a few tasks per worker are in flight at a time: a run over thousands of trials does not
hold thousands of futures (or, with ``--send-data``, thousands of recordings) in memory.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig.errors import RigError
from rig.reanalyze.settings import Variant
from rig.reanalyze.task import THREAD_VARIABLES, Job, Outcome, run_job, warm_up

if TYPE_CHECKING:
    from distributed import Client

    from rig.archive import Archive, Trial

log = logging.getLogger(__name__)

PER_WORKER_IN_FLIGHT = 2
"""Tasks queued per worker: one running, one ready, so a worker never waits for the main process."""
CONNECT_TIMEOUT_S = 20.0


@dataclass(frozen=True)
class ClusterSpec:
    """Where the tasks run: an existing scheduler, or a local cluster of ``workers`` processes."""

    scheduler: str | None = None
    """``tcp://HOST:PORT`` of a running Dask scheduler; None: a LocalCluster on this machine."""
    workers: int | None = None
    """Local worker processes (default: one per core)."""
    memory_bytes: int | None = None
    """Memory limit of each local worker (default: 90 % of this machine's memory shared among them)."""


def local_workers(spec: ClusterSpec) -> int:
    """One worker per core this process may use, unless told."""
    if spec.workers:
        return spec.workers
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _memory_limit(spec: ClusterSpec, workers: int) -> int:
    if spec.memory_bytes is not None:
        return spec.memory_bytes
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not Linux
        return 0  # distributed: no limit
    return int(0.9 * total / workers)


def _has_dashboard() -> bool:
    """The dashboard needs bokeh; without it the scheduler serves none (and says so in a warning)."""
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None


@contextlib.contextmanager
def dask_client(spec: ClusterSpec) -> Iterator[Client]:
    """A client to ``spec.scheduler``, or to a LocalCluster started (and closed again) here."""
    from distributed import Client, LocalCluster

    if not logging.getLogger().isEnabledFor(logging.INFO):  # distributed logs every worker's start at INFO
        logging.getLogger("distributed").setLevel(logging.ERROR)
    if spec.scheduler is not None:
        try:
            client = Client(spec.scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise RigError(f"--scheduler {spec.scheduler}: cannot reach a Dask scheduler there "
                           f"({type(exc).__name__}: {exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    workers = local_workers(spec)
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           memory_limit=_memory_limit(spec, workers), silence_logs=logging.ERROR,
                           dashboard_address=":0", env=dict(THREAD_VARIABLES))
    try:
        with Client(cluster) as client:
            yield client
    finally:
        cluster.close()


def dashboard_link(client: Client | None, local: bool) -> str | None:
    """The scheduler's dashboard address, if it serves one (a local one does only with bokeh installed)."""
    if client is None or (local and not _has_dashboard()):
        return None
    try:
        services = client.scheduler_info().get("services", {})
    except Exception:  # noqa: BLE001 - only a nicety for the progress line
        return None
    return client.dashboard_link if "dashboard" in services else None


@dataclass
class RunSummary:
    """What one ``rig reanalyze`` did, per (trial, settings) pair."""

    total: int
    skipped: list[tuple[str, str]] = field(default_factory=list)
    """(trial, settings hash) pairs already stored by an earlier run."""
    outcomes: list[Outcome] = field(default_factory=list)
    workers: int = 0
    dashboard: str | None = None
    scheduler: str | None = None

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes if not o.ok]

    @property
    def done(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.ok]


def plan_jobs(archive: Archive, trials: list[Trial], variants: list[Variant], redo: bool = False
              ) -> tuple[list[Job], list[tuple[str, str]]]:
    """The jobs still to do (settings outermost, so a sweep's first settings finish first) and those skipped."""
    jobs, skipped = [], []
    for v in variants:
        stored = set() if redo else archive.analysed(v.hash)
        model = (v.settings["pipeline"].get("model") or {}).get("sha256")
        for t in trials:
            if t.id in stored:
                skipped.append((t.id, v.hash))
                continue
            jobs.append(Job(t.id, str(archive.trial_path(t).resolve()), t.sha256, v.hash, v.config, model))
    return jobs, skipped


def commit(archive: Archive, outcome: Outcome, variant: Variant, sha256: str) -> None:
    """Store one outcome (main process only): the catalog is the one place results are written."""
    from rig.archive import Analysis
    from rig.version import pipeline_version

    archive.add_analysis(Analysis(
        trial_id=outcome.trial_id, settings_hash=outcome.settings_hash, pipeline_version=pipeline_version(),
        settings=variant.settings, created_at=dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds"),
        status="ok" if outcome.ok else "failed", scores=outcome.scores, error=outcome.error, trial_sha256=sha256,
        elapsed_s=outcome.elapsed_s))


def _failed(job: Job, exc: BaseException) -> Outcome:
    """A task that did not return (its worker died: memory limit, a crash; or the cluster went away)."""
    from rig.crash_log import one_line

    name = type(exc).__name__
    why = ("its worker died while running it (over the memory limit, or a crash)" if name == "KilledWorker"
           else one_line(exc))
    return Outcome(job.trial_id, job.settings_hash, False, error=f"{job.path}: {why}")


def reanalyse(archive: Archive, trials: list[Trial], variants: list[Variant], client: Client | None,
              on_outcome: Callable[[Outcome, RunSummary], None] | None = None, send_data: bool = False,
              redo: bool = False, on_start: Callable[[RunSummary], None] | None = None,
              local: bool = True) -> RunSummary:
    """Run every (trial, settings) pair not yet stored; ``client=None`` runs them here, one after another.

    ``on_outcome`` is called after each result is committed (the progress line); ``on_start`` once the
    plan is known; ``local``: the client's cluster is a LocalCluster started here."""
    jobs, skipped = plan_jobs(archive, trials, variants, redo)
    summary = RunSummary(total=len(jobs) + len(skipped), skipped=skipped)
    by_hash = {v.hash: v for v in variants}
    sha = {t.id: t.sha256 for t in trials}

    def finished(outcome: Outcome) -> None:
        commit(archive, outcome, by_hash[outcome.settings_hash], sha[outcome.trial_id])
        summary.outcomes.append(outcome)
        if on_outcome is not None:
            on_outcome(outcome, summary)

    if client is None:
        summary.workers = 1
        if on_start is not None:
            on_start(summary)
        for job in jobs:
            finished(run_job(job))
        return summary
    from distributed import as_completed

    workers = client.scheduler_info().get("workers", {})
    summary.workers = len(workers)
    summary.dashboard = dashboard_link(client, local)
    summary.scheduler = client.scheduler.address if client.scheduler is not None else None
    if on_start is not None:
        on_start(summary)
    window = PER_WORKER_IN_FLIGHT * max(len(workers), 1) + 1
    queue = iter(jobs)
    running: dict[Any, Job] = {}

    def submit() -> Any | None:
        job = next(queue, None)
        if job is None:
            return None
        data = None
        if send_data:  # scattered apart from the task: the recording is data, not part of the task graph
            try:
                data = client.scatter(Path(job.path).read_bytes(), hash=False)
            except OSError as exc:
                finished(Outcome(job.trial_id, job.settings_hash, False,
                                 error=f"{job.path}: cannot be read ({exc.strerror or exc})"))
                return submit()
        future = client.submit(run_job, job, data, key=f"reanalyze-{job.settings_hash[:16]}-{job.trial_id}",
                               pure=False)
        running[future] = job
        return future

    pending = as_completed([f for f in (submit() for _ in range(window)) if f is not None])
    try:
        for future in pending:
            job = running.pop(future)
            try:
                outcome = future.result()
            except Exception as exc:  # noqa: BLE001 - a dead worker fails its trial, not the run
                outcome = _failed(job, exc)
            future.release()
            finished(outcome)
            again = submit()
            if again is not None:
                pending.add(again)
    finally:
        for future in running:
            future.cancel()
    return summary


def warm(client: Client) -> list[str]:
    """Import the pipeline on every worker (benchmarks time the tasks, not the imports)."""
    return sorted(client.run(warm_up).values())


__all__ = ["ClusterSpec", "dask_client", "dashboard_link", "reanalyse", "plan_jobs", "RunSummary", "warm",
           "local_workers"]

"""One trial under one settings: what a Dask worker runs.

A task never touches the catalog: it reads the recording (from the archive path, which every worker
must see at the same place, or from bytes the main process sent), checks it is the file the catalog
lists (sha256), runs the pipeline and the scoring, and returns an :class:`Outcome`. The main
process stores it. Everything that goes wrong in a trial (a corrupt or modified file, no UWB, no
person) comes back as a failed Outcome with one line, so one bad trial never stops the others.

A worker owns one core: the pipeline runs in one thread (``parallel=False``), OpenCV is held to one
thread, onnxruntime already is (:class:`pipeline.segmentation_model.RuntimeOptions`).
The opened segmentation model is kept per worker process and reused by its later tasks.
"""

from __future__ import annotations

import hashlib
import os
import socket
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rig.errors import RigError
from rig.score.metrics import ScoreConfig

THREAD_VARIABLES = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                    "NUMBA_NUM_THREADS": "1"}
"""Set in every local worker's environment before it starts (remote workers: see docs/reanalysis.md)."""

_segmenters: dict[str, Any] = {}
_model_digests: dict[str, str] = {}


@dataclass(frozen=True)
class Job:
    trial_id: str
    path: str
    """The recording, absolute, as the archive's path (workers read it there unless ``data`` is sent)."""
    sha256: str
    """The catalog's sha256 of the recording: a file that differs is not analysed as if it were it."""
    settings_hash: str
    config: ScoreConfig
    model_sha256: str | None
    """The segmentation model the settings name (None with the simulator's masks)."""
    data: bytes | None = None


@dataclass
class Outcome:
    trial_id: str
    settings_hash: str
    ok: bool
    scores: dict[str, Any] | None = None
    error: str = ""
    elapsed_s: float = 0.0
    cpu_s: float = 0.0
    """CPU seconds of the worker process over the task (all its threads): on a shared machine, what the
    trial cost apart from waiting for a core."""
    worker: str = field(default_factory=lambda: f"{socket.gethostname()}:{os.getpid()}")


def one_thread() -> None:
    """Hold OpenCV to one thread in this process (the environment variables, :data:`THREAD_VARIABLES`, cover
    OpenMP, BLAS and numba only when set before they load; the pipeline's numba loops are not parallel)."""
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        pass


def _segmenter(job: Job) -> Any:
    """The worker's opened model for the job's settings; RigError if this worker's model is not the one named."""
    config = job.config.pipeline
    if config.truth_masks:
        return None
    from pipeline.models.registry import default_model_path
    from pipeline.segmentation_model import ModelSpec, PersonSegmenter

    spec = config.model if isinstance(config.model, ModelSpec) else None
    path = Path(spec.path if spec is not None and spec.path else
                (config.model if spec is None and config.model else default_model_path()))
    key = f"{path.resolve()}|{spec!r}"
    if key not in _model_digests:
        try:
            _model_digests[key] = hashlib.sha256(path.read_bytes()).hexdigest()
        except OSError as exc:
            raise RigError(f"worker {socket.gethostname()}: segmentation model {path}: {exc.strerror or exc} "
                           "(rig models build on every worker machine)") from None
    if job.model_sha256 is not None and _model_digests[key] != job.model_sha256:
        raise RigError(f"worker {socket.gethostname()}: its segmentation model {path} has sha256 "
                       f"{_model_digests[key][:12]}…, the settings name {job.model_sha256[:12]}…")
    if key not in _segmenters:
        _segmenters[key] = PersonSegmenter(spec or path)
    return _segmenters[key]


def _truth(path: Path, matched: Any) -> list[dict[str, Any]]:
    """Per LiDAR target, the simulated person's true mean rate and the MICP rate's error against it
    (simulated recordings only; [] without ``/sim/truth``)."""
    import math

    from rig.report.references import TruthProblem, match_truth, read_truth

    try:
        people = read_truth(path, matched.first.stamp_ns)
    except TruthProblem:
        return []
    if not people:
        return []
    out = []
    for target, person in zip(matched.lidar.targets, match_truth([t.bbox_px for t in matched.lidar.targets], people)):
        if person is None or not math.isfinite(person.mean_rate_bpm) or person.mean_rate_bpm <= 0:
            continue
        rate = float(target.micp.rate_bpm)
        error = abs(rate - person.mean_rate_bpm) if math.isfinite(rate) else float("nan")
        out.append({"target": target.id, "person": person.pseudonym, "truth_rate_bpm": person.mean_rate_bpm,
                    "micp_rate_bpm": rate, "error_bpm": error,
                    "relative_error_pct": error / person.mean_rate_bpm * 100.0})
    return out


def analyse(job: Job, path: Path) -> dict[str, Any]:
    """The scores of one recording under the job's settings (RigError with one line if it cannot be scored)."""
    from rig.score import catalog_scores, match_respiration, score_matched

    matched = match_respiration(path, job.config, parallel=False, segmenter=_segmenter(job))
    report = score_matched(path, matched, job.config)
    scores = catalog_scores(report)
    scores["targets"] = [{k: v for k, v in t.summary().items() if k != "rate_series"} for t in matched.lidar.targets]
    scores["truth"] = _truth(path, matched)
    scores["warnings"] = report.warnings
    return scores


def _checked_path(job: Job, folder: str) -> Path:
    if job.data is not None:
        if hashlib.sha256(job.data).hexdigest() != job.sha256:
            raise RigError(f"{job.path}: the bytes sent differ from the catalog's sha256 {job.sha256[:12]}…")
        path = Path(folder) / Path(job.path).name
        path.write_bytes(job.data)
        return path
    path = Path(job.path)
    try:
        digest = hashlib.sha256()
        with open(path, "rb") as stream:
            for block in iter(lambda: stream.read(1 << 20), b""):
                digest.update(block)
    except OSError as exc:
        raise RigError(f"{path}: cannot be read on worker {socket.gethostname()} ({exc.strerror or exc}); workers "
                       "read the archive at the same path (or use --send-data)") from None
    if digest.hexdigest() != job.sha256:
        raise RigError(f"{path}: modified since it was catalogued (sha256 {digest.hexdigest()[:12]}… is not the "
                       f"catalog's {job.sha256[:12]}…; rig sessions verify)")
    return path


def run_job(job: Job, data: bytes | None = None) -> Outcome:
    """Analyse and score one trial; every failure becomes a failed Outcome with one line. ``data``: the
    recording's bytes, sent apart from the job (scattered to the worker) with ``--send-data``."""
    import dataclasses

    from rig.crash_log import one_line

    if data is not None:
        job = dataclasses.replace(job, data=data)
    started, cpu = time.perf_counter(), time.process_time()
    one_thread()
    try:
        with tempfile.TemporaryDirectory(prefix="rig-reanalyze-") as folder:
            scores = analyse(job, _checked_path(job, folder))
        return Outcome(job.trial_id, job.settings_hash, True, scores, elapsed_s=time.perf_counter() - started,
                       cpu_s=time.process_time() - cpu)
    except RigError as exc:
        error = " ".join(str(exc).split())  # one line, whatever the message held
    except Exception as exc:  # noqa: BLE001 - a bug or a broken file in one trial must not stop the others
        error = one_line(exc)
    return Outcome(job.trial_id, job.settings_hash, False, error=error, elapsed_s=time.perf_counter() - started,
                   cpu_s=time.process_time() - cpu)


def warm_up() -> str:
    """Import what a task needs (a worker's first task should not pay it inside a measurement)."""
    one_thread()
    import pipeline.analyze  # noqa: F401
    import rig.score  # noqa: F401
    from rig.report import references  # noqa: F401

    return f"{socket.gethostname()}:{os.getpid()}"


__all__ = ["Job", "Outcome", "run_job", "analyse", "warm_up", "one_thread", "THREAD_VARIABLES"]

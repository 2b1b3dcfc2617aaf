"""``rig run PROTOCOL``: a protocol's trials on the rig, with the operator in the loop.

The flow (:func:`run_protocol`):

1. the protocol's parameters (defaults from the paper, ``--set`` overrides) and the participants'
   pseudonyms are checked;
2. the protocol is dry-run against :class:`protocols.api.PlanningRig`: the plan, its total duration
   and every limit it checks (the rig profile's, which ``--set`` may only tighten) are printed, and
   nothing moves if one fails (``--dry-run`` stops here);
3. in the lab, every device the rig profile names must be found before anything is created;
4. a session is created in the archive (or, with ``--resume``, reopened: finished trials are skipped);
5. each trial: the operator is prompted to set it up, a :class:`rig.record.session.RecordingSession`
   over the device set records into ``<session dir>/<trial>.mcap``, the base runs its motion profile
   as a task, the console's status line shows elapsed time, frames, drops, UWB rate, clock sync and
   battery, and the live analysis's LiDAR and UWB rates per person with its warnings (:mod:`rig.live`);
   then the trial is added to the catalog, gated on its data quality (:mod:`rig.quality`: delivered
   rates, drops by cause, gaps, clock sync), scored against the UWB reference (:mod:`rig.score`), gated again on its tracking and RoI, and the scores stored. A trial outside
   the rig profile's ``[quality]`` limits is catalogued ``degraded`` with the reasons.

With ``live`` (``rig run``, unless ``--no-live``) one Foxglove WebSocket (:mod:`rig.live.server`) serves every
trial's streams while they are recorded; it listens before anything is created and stays up for the session.

Ctrl-C, SIGTERM, a lost device or any error: the base is stopped first, then the trial is marked
aborted in its file (an event and ``outcome`` metadata) and in the catalog, and everything recorded
is kept; the shutdown cannot be interrupted by a second Ctrl-C.

The lab and ``--sim`` differ only in the device set (:mod:`rig.device_set`): with ``--sim`` each
trial gets the three simulators on one scene built from the trial's conditions.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from protocols import get_protocol
from protocols.api import (
    Analysis,
    BackAndForthProfile,
    Limits,
    Plan,
    TrialConditions,
    apply_overrides,
    make_conditions,
    make_plan,
    params_json,
)
from rig import quality as gates
from rig.archive import FINISHED, Archive, default_root, validate_pseudonym
from rig.console import OperatorConsole
from rig.device_set import DeviceSet, LabDeviceSet
from rig.errors import RigError
from rig.format import topics
from rig.interrupts import OperatorAbort, deferred_interrupts, reason_of, sigterm_as_abort
from rig.live.server import live_view
from rig.outputs import atomic_output
from rig.record.motion import ProfileTask
from rig.record.session import RecordingSession, SessionConfig

if TYPE_CHECKING:
    from rig.live.server import LiveServer

log = logging.getLogger(__name__)

STATUS_PERIOD_S = 0.25


# -- results ------------------------------------------------------------------------------------
@dataclass
class TrialResult:
    name: str
    conditions: dict[str, Any]
    status: str
    """complete | degraded (recorded whole, outside the quality limits) | aborted | skipped (finished in an
    earlier run of a resumed session)"""
    path: Path | None = None
    scores: dict[str, Any] | None = None
    error: str | None = None
    lidar_hz: float | None = None
    uwb_hz: float | None = None
    dropped: int = 0
    quality: dict[str, Any] | None = None
    """The gates' numbers, verdict and reasons, as catalogued (:func:`rig.quality.catalog_json`)."""

    @property
    def reasons(self) -> list[str]:
        return list((self.quality or {}).get("reasons") or [])

    def rate_pair(self) -> dict[str, Any]:
        pairs = (self.scores or {}).get("pairs") or []
        return pairs[0] if pairs else {}


@dataclass
class SessionResult:
    session_id: str | None
    """None for a dry run."""
    protocol: str
    participants: tuple[str, ...]
    plan: Plan
    trials: list[TrialResult] = field(default_factory=list)
    dry_run: bool = False
    interrupted: str | None = None


@dataclass
class RunHooks:
    """Callbacks for tests and the demo (a hook may raise KeyboardInterrupt to act as Ctrl-C)."""

    on_trial_started: Callable[["LiveTrial"], None] | None = None
    on_tick: Callable[["LiveTrial", float], None] | None = None
    """Called about every 0.25 s while a trial waits, with the seconds elapsed in that wait."""


# -- one live trial -----------------------------------------------------------------------------
class LiveTrial:
    """:class:`protocols.api.TrialAPI` on recording devices (or a no-op for a finished trial)."""

    def __init__(self, rig: "LiveRig", conditions: TrialConditions, recording: RecordingSession | None,
                 planned_s: float) -> None:
        self.rig = rig
        self.conditions = conditions
        self.recording = recording
        """The devices recording this trial (None for a trial finished in an earlier run)."""
        self.skipped = recording is None
        self.planned_s = planned_s
        self.started = time.monotonic()
        self.tasks: list[ProfileTask] = []

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.started

    def mark(self, message: str) -> None:
        if self.recording is not None:
            self.recording.recorder.event(message, name="protocol")

    @contextlib.contextmanager
    def move(self, profile: BackAndForthProfile) -> Iterator[None]:
        if self.recording is None:
            yield
            return
        assert self.recording.robot is not None
        task = ProfileTask(self.recording.robot, profile).start()
        self.tasks.append(task)
        try:
            yield
        finally:
            self.stop_motion()

    def stop_motion(self) -> None:
        """Stop every profile task, and the base."""
        for task in self.tasks:
            task.stop_event.set()
        if self.recording is not None:
            self.recording.stop_base()
        for task in self.tasks:
            task.stop()

    def wait(self, seconds: float) -> None:
        """Record for ``seconds``, updating the status line; a device or disk failure raises."""
        if self.recording is None:
            return
        start = time.monotonic()
        while (waited := time.monotonic() - start) < seconds:
            self._raise_on_failure()
            self.rig.console.status(self)
            if self.rig.hooks.on_tick is not None:
                self.rig.hooks.on_tick(self, waited)
            time.sleep(min(STATUS_PERIOD_S, max(seconds - waited, 0.0)))
        self._raise_on_failure()

    def _raise_on_failure(self) -> None:
        assert self.recording is not None
        failure = self.recording.failure()
        if failure is not None:
            raise RigError(f"trial {self.conditions.name}: {failure}")
        failed = next((t.error for t in self.tasks if t.error), None)
        if failed:
            raise RigError(f"trial {self.conditions.name}: motion failed: {failed}")

    def countdown(self, seconds: int) -> None:
        if self.recording is not None:
            self.rig.console.countdown(seconds)
            self.mark(f"countdown {seconds} s done")

    def status(self) -> dict[str, Any]:
        """What the operator's status line shows."""
        assert self.recording is not None
        rec = self.recording
        stats = rec.recorder.stats()
        elapsed = max(self.elapsed_s, 1e-3)
        l515 = rec.l515.stats() if rec.l515 is not None else {}
        x4 = rec.x4m05.stats() if rec.x4m05 is not None else {}
        dropped = sum(stats["dropped"].values()) + int(l515.get("driver_dropped", 0)) + int(x4.get("device_missing", 0))
        clocks = [s.clock.sync for s in (rec.l515, rec.x4m05, rec.robot) if s is not None]
        synced = sum(c.synchronised for c in clocks)
        scales = [seg.scale_s for c in clocks for seg in c.segments[-1:]]
        base = rec.robot.base if rec.robot is not None else None
        battery = base.latest.telemetry.battery_pct if base is not None and base.latest is not None else None
        return {"elapsed_s": elapsed, "frames": int(l515.get("frames", 0)), "dropped": dropped,
                "uwb_hz": int(x4.get("frames", 0)) / elapsed, "clocks_synced": synced, "clocks": len(clocks),
                "sync_scale_ms": max(scales) * 1e3 if scales else None, "battery_pct": battery}


# -- the live rig -------------------------------------------------------------------------------
class LiveRig:
    """:class:`protocols.api.RigAPI` that records: one archive session, one recording per trial."""

    def __init__(self, archive: Archive, session_id: str, protocol: str, participants: Sequence[str], plan: Plan,
                 seed: int, console: OperatorConsole, hooks: RunHooks, device_set: DeviceSet, limits: Limits,
                 live: bool = True, live_view: "LiveServer | None" = None) -> None:
        self.archive = archive
        self.live = live
        """Live analysis beside each trial's recorder (:mod:`rig.live`): rates and warnings on the status line."""
        self.live_view = live_view
        """The Foxglove WebSocket serving every trial of the session (None with --no-live)."""
        self.device_set = device_set
        self.plan_limits = limits
        self.session = archive.session(session_id)
        self.protocol = protocol
        self.participants = tuple(participants)
        self.plan = plan
        self.seed = seed
        self.console = console
        self.hooks = hooks
        self.results: list[TrialResult] = []
        self._planned = {t.conditions.name: t for t in plan.trials}
        self._current: LiveTrial | None = None

    def prompt(self, message: str) -> None:
        self.console.prompt(message)

    def countdown(self, seconds: int) -> None:
        if self._current is not None:
            self._current.countdown(seconds)

    def finished(self, name: str) -> bool:
        """A trial of this name (or a retry of it) is complete in the catalog."""
        return any(t.status in FINISHED and (t.name == name or t.name.startswith(f"{name}-"))
                   for t in self.archive.trials(self.session.id))

    def _complete(self, name: str, unscored: bool = False) -> Any:
        """The catalogued complete trial of this name or a retry of it (only an unscored one if asked)."""
        return next((t for t in self.archive.trials(self.session.id)
                     if t.status in FINISHED and (t.name == name or t.name.startswith(f"{name}-"))
                     and (not unscored or t.scores is None)), None)

    def recover_interrupted(self) -> None:
        """A resumed session: trials whose writer was killed are rebuilt and catalogued ``recovered``."""
        for t in self.archive.trials(self.session.id):
            if t.status not in ("recording", "interrupted") or t.original:
                continue
            try:
                recovered = self.archive.recover_trial(t.id)
                self.console.note(f"{t.name}: interrupted in an earlier run; {recovered.reason}")
            except RigError as exc:
                self.archive.mark_trial(t.id, "interrupted", f"{t.reason + '; ' if t.reason else ''}not recoverable: {exc}")
                self.console.note(f"{t.name}: interrupted in an earlier run and not recoverable: {exc}")

    def _fresh_name(self, name: str) -> str:
        """``name``, or ``name-2``, ``name-3`` … when aborted attempts hold the earlier names."""
        taken = {t.name for t in self.archive.trials(self.session.id)}
        folder = self.archive.session_dir(self.session)
        attempt, candidate = 1, name
        while candidate in taken or (folder / f"{candidate}.mcap").exists():
            attempt += 1
            candidate = f"{name}-{attempt}"
        return candidate

    @contextlib.contextmanager
    def trial(self, name: str, *, setup: str | None = None, analyses: Sequence[Analysis] = (),
              **conditions: Any) -> Iterator[LiveTrial]:
        made = make_conditions(name, self.participants, conditions)
        planned = self._planned[name]
        if self.finished(name):
            self.console.note(f"{name}: finished in an earlier run, skipped")
            skipped = TrialResult(name, made.to_json(), "skipped")
            unscored = self._complete(name, unscored=True)
            if unscored is not None:  # its scoring was killed: score it now
                self.console.note(f"{unscored.name}: complete but never scored")
                skipped.scores = self._score(unscored.id, self.archive.trial_path(unscored), made, analyses)
            self.results.append(skipped)
            self.console.done_s += planned.duration_s
            yield LiveTrial(self, made, None, planned.duration_s)
            return
        if setup:
            self.console.prompt(setup)
        index = list(self._planned).index(name)
        file_name = self._fresh_name(name)
        catalogued = self.archive.begin_trial(self.session.id, file_name)  # before the first byte: a kill shows
        path = self.archive.trial_path(catalogued)
        envelope = self.plan_limits.envelope_m(planned.motions[0]) if planned.motions else (-0.02, 0.02)
        recording = RecordingSession(self.device_set, SessionConfig(
            output=path, conditions=made, trial_metadata={"protocol": self.protocol, "session": self.session.id},
            planned_s=planned.duration_s, seed=self.seed + index, travel_limits_m=envelope, live=self.live, live_view=self.live_view))
        trial = LiveTrial(self, made, recording, planned.duration_s)
        self._current = trial
        error: BaseException | None = None
        try:
            self.console.trial_started(made, index, len(self._planned))
            recording.start()
            trial.started = time.monotonic()
            if self.hooks.on_trial_started is not None:
                self.hooks.on_trial_started(trial)
            yield trial
        except BaseException as exc:
            error = exc
            raise
        finally:
            self._current = None
            with deferred_interrupts(on_signal=self._shutdown_notice) as pending:
                result = self._finish(trial, catalogued.id, error)
            self.results.append(result)
            if result.status in FINISHED and not pending:
                # Scoring is not part of the safe shutdown: Ctrl-C here leaves the trial complete but
                # unscored, which --resume (or rig score) scores later.
                result.scores = self._score(catalogued.id, self.archive.trial_path(catalogued), trial.conditions,
                                            analyses)
                if "error" in result.scores:
                    result.error = result.scores["error"]
                gated = self.archive.trial(catalogued.id)
                result.status, result.quality = gated.status, gated.quality
            self.console.trial_finished(result, planned.duration_s)
            if pending and error is None:
                raise OperatorAbort(f"{pending[0]} during shutdown")

    def _shutdown_notice(self, signal_name: str) -> None:
        self.console.note(f"{signal_name}: stopping the base and closing the trial's file first; this cannot be "
                          "cut short (the session then ends)")

    def _finish(self, trial: LiveTrial, trial_id: str, error: BaseException | None) -> TrialResult:
        """Base first, then the file (outcome marked), then the catalog."""
        recording = trial.recording
        assert recording is not None
        trial.stop_motion()
        reason = reason_of(error)
        status = "aborted" if error is not None else "complete"
        if recording.recorder.accepting:
            if error is not None:
                recording.recorder.event(f"trial aborted: {reason}", level="error", name="rig")
            with contextlib.suppress(RigError):
                recording.recorder.add_metadata("outcome", {"status": status, "reason": reason or "",
                                                            "elapsed_s": round(trial.elapsed_s, 3)})
        recording.request_stop(f"aborted: {reason}" if error is not None else "complete")
        summary = recording.close()
        result = TrialResult(trial.conditions.name, trial.conditions.to_json(), status, summary.path,
                             error=reason, dropped=sum(summary.dropped.values()))
        seconds = max(summary.seconds, 1e-3)
        result.lidar_hz = summary.messages.get(topics.DEPTH, 0) / seconds
        result.uwb_hz = summary.messages.get(topics.UWB_BASEBAND, 0) / seconds
        if summary.error and status == "complete":
            status = result.status = "aborted"
            reason = result.error = summary.error
        if not summary.path.exists():  # nothing was recorded (the recorder could not start)
            self.archive.forget_trial(trial_id)
            return result
        try:
            self.archive.finish_trial(trial_id, status, reason or "")
        except RigError as exc:  # unreadable: catalogued interrupted, with the reason
            result.status, result.error = "aborted", str(exc)
            return result
        # The recording's gate: what the recorder, the drivers and the clock fits measured (an aborted
        # trial keeps its status; its numbers are catalogued all the same).
        measured = gates.measure_session(recording, summary)
        limits = self.device_set.profile.quality
        gated = self.archive.set_quality(trial_id, gates.catalog_json(measured, gates.judge(measured, limits), limits))
        result.status = gated.status if status == "complete" else status
        result.quality = gated.quality
        streams = {s.topic: s for s in measured.streams}  # the console's rates: over each stream's own window
        result.lidar_hz = streams[topics.DEPTH].delivered_hz
        result.uwb_hz = streams[topics.UWB_BASEBAND].delivered_hz
        return result

    def _score(self, trial_id: str, path: Path, conditions: TrialConditions, analyses: Sequence[Analysis]) -> dict[str, Any]:
        from rig.pipeline_outputs import outputs_path, write_pipeline_outputs
        from rig.score import catalog_scores, match_respiration, score_matched, score_path
        from rig.score.cli import gate_scored

        self.console.note(f"{conditions.name}: scoring against the UWB reference … (Ctrl-C leaves it for --resume)")
        try:
            matched = match_respiration(path)
            report = score_matched(path, matched)
            data = report.to_json()
            # Both derived from the (never rewritten) recording: a re-score after --resume replaces them.
            with atomic_output(score_path(path), inputs=[path], force=True) as tmp:
                tmp.write_text(json.dumps(data, indent=1))
            write_pipeline_outputs(matched.lidar, outputs_path(path), source=path, radar=matched.radar, force=True)
            scores = catalog_scores(report)
            for analysis in analyses:
                scores.update(analysis(path, conditions, data))
        except RigError as exc:
            scores = {"error": str(exc)}
        self.archive.set_scores(trial_id, scores)
        # The scoring step's gate: the recording's numbers plus tracking and RoI, as rig score gates them.
        gate_scored(self.archive, trial_id, path, scores)
        return scores


# -- the whole run ------------------------------------------------------------------------------
def check_participants(participants: Sequence[str], needed: int, protocol: str) -> tuple[str, ...]:
    names = tuple(validate_pseudonym(p) for p in participants)
    if len(names) != needed:
        flags = " ".join(f"--participant P{7 + i:02d}" for i in range(needed))
        raise RigError(f"protocol {protocol} seats {needed} participant(s), got {len(names)}: use {flags}")
    if len(set(names)) != len(names):
        raise RigError(f"participants {', '.join(names)}: the same pseudonym twice")
    return names


def _resume_params(archive: Archive, session_id: str, protocol: str, participants: tuple[str, ...]) -> dict[str, Any]:
    """The parameters an archived session was started with (lists back to tuples)."""
    session = archive.session(session_id)
    if session.protocol != protocol:
        raise RigError(f"--resume {session_id}: that session ran protocol {session.protocol}, not {protocol}")
    stored = session.conditions.get("participants") or [session.participant]
    if tuple(stored) != participants:
        raise RigError(f"--resume {session_id}: that session's participants are {', '.join(stored)}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in (session.conditions.get("params") or {}).items()}


def resolve_params(spec: Any, overrides: dict[str, Any], stored: dict[str, Any] | None) -> Any:
    """Defaults + ``--set``; for a resumed session its stored parameters, which ``--set`` must not change."""
    if stored is None:
        return apply_overrides(spec.params_type(), overrides, spec.name)
    params = apply_overrides(spec.params_type(), stored, spec.name)
    changed = apply_overrides(params, overrides, spec.name)
    if changed != params:
        differing = [k for k in overrides if getattr(changed, k) != getattr(params, k)]
        key = differing[0]
        raise RigError(f"--set {key}={overrides[key]}: the resumed session was started with "
                       f"{key}={getattr(params, key)}; a resumed session keeps its parameters")
    return params


def check_operator(assume_yes: bool) -> None:
    """Prompts need a person at a terminal (or --yes): known before a session is created, not at the first prompt."""
    import sys

    if assume_yes:
        return
    stdin = sys.stdin
    if stdin is None or stdin.closed or not stdin.isatty():
        raise RigError("no operator at the terminal (stdin is not a terminal); answer prompts with --yes")


def check_disk(plan: Plan, root: Path | str | None) -> None:
    """The longest trial fits on the archive's disk, with the recorder's reserve (checked again per trial)."""
    import shutil

    from rig.record.recorder import RecorderConfig

    folder = Path(root) if root is not None else default_root()
    existing = next((p for p in [folder, *folder.resolve().parents] if p.exists()), Path("/"))
    config = RecorderConfig()
    longest = max(t.duration_s for t in plan.trials)
    needed = config.expected_bytes_per_s * (longest + 30.0) + config.reserve_bytes
    free = shutil.disk_usage(existing).free
    if free < needed:
        raise RigError(f"{folder}: {free / 1e9:.1f} GB free, the longest trial ({longest:.0f} s) needs "
                       f"~{needed / 1e9:.1f} GB; free space or shorten trial_s")


def choose_device_set(sim: bool, rig: str | Path | None) -> DeviceSet:
    """``--sim``: the simulated set (on ``--rig``'s profile if given, else the built-in ``sim``); else the lab's."""
    from rig.profile import find_profile

    if sim:
        from rig.sim_device_set import SimulatedDeviceSet  # the lab path never imports a simulator

        return SimulatedDeviceSet(find_profile(rig) if rig is not None else None)
    return LabDeviceSet(find_profile(rig))


def run_protocol(name: str, participant: str | Sequence[str], sim: bool = True,
                 overrides: dict[str, Any] | None = None, root: Path | str | None = None, assume_yes: bool = True,
                 dry_run: bool = False, resume: str | None = None, hooks: RunHooks | None = None,
                 quiet: bool = False, rig: str | Path | None = None,
                 device_set: DeviceSet | None = None, live: bool = True) -> SessionResult:
    """Plan, check, record, score and catalog one protocol session (see the module docstring).

    The devices are ``device_set``, else the simulated set (``sim``) or the lab's from the rig
    profile (``rig``: ``--rig``). ``overrides`` are ``--set`` values (text, or typed values from
    Python). ``live``: the live analysis beside each trial's recorder, and the trials served on the profile's
    ``[live]`` Foxglove WebSocket. A KeyboardInterrupt (Ctrl-C, SIGTERM) ends the session after the current trial
    is shut down and is re-raised.
    """
    spec = get_protocol(name)
    participants = check_participants([participant] if isinstance(participant, str) else list(participant),
                                      spec.participants, name)
    overrides = dict(overrides or {})
    device_set = device_set or choose_device_set(sim, rig)
    profile = device_set.profile
    archive_root = Path(root) if root is not None else default_root(profile.archive_root())
    archive = Archive(archive_root) if resume else None  # a new session's archive is touched only once devices are found
    stored = _resume_params(archive, resume, name, participants) if resume is not None and archive else None
    params = resolve_params(spec, overrides, stored)
    limits = Limits.of_profile(profile, params.min_clearance_m)
    plan = make_plan(name, spec.run, params, participants, limits)
    console = OperatorConsole(assume_yes, plan.total_s, quiet=quiet)
    console.show_plan(plan)
    result = SessionResult(None, name, participants, plan, dry_run=dry_run)
    if not plan.ok:
        first = plan.failures()[0]
        raise RigError(f"plan check failed, nothing moved: {first.what}: {first.detail}"
                       + (f" (and {len(plan.failures()) - 1} more)" if len(plan.failures()) > 1 else ""))
    if dry_run:
        console.note(f"dry run: {len(plan.trials)} trial(s), {plan.total_s:.0f} s of recording; nothing moved")
        return result
    check_operator(assume_yes)
    check_disk(plan, archive_root)
    device_set.check_present()
    archive = archive or Archive(archive_root)
    with live_view(profile, live, console.note) as live_server, archive:
        session_id = resume or archive.create_session(
            participants[0], name, {"participants": list(participants), "params": params_json(params)},
            devices=["lidar:l515", "uwb:x4m05", "robot_base"],
            notes=f"{device_set.source} rig, profile {profile.name} ({profile.source})").id
        result.session_id = session_id
        rig_api = LiveRig(archive, session_id, name, participants, plan, params.seed, console, hooks or RunHooks(),
                          device_set, limits, live=live, live_view=live_server)
        console.note(f"session {session_id} in {archive.root}")
        try:
            with archive.lock_session(session_id), sigterm_as_abort():
                if resume:
                    rig_api.recover_interrupted()
                spec.run(rig_api, params)
        except KeyboardInterrupt as exc:
            result.interrupted = reason_of(exc)
            raise
        finally:
            result.trials = rig_api.results
            console.summary(result)
    return result


__all__ = ["run_protocol", "SessionResult", "TrialResult", "RunHooks", "LiveRig", "LiveTrial", "choose_device_set"]

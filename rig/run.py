"""``rig run PROTOCOL``: a protocol's trials on the rig, with the operator in the loop.

The flow (:func:`run_protocol`):

1. the protocol's parameters (defaults from the paper, ``--set`` overrides) and the participants'
   pseudonyms are checked;
2. the protocol is dry-run against :class:`protocols.api.PlanningRig`: the plan, its total duration
   and every limit it checks are printed, and nothing moves if one fails (``--dry-run`` stops here);
3. a session is created in the archive (or, with ``--resume``, reopened: finished trials are skipped);
4. each trial: the operator is prompted to set it up, the devices record into
   ``<session dir>/<trial>.mcap``, the base runs its motion profile as a task, a live status line
   shows elapsed time, frames, drops, UWB rate, clock sync and battery; then the trial is added to
   the catalog, scored against the UWB reference (:mod:`rig.score`) and the scores stored.

Ctrl-C, SIGTERM or an error at any point: the base is stopped first, then the trial is marked
aborted in its file (an event and ``outcome`` metadata) and in the catalog, and everything recorded
is kept; the shutdown cannot be interrupted by a second Ctrl-C.

With ``--sim`` each trial gets the three simulators on one scene built from the trial's
conditions (people, distances, yaw), the base driven by the robot simulator through the real BLE
driver (:class:`SimTrialRecording`, a :class:`rig.record.session.SimSession`).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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
    parse_overrides,
)
from rig.archive import Archive, validate_pseudonym
from rig.errors import RigError
from rig.record.session import SimSession, SimSessionConfig

log = logging.getLogger(__name__)

STATUS_PERIOD_S = 0.25


# -- results ------------------------------------------------------------------------------------
@dataclass
class TrialResult:
    name: str
    conditions: dict[str, Any]
    status: str
    """complete | aborted | skipped (finished in an earlier run of a resumed session)"""
    path: Path | None = None
    scores: dict[str, Any] | None = None
    error: str | None = None
    lidar_hz: float | None = None
    uwb_hz: float | None = None
    dropped: int = 0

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


# -- interrupts ---------------------------------------------------------------------------------
class OperatorAbort(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C."""


@contextlib.contextmanager
def sigterm_as_abort() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def abort(_signum: int, _frame: Any) -> None:
        raise OperatorAbort("SIGTERM")

    previous = signal.signal(signal.SIGTERM, abort)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[list[str]]:
    """Shutdown must run to the end: Ctrl-C/SIGTERM meanwhile are remembered, not raised."""
    pending: list[str] = []
    if threading.current_thread() is not threading.main_thread():
        yield pending
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in previous:
        signal.signal(sig, lambda signum, _f: pending.append(signal.Signals(signum).name))
    try:
        yield pending
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


# -- the simulated devices of one trial --------------------------------------------------------
class SimTrialRecording(SimSession):
    """The three simulators on a scene built from one trial's conditions, recorded to one MCAP.

    A :class:`SimSession` whose scene holds the trial's people (distance, yaw, side offset), whose
    trial metadata are the protocol's, and whose robot driver gets the trial's travel envelope.
    """

    def __init__(self, conditions: TrialConditions, output: Path, protocol: str, session_id: str,
                 seed: int, planned_s: float, travel_limits_m: tuple[float, float]) -> None:
        super().__init__(SimSessionConfig(output=output, duration_s=planned_s + 30.0, distance_m=conditions.distance_m,
                                          seed=seed, color=conditions.color,
                                          participant=conditions.people[0].pseudonym))
        self.conditions = conditions
        self.protocol = protocol
        self.session_id = session_id
        self.planned_s = planned_s
        self.travel_limits_m = travel_limits_m

    def start(self) -> None:
        """Recorder first (a bad destination fails before anything), then scene, devices, streams."""
        from drivers.sim.motion import CommandedBase
        from drivers.sim.people import PersonConfig
        from drivers.sim.scene import Scene, SceneConfig

        self.recorder.start()
        people = [PersonConfig(pseudonym=p.pseudonym, distance_m=p.distance_m, yaw_deg=p.yaw_deg, lateral_m=p.lateral_m)
                  for p in self.conditions.people]
        self.scene = Scene(SceneConfig(people=people, motion=CommandedBase(), seed=self.config.seed))
        self._start_l515()
        self._start_x4m05()
        self._start_robot()
        self._write_trial_metadata()
        self._start_streaming()
        self.recorder.event(f"trial {self.conditions.name} start ({self.protocol}, simulators)", name="rig")

    def robot_config(self) -> Any:
        from drivers.robot_base import RobotBaseConfig

        return RobotBaseConfig(travel_limits_m=self.travel_limits_m)

    def _write_trial_metadata(self) -> None:
        from rig.simulate import scene_metadata

        assert self.l515 is not None and self.x4m05 is not None and self.robot is not None
        info = self.l515.driver.info
        self.recorder.add_metadata("trial", {
            "protocol": self.protocol, "source": "simulator", "sensor": "l515", "session": self.session_id,
            **self.conditions.to_json(), "duration_s": self.planned_s, "seed": self.config.seed,
            "travel_limits_m": list(self.travel_limits_m),
        })
        self.recorder.add_metadata("devices", {
            "l515": {"name": info.name, "serial": info.serial, "firmware": info.firmware,
                     "product_line": info.product_line, "depth_unit_m": self.l515.driver.depth_unit_m},
            "x4m05": {"port": self.x4m05.driver.port, "firmware": self.x4_firmware,
                      "frame_rate_hz": self.x4m05.driver.frame_rate_hz},
            "robot_base": {"name": self.robot.base.config.name, "transport": "ble (bumble virtual air)"},
        })
        self.recorder.add_metadata("scene", scene_metadata(self.scene))

    # -- the base ---------------------------------------------------------------------------
    def stop_base(self, timeout_s: float = 3.0) -> bool:
        """STOP, then wait (bounded) until the base reports it is at rest; False if it did not confirm."""
        robot = self.robot
        if robot is None or robot.base is None:
            return True
        if not robot.command("stop", timeout_s=timeout_s):
            return False
        try:
            robot.run(robot.base.wait_until_idle(timeout_s), timeout_s + 1.0, "wait until at rest")
        except RigError as exc:
            self.recorder.event(f"base not confirmed at rest: {exc}", level="error", name="robot_base")
            return False
        return True


class ProfileTask:
    """A motion profile running beside the trial: one ``move_by`` per leg, each awaited until the
    base is at rest. Leg targets are absolute (−span, then 0, from the start) so odometry rounding
    never accumulates into the driver's travel limits."""

    def __init__(self, recording: SimTrialRecording, profile: BackAndForthProfile) -> None:
        self.recording = recording
        self.profile = profile
        self.stop_event = threading.Event()
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name="rig-run-motion", daemon=True)

    def start(self) -> "ProfileTask":
        self._thread.start()
        return self

    def _run(self) -> None:
        robot = self.recording.robot
        assert robot is not None and robot.base is not None
        p = self.profile
        targets = (-p.span_m, 0.0)
        leg = 0
        while not self.stop_event.is_set():
            here = robot.base.latest.position_from_start_m if robot.base.latest is not None else 0.0
            if not robot.command("move_by", distance_m=targets[leg % 2] - here, speed_m_s=p.speed_m_s,
                                 accel_m_s2=p.accel_m_s2):
                self.error = "the base refused a move (see /rig/events)"
                return
            try:
                robot.run(robot.base.wait_until_idle(p.leg_s() + 3.0), p.leg_s() + 4.0, "leg")
            except RigError as exc:
                if not self.stop_event.is_set():
                    self.error = str(exc)
                return
            leg += 1

    def stop(self) -> None:
        self.stop_event.set()
        self._thread.join(timeout=self.profile.leg_s() + 6.0)


# -- one live trial -----------------------------------------------------------------------------
class LiveTrial:
    """:class:`protocols.api.TrialAPI` on recording devices (or a no-op for a finished trial)."""

    def __init__(self, rig: "LiveRig", conditions: TrialConditions, recording: SimTrialRecording | None,
                 planned_s: float) -> None:
        self.rig = rig
        self.conditions = conditions
        self.recording = recording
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
        task = ProfileTask(self.recording, profile).start()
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
            self.recording.stop_event.wait(min(STATUS_PERIOD_S, max(seconds - waited, 0.0)))
        self._raise_on_failure()

    def _raise_on_failure(self) -> None:
        assert self.recording is not None
        if self.recording.stop_event.is_set():
            raise RigError(f"trial {self.conditions.name}: {self.recording.stop_reason}")
        for source in (self.recording.l515, self.recording.x4m05):
            if source is not None and source.lost_reported:
                raise RigError(f"trial {self.conditions.name}: {source.name} lost (see /rig/events)")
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
                 seed: int, console: "OperatorConsole", hooks: RunHooks) -> None:
        self.archive = archive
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
        return any(t.status == "complete" and (t.name == name or t.name.startswith(f"{name}-"))
                   for t in self.archive.trials(self.session.id))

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
            self.results.append(TrialResult(name, made.to_json(), "skipped"))
            self.console.done_s += planned.duration_s
            yield LiveTrial(self, made, None, planned.duration_s)
            return
        if setup:
            self.console.prompt(setup)
        index = list(self._planned).index(name)
        file_name = self._fresh_name(name)
        path = self.archive.session_dir(self.session) / f"{file_name}.mcap"
        envelope = self.plan_limits.envelope_m(planned.motions[0]) if planned.motions else (-0.02, 0.02)
        recording = SimTrialRecording(made, path, self.protocol, self.session.id, self.seed + index,
                                      planned.duration_s, envelope)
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
            with deferred_interrupts() as pending:
                result = self._finish(trial, file_name, analyses, error)
            self.results.append(result)
            self.console.trial_finished(result, planned.duration_s)
            if pending and error is None:
                raise OperatorAbort(f"{pending[0]} during shutdown")

    plan_limits: Limits  # set by run_protocol

    def _finish(self, trial: LiveTrial, file_name: str, analyses: Sequence[Analysis],
                error: BaseException | None) -> TrialResult:
        """Base first, then the file (outcome marked), then the catalog, then the score."""
        recording = trial.recording
        assert recording is not None
        trial.stop_motion()
        reason = _reason(error)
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
        result.lidar_hz = summary.messages.get("/lidar/depth", 0) / seconds
        result.uwb_hz = summary.messages.get("/uwb/baseband", 0) / seconds
        if not summary.path.exists():
            return result
        try:
            catalogued = self.archive.add_trial(self.session.id, summary.path, file_name, status=status)
        except RigError as exc:
            result.error = f"{reason + '; ' if reason else ''}not catalogued: {exc}"
            return result
        if status == "complete":
            result.scores = self._score(catalogued.id, summary.path, trial.conditions, analyses)
            if "error" in result.scores:
                result.error = result.scores["error"]
        return result

    def _score(self, trial_id: str, path: Path, conditions: TrialConditions, analyses: Sequence[Analysis]) -> dict[str, Any]:
        from rig.score import catalog_scores, score_path, score_recording

        self.console.note(f"{conditions.name}: scoring against the UWB reference …")
        try:
            report = score_recording(path)
            data = report.to_json()
            score_path(path).write_text(json.dumps(data, indent=1))
            scores = catalog_scores(report)
            for analysis in analyses:
                scores.update(analysis(path, conditions, data))
        except RigError as exc:
            scores = {"error": str(exc)}
        self.archive.set_scores(trial_id, scores)
        return scores


def _reason(error: BaseException | None) -> str | None:
    if error is None:
        return None
    if isinstance(error, OperatorAbort):
        return str(error) or "SIGTERM"
    if isinstance(error, KeyboardInterrupt):
        return "Ctrl-C"
    return str(error).splitlines()[0] if str(error) else type(error).__name__


# -- the operator's console ---------------------------------------------------------------------
class OperatorConsole:
    """Prompts, countdown, the live status line and progress bar, the plan and the summary (rich)."""

    def __init__(self, assume_yes: bool, total_s: float, quiet: bool = False) -> None:
        from rich.console import Console

        console = Console(stderr=False, quiet=quiet)
        self.console = console if console.is_terminal else Console(width=150, quiet=quiet)
        self.assume_yes = assume_yes
        self.total_s = total_s
        self.done_s = 0.0
        self._live: Any = None
        self._progress: Any = None
        self._task: Any = None
        self._line = ""

    def note(self, message: str) -> None:
        self.console.print(message, highlight=False)

    def prompt(self, message: str) -> None:
        if self.assume_yes:
            self.console.print(f"[bold]operator:[/] {message} [dim](--yes)[/]", highlight=False)
            return
        self._stop_live()
        try:
            input(f"operator: {message} ")
        except EOFError:
            raise RigError("no operator at the terminal (stdin closed); answer prompts with --yes") from None

    def countdown(self, seconds: int) -> None:
        for left in range(int(seconds), 0, -1):
            self._set_line(f"starting in {left} …")
            time.sleep(1.0)

    def show_plan(self, plan: Plan) -> None:
        from rich.table import Table

        table = Table(title=f"plan: {plan.protocol} for {', '.join(plan.participants)}, {len(plan.trials)} trial(s), "
                            f"{plan.total_s / 60:.1f} min of recording")
        for column in ("trial", "conditions", "duration"):
            table.add_column(column)
        for t in plan.trials:
            table.add_row(t.conditions.name, t.conditions.describe(), f"{t.duration_s:.0f} s")
        self.console.print(table)
        checks = Table(title="limit checks")
        for column in ("check", "result", "found"):
            checks.add_column(column)
        for c in plan.checks:
            checks.add_row(c.what, "[green]ok[/]" if c.ok else "[red]FAIL[/]", c.detail)
        self.console.print(checks)

    def trial_started(self, conditions: TrialConditions, index: int, count: int) -> None:
        from rich.live import Live
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
        from rich.console import Group

        self.note(f"[{index + 1}/{count}] {conditions.name}: {conditions.describe()}")
        if self._progress is None:
            self._progress = Progress(TextColumn("session"), BarColumn(), TextColumn("{task.percentage:>3.0f} %"),
                                      TimeRemainingColumn(), console=self.console)
            self._task = self._progress.add_task("session", total=max(self.total_s, 1.0))
        self._line = ""
        group = Group(self._progress, _LineRenderable(self))
        self._live = Live(group, console=self.console, refresh_per_second=4, transient=not self.console.is_terminal)
        self._live.start()

    def _set_line(self, text: str) -> None:
        self._line = text
        if self._live is not None:
            self._live.refresh()

    def status(self, trial: LiveTrial) -> None:
        s = trial.status()
        sync = f"{s['clocks_synced']}/{s['clocks']} clocks"
        if s["sync_scale_ms"] is not None:
            sync += f" ±{s['sync_scale_ms']:.1f} ms"
        battery = "–" if s["battery_pct"] is None else f"{s['battery_pct']} %"
        self._set_line(f"{trial.conditions.name}: {s['elapsed_s']:5.1f}/{trial.planned_s:.0f} s  "
                       f"frames {s['frames']}  drops {s['dropped']}  UWB {s['uwb_hz']:.1f} Hz  sync {sync}  "
                       f"battery {battery}")
        if self._progress is not None:
            self._progress.update(self._task, completed=min(self.done_s + s["elapsed_s"], self.total_s))

    def trial_finished(self, result: TrialResult, planned_s: float) -> None:
        self.done_s += planned_s
        self._stop_live()
        colour = {"complete": "green", "aborted": "red", "skipped": "dim"}.get(result.status, "white")
        pair = result.rate_pair()
        rates = (f"LiDAR {pair.get('lidar_rate_bpm')} bpm, UWB {pair.get('uwb_rate_bpm')} bpm, "
                 f"error {pair.get('rate_error_bpm')} bpm") if pair else (result.error or "not scored")
        self.console.print(f"  {result.name}: [{colour}]{result.status}[/] – {rates}", highlight=False)

    def _stop_live(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None

    def summary(self, result: SessionResult) -> None:
        from rich.table import Table

        self._stop_live()
        table = Table(title=f"session {result.session_id}: {result.protocol}"
                            + (f" (interrupted: {result.interrupted})" if result.interrupted else ""))
        for column in ("trial", "conditions", "status", "depth Hz", "UWB Hz", "LiDAR bpm", "UWB bpm", "error bpm", "note"):
            table.add_column(column, overflow="fold")

        def num(value: Any, digits: int = 2) -> str:
            return "–" if value is None else f"{value:.{digits}f}"

        for t in result.trials:
            pair = t.rate_pair()
            describe = next((p.conditions.describe() for p in result.plan.trials if p.conditions.name == t.name), "")
            table.add_row(t.name, describe, t.status, num(t.lidar_hz, 1), num(t.uwb_hz, 1),
                          num(pair.get("lidar_rate_bpm")), num(pair.get("uwb_rate_bpm")),
                          num(pair.get("rate_error_bpm"), 3), t.error or "")
        self.console.print(table)


class _LineRenderable:
    """The live status line (re-read on every refresh)."""

    def __init__(self, console: OperatorConsole) -> None:
        self.owner = console

    def __rich__(self) -> str:
        return self.owner._line


# -- the whole run ------------------------------------------------------------------------------
def check_participants(participants: Sequence[str], needed: int, protocol: str) -> tuple[str, ...]:
    names = tuple(validate_pseudonym(p) for p in participants)
    if len(names) != needed:
        flags = " ".join(f"--participant P{7 + i:02d}" for i in range(needed))
        raise RigError(f"protocol {protocol} seats {needed} participant(s), got {len(names)}: use {flags}")
    if len(set(names)) != len(names):
        raise RigError(f"participants {', '.join(names)}: the same pseudonym twice")
    return names


def require_lab_devices() -> None:
    """Without --sim: the lab's L515, X4M05 and base must all answer (the lab session is not wired yet)."""
    import asyncio

    from rig.devices import ProbeSettings, ProbeStatus, lab_places, probe_all

    report = asyncio.run(probe_all(lab_places(), ProbeSettings(probe_timeout_s=3.0, ble_scan_timeout_s=2.0)))
    kinds = {d.kind for d in report.devices if d.status is ProbeStatus.OK}
    missing = sorted({"lidar", "radar", "robot-base"} - kinds)
    if missing:
        raise RigError(f"no lab devices found ({', '.join(missing)} missing: {'; '.join(report.notes) or 'see rig devices'}); "
                       "use --sim for the simulated rig")
    raise RigError("lab devices found, but recording protocols on lab devices is not wired yet; use --sim")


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


def run_protocol(name: str, participant: str | Sequence[str], sim: bool = True,
                 overrides: dict[str, Any] | None = None, root: Path | str | None = None, assume_yes: bool = True,
                 dry_run: bool = False, resume: str | None = None, hooks: RunHooks | None = None,
                 quiet: bool = False) -> SessionResult:
    """Plan, check, record, score and catalog one protocol session (see the module docstring).

    ``overrides`` are ``--set`` values (text, or typed values from Python). A KeyboardInterrupt
    (Ctrl-C, SIGTERM) ends the session after the current trial is shut down and is re-raised.
    """
    spec = get_protocol(name)
    participants = check_participants([participant] if isinstance(participant, str) else list(participant),
                                      spec.participants, name)
    overrides = dict(overrides or {})
    archive = Archive(root) if not dry_run or resume else None
    stored = _resume_params(archive, resume, name, participants) if resume is not None and archive else None
    params = resolve_params(spec, overrides, stored)
    limits = Limits.of_robot_base(params.min_clearance_m)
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
    if not sim:
        require_lab_devices()
    assert archive is not None
    with archive:
        session_id = resume or archive.create_session(
            participants[0], name, {"participants": list(participants), "params": params_json(params)},
            devices=["lidar:l515", "uwb:x4m05", "robot_base"], notes="simulated rig" if sim else "").id
        result.session_id = session_id
        rig = LiveRig(archive, session_id, name, participants, plan, params.seed, console, hooks or RunHooks())
        rig.plan_limits = limits
        console.note(f"session {session_id} in {archive.root}")
        try:
            with sigterm_as_abort():
                spec.run(rig, params)
        except KeyboardInterrupt as exc:
            result.interrupted = _reason(exc)
            raise
        finally:
            result.trials = rig.results
            console.summary(result)
    return result


# -- CLI ----------------------------------------------------------------------------------------
def session_json(result: SessionResult) -> dict[str, Any]:
    return {"session_id": result.session_id, "protocol": result.protocol, "participants": list(result.participants),
            "dry_run": result.dry_run, "planned_s": result.plan.total_s, "interrupted": result.interrupted,
            "checks": [dataclasses.asdict(c) for c in result.plan.checks],
            "trials": [{"name": t.name, "status": t.status, "path": str(t.path) if t.path else None,
                        "scores": t.scores, "error": t.error, "lidar_hz": t.lidar_hz, "uwb_hz": t.uwb_hz,
                        "conditions": t.conditions} for t in result.trials]}


def cli_run(args: argparse.Namespace) -> int:
    """``rig run``: exit 0 when every trial completed (or was already), 1 when one was aborted or failed to score."""
    result = run_protocol(args.protocol, args.participant, sim=args.sim, overrides=parse_overrides(args.overrides),
                          root=args.root, assume_yes=args.yes, dry_run=args.dry_run, resume=args.resume)
    if args.json:
        print(json.dumps(session_json(result)))
    bad = [t for t in result.trials if t.status == "aborted" or (t.status == "complete" and t.error)]
    return 1 if bad else 0


__all__ = ["run_protocol", "cli_run", "SessionResult", "TrialResult", "RunHooks", "LiveRig",
           "LiveTrial", "SimTrialRecording", "OperatorConsole", "session_json"]

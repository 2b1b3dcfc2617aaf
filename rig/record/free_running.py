"""``rig record``: a free-running recording of every stream, in the lab or on the simulated rig.

No protocol: one :class:`~rig.record.session.RecordingSession` over the chosen device
set until ``--duration`` elapses, Ctrl-C or SIGTERM, a device is lost or the disk
fails; with ``--speed`` the base drives back and forth (first away from the person)
within the rig profile's limits, checked like a protocol's plan before anything moves.
Stopping: the base first, then the readers, then the file, properly closed; a second
Ctrl-C during that shutdown is remembered, not obeyed. Then the recording's data-quality verdict
(:mod:`rig.quality`, the rig profile's ``[quality]`` limits) is printed: a degraded recording
exits 1. Unless ``--no-live``, every stream is served on a Foxglove WebSocket while it is recorded
(:mod:`rig.live.server`).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from protocols.api import BackAndForthProfile, Limits, Person, PlannedTrial, TrialConditions, check_plan
from rig.archive import validate_pseudonym
from rig.device_set import DeviceSet
from rig.errors import RigError
from rig.interrupts import deferred_interrupts
from rig.record.motion import ProfileTask
from rig.record.recorder import RecordSummary
from rig.quality import catalog_json, describe_streams, judge, measure_session
from rig.record.session import RecordingSession, SessionConfig

if TYPE_CHECKING:
    from rig.live.server import LiveServer

POLL_S = 0.25
SIGNAL_REASONS = {"SIGINT": "Ctrl-C", "SIGTERM": "SIGTERM"}


@dataclass(frozen=True)
class FreeRunning:
    """What ``rig record`` records under."""

    output: Path
    participant: str = "S01"
    distance_m: float = 2.0
    """The participant's distance (to their back): simulated with --sim, stated for the clearance check in the lab."""
    duration_s: float | None = None
    """None: until Ctrl-C."""
    speed_m_s: float = 0.0
    span_m: float = 0.3
    color: bool = False
    seed: int = 1
    live: bool = True
    """Live analysis beside the recorder (:mod:`rig.live`); off with ``--no-live``."""

    def conditions(self) -> TrialConditions:
        return TrialConditions(name="free-running", people=(Person(self.participant, self.distance_m),),
                               distance_m=self.distance_m, speed_m_s=self.speed_m_s,
                               span_m=self.span_m if self.speed_m_s > 0 else 0.0, color=self.color)

    def motion(self) -> BackAndForthProfile | None:
        return BackAndForthProfile(self.speed_m_s, self.span_m) if self.speed_m_s > 0 else None


def check_free_running(run: FreeRunning, limits: Limits) -> tuple[float, float]:
    """The plan checks a protocol trial gets (speed, travel, clearance, range); the driver's travel envelope."""
    validate_pseudonym(run.participant)
    if run.seed < 0:
        raise RigError(f"--seed {run.seed}: must be ≥ 0")
    if run.duration_s is not None and not (run.duration_s > 0 and run.duration_s < float("inf")):
        raise RigError(f"--duration {run.duration_s}: must be a finite number of seconds > 0")
    motion = run.motion()
    planned = PlannedTrial(run.conditions(), None, duration_s=limits.min_trial_s,
                           motions=[motion] if motion is not None else [])
    failures = [c for c in check_plan([planned], limits) if not c.ok]
    if failures:
        raise RigError(f"limit check failed, nothing moved: {failures[0].what.removeprefix('free-running: ')}: "
                       f"{failures[0].detail}")
    return limits.envelope_m(motion) if motion is not None else (-0.02, 0.02)


def record_free_running(device_set: DeviceSet, run: FreeRunning,
                        on_started: Callable[[RecordingSession], None] | None = None,
                        on_tick: Callable[[RecordingSession], None] | None = None,
                        live_view: "LiveServer | None" = None) -> tuple[RecordSummary, str | None]:
    """Record until the duration, a failure, Ctrl-C or SIGTERM (served on ``live_view`` while it records);
    returns the summary and the interruption (or None). ``on_tick`` is called about every 0.25 s while
    recording (the console's status line)."""
    limits = Limits.of_profile(device_set.profile, device_set.profile.robot_base.min_clearance_m)
    envelope = check_free_running(run, limits)
    if run.output.exists():
        raise RigError(f"{run.output}: exists; a recording is never overwritten: give another -o")
    device_set.check_present()
    session = RecordingSession(device_set, SessionConfig(
        output=run.output, conditions=run.conditions(), trial_metadata={"protocol": "free-running"},
        planned_s=run.duration_s, seed=run.seed, travel_limits_m=envelope, live=run.live, live_view=live_view))
    mover: ProfileTask | None = None

    def on_signal(name: str) -> None:
        session.request_stop(SIGNAL_REASONS.get(name, name))

    # Ctrl-C and SIGTERM only ask the session to stop: they can never land between two steps of
    # the shutdown (base first, then the file), however fast they come (a second Ctrl-C included).
    with deferred_interrupts(on_signal=on_signal) as pending:
        try:
            session.start()
            motion = run.motion()
            if motion is not None:
                assert session.robot is not None
                mover = ProfileTask(session.robot, motion).start()
            if on_started is not None:
                on_started(session)
            _wait(session, run.duration_s, mover, on_tick)
        finally:
            if mover is not None:
                mover.stop_event.set()
                session.stop_base()
                mover.stop()
            summary = session.close()
    interrupted = SIGNAL_REASONS.get(pending[0], pending[0]) if pending else None
    if not summary.path.exists() and interrupted is None:
        raise RigError(f"{summary.path}: stopped before recording started; nothing was written")
    if summary.error:
        raise RigError(summary.error)
    if interrupted is None and session.stop_reason not in ("duration reached", ""):
        raise RigError(f"{summary.path}: recording stopped early: {session.stop_reason} "
                       f"(the file is closed and readable up to there)")
    return summary, interrupted


def _wait(session: RecordingSession, duration_s: float | None, mover: ProfileTask | None,
          on_tick: Callable[[RecordingSession], None] | None = None) -> None:
    """Until the duration elapses or the session fails (a lost device, the disk, the base's motion)."""
    deadline = None if duration_s is None else time.monotonic() + duration_s
    while (failure := session.failure()) is None:
        if on_tick is not None:
            on_tick(session)
        if mover is not None and mover.error:
            session.request_stop(f"motion failed: {mover.error}")
            return
        remaining = None if deadline is None else deadline - time.monotonic()
        if remaining is not None and remaining <= 0:
            session.request_stop("duration reached")
            return
        time.sleep(POLL_S if remaining is None else min(remaining, POLL_S))
    session.request_stop(failure)


def cli_record(args: argparse.Namespace) -> int:
    """``rig record``: exit 0 when the recording ran its course, 1 when it is degraded (outside the quality
    limits), 130 when Ctrl-C/SIGTERM cut it short."""
    from rich.console import Console

    from rig import strict_json
    from rig.archive import default_root
    from rig.console import RecordConsole
    from rig.live.server import live_view, url_line
    from rig.run import choose_device_set

    device_set = choose_device_set(args.sim, args.rig)
    prefix = "sim" if device_set.simulated else "lab"
    folder = Path(args.root) if args.root is not None else default_root(device_set.profile.archive_root())
    output = Path(args.output or folder / time.strftime(f"{prefix}-%Y%m%d-%H%M%S.mcap"))
    run = FreeRunning(output=output, participant=args.participant, distance_m=args.distance,
                      duration_s=args.duration, speed_m_s=args.speed, span_m=args.span, color=args.color,
                      seed=args.seed, live=not getattr(args, "no_live", False))
    console = Console(stderr=True)
    status_line = RecordConsole(console)
    until = f"for {args.duration:g} s" if args.duration else "until Ctrl-C"
    started: list[RecordingSession] = []

    live: LiveServer | None = None

    def on_started(session: RecordingSession) -> None:
        started.append(session)
        if live is not None:
            console.print(url_line(live), soft_wrap=True)
        console.print(f"recording to {output} {until}: all devices streaming ({device_set.source}, profile "
                      f"{device_set.profile.name})", soft_wrap=True)
        status_line.start()

    try:
        with live_view(device_set.profile, not args.no_live) as live:  # announced once recording started
            summary, interrupted = record_free_running(device_set, run, on_started=on_started,
                                                       on_tick=status_line.update, live_view=live)
    finally:
        status_line.stop()
    if not summary.path.exists():
        print(f"rig: {interrupted} before recording started; nothing was written", file=sys.stderr)
        return 130
    total = sum(summary.messages.values())
    dropped = sum(summary.dropped.values())
    print(f"wrote {summary.path}: {total} messages over {summary.seconds:.1f} s, {dropped} dropped, "
          f"{summary.bytes_written / 1e6:.1f} MB" + (f" (interrupted: {interrupted})" if interrupted else ""))
    verdict, measured = None, None
    if started:
        measured = measure_session(started[0], summary)
        verdict = judge(measured, started[0].profile.quality)
        print(f"quality: {verdict.status} ({describe_streams(measured)})"
              + "".join(f"\n  degraded: {r}" for r in verdict.reasons))
    if args.json:
        strict_json.emit({"path": str(summary.path), "seconds": summary.seconds, "messages": summary.messages,
                          "dropped": summary.dropped, "bytes_written": summary.bytes_written,
                          "interrupted": interrupted or None, "live_url": live.url if live is not None else None,
                          "quality": catalog_json(measured, verdict, started[0].profile.quality)
                          if verdict is not None and measured is not None else None})
    if interrupted:
        return 130
    return 1 if verdict is not None and verdict.degraded else 0


__all__ = ["FreeRunning", "record_free_running", "cli_record", "check_free_running"]

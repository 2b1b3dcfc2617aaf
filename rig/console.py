"""The operator's console of ``rig run``: prompts, countdown, the live status line, the plan and the summary.

Everything a person at the rig sees during a protocol, drawn with rich; the trial
lifecycle (:mod:`rig.run`) calls it and never prints itself.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Any

from protocols.api import Plan, TrialConditions
from rig.errors import RigError
from rig.format import topics

if TYPE_CHECKING:
    from rig.live.status import LiveStatus
    from rig.run import LiveTrial, SessionResult, TrialResult

STATUS_COLOURS = {"complete": "green", "degraded": "red", "aborted": "red", "skipped": "dim"}
"""A degraded trial is red like an aborted one: its data are not to be trusted as they are."""


def escape(text: str) -> str:
    """Text shown as it is (a reason may hold brackets that rich would read as markup)."""
    from rich.markup import escape as rich_escape

    return rich_escape(text)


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
        for column in ("trial", "conditions", "recorded"):
            table.add_column(column)
        for t in plan.trials:
            countdown = f" ({t.countdown_s:.0f} s countdown + {t.duration_s - t.countdown_s:.0f} s)" if t.countdown_s else ""
            table.add_row(t.conditions.name, t.conditions.describe(), f"{t.duration_s:.0f} s{countdown}")
        self.console.print(table)
        self.show_checks(plan)

    def show_checks(self, plan: Plan) -> None:
        """A summary line of the limit checks, and the failing ones in full (all of them with -v)."""
        from rich.table import Table

        failed = [c for c in plan.checks if not c.ok]
        kinds = list(dict.fromkeys(c.what.split(": ", 1)[-1] for c in plan.checks))
        verdict = "[green]all passed[/]" if not failed else f"[red]{len(failed)} FAILED[/]"
        self.console.print(f"limit checks: {len(plan.checks)}, {verdict} ({'; '.join(kinds)})", highlight=False)
        shown = plan.checks if logging.getLogger().isEnabledFor(logging.DEBUG) else failed
        if not shown:
            return
        checks = Table(title="limit checks" if shown is plan.checks else "failed limit checks")
        for column in ("check", "result", "found"):
            checks.add_column(column)
        for c in shown:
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
        live = getattr(trial.recording, "live", None)
        lines = live_lines(live.status()) if live is not None else []
        self._set_line("\n".join([f"{trial.conditions.name}: {s['elapsed_s']:5.1f}/{trial.planned_s:.0f} s  "
                                   f"frames {s['frames']}  drops {s['dropped']}  UWB {s['uwb_hz']:.1f} Hz  "
                                   f"sync {sync}  battery {battery}", *lines]))
        if self._progress is not None:
            self._progress.update(self._task, completed=min(self.done_s + s["elapsed_s"], self.total_s))

    def trial_finished(self, result: TrialResult, planned_s: float) -> None:
        self.done_s += planned_s
        self._stop_live()
        colour = STATUS_COLOURS.get(result.status, "white")
        pair = result.rate_pair()
        rates = (f"LiDAR {_num(pair.get('lidar_rate_bpm'))} bpm, UWB {_num(pair.get('uwb_rate_bpm'))} bpm, "
                 f"error {_num(pair.get('rate_error_bpm'))} bpm") if pair else (result.error or "not scored")
        self.console.print(f"  {result.name}: [{colour}]{result.status}[/] – {rates}", highlight=False)
        for reason in result.reasons:
            self.console.print(f"    [red]degraded:[/] {escape(reason)}", highlight=False)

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

        for t in result.trials:
            pair = t.rate_pair()
            describe = next((p.conditions.describe() for p in result.plan.trials if p.conditions.name == t.name), "")
            colour = STATUS_COLOURS.get(t.status, "white")
            note = escape("; ".join(([t.error] if t.error else []) + t.reasons))
            table.add_row(t.name, describe, f"[{colour}]{t.status}[/]", _num(t.lidar_hz, 1), _num(t.uwb_hz, 1),
                          _num(pair.get("lidar_rate_bpm")), _num(pair.get("uwb_rate_bpm")),
                          _num(pair.get("rate_error_bpm")), f"[red]{note}[/]" if t.reasons else note)
        self.console.print(table)


def live_lines(status: LiveStatus) -> list[str]:
    """The live analysis on the console: ``live: P07 LiDAR 14.8 bpm · UWB 15.1 bpm``, then one line per warning."""
    def bpm(value: float | None) -> str:
        return "–" if value is None else f"{value:.1f}"

    people = "   ".join(f"{escape(p.name)} LiDAR {bpm(p.lidar_bpm)} bpm · UWB {bpm(p.uwb_bpm)} bpm"
                        for p in status.people)
    skipped = f"  [dim]({status.frames} frames analysed, {status.skipped} skipped)[/]" if status.frames else ""
    return [f"live: {people}{skipped}"] + [f"[yellow]live warning:[/] {escape(w)}" for w in status.warnings]


class RecordConsole:
    """``rig record``'s live status line (elapsed, frames, drops, the live rates and warnings), on stderr."""

    def __init__(self, console: Any) -> None:
        self.console = console
        self._live: Any = None
        self._line = ""

    def start(self) -> None:
        from rich.live import Live

        self._live = Live(_LineRenderable(self), console=self.console, refresh_per_second=4,
                          transient=not self.console.is_terminal)
        self._live.start()

    def update(self, session: Any) -> None:
        stats = session.recorder.stats()
        frames = stats["messages"].get(topics.DEPTH, 0)
        dropped = sum(stats["dropped"].values())
        lines = live_lines(session.live.status()) if session.live is not None else []
        self._line = "\n".join([f"recording {stats['elapsed_s']:6.1f} s  depth frames {frames}  drops {dropped}",
                                 *lines])
        if self._live is not None:
            self._live.refresh()

    def stop(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None


def _num(value: Any, digits: int = 2) -> str:
    """Rates in bpm with 2 decimals, frame rates with 1: the same in the trial lines and the summary."""
    return "–" if value is None else f"{value:.{digits}f}"


class _LineRenderable:
    """The live status line (re-read on every refresh)."""

    def __init__(self, console: Any) -> None:
        self.owner = console

    def __rich__(self) -> str:
        return self.owner._line


__all__ = ["OperatorConsole", "RecordConsole", "live_lines"]

"""The outcome of a conformance run: one row per contract clause, a table or JSON, an exit code.

Shared by every ``rig check`` so that all of them print, serialise and exit alike.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from rig import strict_json


@dataclass(frozen=True)
class ClauseResult:
    """One clause of a device contract and what the device did."""

    clause: str
    """Where the spec says it, e.g. ``§4.3 set frame rate``."""
    what: str
    """What was sent or watched, in a few words."""
    ok: bool
    detail: str
    """What was measured or received (one line); on failure, what was expected instead."""


@dataclass
class ConformanceReport:
    device: str
    target: str
    """Port, BLE address or name the device was reached at."""
    results: list[ClauseResult] = field(default_factory=list)
    elapsed_s: float = 0.0

    def add(self, clause: str, what: str, ok: bool, detail: str) -> bool:
        self.results.append(ClauseResult(clause, what, bool(ok), detail))
        return bool(ok)

    @property
    def ok(self) -> bool:
        return bool(self.results) and all(r.ok for r in self.results)

    def failures(self) -> list[ClauseResult]:
        return [r for r in self.results if not r.ok]

    def as_json(self) -> dict[str, Any]:
        return {"device": self.device, "target": self.target, "ok": self.ok, "passed": sum(r.ok for r in self.results),
                "failed": len(self.failures()), "elapsed_s": round(self.elapsed_s, 3),
                "results": [asdict(r) for r in self.results]}

    def exit_code(self) -> int:
        """0: every clause passed; 1: at least one failed."""
        return 0 if self.ok else 1


def print_report(report: ConformanceReport, as_json: bool) -> int:
    """Print the table (or one JSON object) and return the exit code."""
    if as_json:
        strict_json.emit(report.as_json())
        return report.exit_code()
    from rig import terminal
    from rich.table import Table

    console = terminal.console()
    table = Table(title=f"{report.device} conformance at {report.target} ({report.elapsed_s:.1f} s)")
    for column in ("clause", "check", "result", "detail"):
        table.add_column(column, overflow="fold")
    for r in report.results:
        table.add_row(r.clause, r.what, "[green]pass[/]" if r.ok else "[red]FAIL[/]", r.detail)
    console.print(table)
    failed = report.failures()
    console.print(f"{len(report.results) - len(failed)} passed, {len(failed)} failed", highlight=False)
    return report.exit_code()


__all__ = ["ClauseResult", "ConformanceReport", "print_report"]

"""``rig bench sync --end-to-end``: every stream's ``log_time`` in a real simulated recording against truth.

``rig bench sync`` replays modelled traffic through :class:`~rig.clock.ClockSync`;
this runs the whole rig instead: the three simulators behind their transports
(the L515's render worker and its lag included), the drivers, the recorder, on
the same :class:`~rig.record.session.RecordingSession` path as ``rig record --sim``
(:func:`~rig.record.free_running.record_free_running`). The simulated device set
writes each message's true capture time on ``/sim/capture`` (:mod:`rig.record.truth`);
the file's ``log_time`` of each device message is compared with it as recorded
(online) and after :func:`~rig.record.resync.resync_file`.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rig.errors import RigError
from rig.format import topics

GOAL_P99_MS = 1.0


@dataclass
class StreamError:
    """One topic's ``log_time`` − true capture time over a recording (seconds, signed)."""

    topic: str
    errors_s: np.ndarray
    unmatched: int
    """Recorded messages with no truth (a broken truth key, or written before the truth hook)."""

    def stats_ms(self) -> dict[str, float | int | None]:
        """p50 / p99 / max of |error| and the signed median (a bias shows there), ms; null when empty."""
        a = np.abs(self.errors_s) * 1e3
        if a.size == 0:
            return {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None, "median_signed_ms": None,
                    "unmatched": self.unmatched}
        return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 4),
                "p99_ms": round(float(np.percentile(a, 99)), 4), "max_ms": round(float(a.max()), 4),
                "median_signed_ms": round(float(np.median(self.errors_s)) * 1e3, 4), "unmatched": self.unmatched}


@dataclass
class EndToEndResult:
    seconds: float
    online: dict[str, StreamError]
    resynced: dict[str, StreamError]
    clocks: dict[str, dict[str, float | int]] = field(default_factory=dict)
    """Per device, the resync fit: segments, drift ppm, rejected samples."""
    recording: dict[str, int] = field(default_factory=dict)
    """Messages and drops as recorded."""

    def to_json(self) -> dict[str, object]:
        return {
            "seconds": round(self.seconds, 3), "goal_p99_ms": GOAL_P99_MS,
            "streams": {t: {"online": self.online[t].stats_ms(), "resync": self.resynced[t].stats_ms()}
                        for t in self.online},
            "clocks": self.clocks, "recording": self.recording,
        }

    def worst_p99_ms(self) -> float:
        values = [e.stats_ms()["p99_ms"] for e in (*self.online.values(), *self.resynced.values())]
        return max((float(v) for v in values if v is not None), default=math.inf)


def read_capture_truth(path: Path) -> dict[tuple[str, int], int]:
    """``/sim/capture`` of a recording: (topic, publish_time) → true capture time (ns, host timeline)."""
    from mcap.reader import make_reader

    truth: dict[tuple[str, int], int] = {}
    with open(path, "rb") as stream:
        for _s, _c, message in make_reader(stream).iter_messages(topics=[topics.SIM_CAPTURE]):
            payload = json.loads(message.data)
            truth[(payload["topic"], int(payload["device_time_ns"]))] = int(payload["true_time_ns"])
    return truth


def log_time_errors(path: Path, truth: dict[tuple[str, int], int]) -> dict[str, StreamError]:
    """Per device-stamped topic with truth: each message's log_time minus its true capture time."""
    from mcap.reader import make_reader

    errors: dict[str, list[float]] = {t: [] for t in topics.CAPTURE_TRUTH_TOPICS}
    unmatched = {t: 0 for t in topics.CAPTURE_TRUTH_TOPICS}
    with open(path, "rb") as stream:
        for _s, channel, message in make_reader(stream).iter_messages(topics=list(topics.CAPTURE_TRUTH_TOPICS)):
            true_ns = truth.get((channel.topic, message.publish_time))
            if true_ns is None:
                unmatched[channel.topic] += 1
            else:
                errors[channel.topic].append((message.log_time - true_ns) * 1e-9)
    return {t: StreamError(t, np.asarray(errors[t]), unmatched[t]) for t in errors}


def _clock_fits(path: Path) -> dict[str, dict[str, float | int]]:
    from rig.clock import resync
    from rig.record.recover import read_sync_records

    out: dict[str, dict[str, float | int]] = {}
    for device, record in sorted(read_sync_records(path).items()):
        sync = resync(record)
        segments = sync.segments
        out[device] = {"samples": len(record.samples), "segments": len(segments), "rejected": sync.rejected,
                       "drift_ppm": round(segments[-1].drift_ppm, 2) if segments else math.nan}
    return out


def run_end_to_end(duration_s: float, speed_m_s: float = 0.0, seed: int = 1, keep: Path | None = None,
                   profile: object = None) -> EndToEndResult:
    """Record ``duration_s`` on the simulated rig, resync it, and score both files against the truth channel."""
    from rig.record.free_running import FreeRunning, record_free_running
    from rig.record.resync import resync_file
    from rig.sim_device_set import SimulatedDeviceSet

    with tempfile.TemporaryDirectory(prefix="rig-sync-e2e-") as tmp:
        path = keep if keep is not None else Path(tmp) / "e2e.mcap"
        resynced = Path(tmp) / "e2e.resynced.mcap"
        summary, interrupted = record_free_running(
            SimulatedDeviceSet(profile), FreeRunning(output=path, duration_s=duration_s, speed_m_s=speed_m_s, seed=seed))
        if interrupted:
            raise RigError(f"end-to-end sync bench interrupted ({interrupted})")
        resync_file(path, resynced)
        # One truth table for both files: resync re-times only device-stamped topics and keeps every
        # publish_time, so /sim/capture and its keys are the same in the resynced file.
        truth = read_capture_truth(path)
        if not truth:
            raise RigError(f"{path}: no {topics.SIM_CAPTURE} truth in the recording")
        return EndToEndResult(
            seconds=summary.seconds, online=log_time_errors(path, truth),
            resynced=log_time_errors(resynced, truth), clocks=_clock_fits(path),
            recording={"messages": sum(summary.messages.values()), "dropped": sum(summary.dropped.values())},
        )


def bench_end_to_end(args: argparse.Namespace) -> int:
    """Table (or ``--json``); exit 1 when a stream's p99 misses the 1 ms goal, online or resynced."""
    if not (args.duration >= 5.0):
        raise RigError(f"--duration: the end-to-end run needs at least 5 s, got {args.duration!r}")
    result = run_end_to_end(args.duration, args.speed, args.seed, Path(args.keep) if args.keep else None)
    if args.json:
        from rig import strict_json

        strict_json.emit(result.to_json())
    else:
        _print_table(result)
    return 0 if result.worst_p99_ms() <= GOAL_P99_MS else 1


def _print_table(result: EndToEndResult) -> None:
    from rig import terminal
    from rich.table import Table

    def cell(value: float | int | None, goal: bool = False) -> str:
        if value is None:
            return "–"
        text = f"{value:.3f}"
        return f"[{'green' if value <= GOAL_P99_MS else 'red'}]{text}[/]" if goal else text

    table = Table(title=f"log_time − true capture time over {result.seconds:.1f} s of a simulated recording "
                        f"(|error|, ms; goal p99 ≤ {GOAL_P99_MS:g} ms)")
    for col in ("stream", "n", "online p50", "online p99", "online max", "online bias", "resync p50",
                "resync p99", "resync max", "resync bias", "no truth"):
        table.add_column(col, justify="left" if col == "stream" else "right")
    for topic, online in result.online.items():
        on, re = online.stats_ms(), result.resynced[topic].stats_ms()
        table.add_row(topic, str(on["n"]), cell(on["p50_ms"]), cell(on["p99_ms"], True), cell(on["max_ms"]),
                      cell(on["median_signed_ms"]), cell(re["p50_ms"]), cell(re["p99_ms"], True), cell(re["max_ms"]),
                      cell(re["median_signed_ms"]), str(on["unmatched"]))
    console = terminal.console()
    console.width = max(console.width, 140)
    console.print(table)
    for device, fit in result.clocks.items():
        console.print(f"{device}: {fit['samples']} clock samples, {fit['segments']} segment(s), "
                      f"{fit['rejected']} rejected, drift {fit['drift_ppm']:+.1f} ppm")


__all__ = ["run_end_to_end", "bench_end_to_end", "read_capture_truth", "log_time_errors", "EndToEndResult"]

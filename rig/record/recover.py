"""``rig recover`` (a killed writer's file → a valid MCAP) and ``rig inspect`` (what a recording holds).

``rig inspect`` also judges the recording's data quality (:mod:`rig.quality`): each stream's delivered
rate against its nominal one, its drops by cause (device, driver queue, recorder, from the final
``recorder`` metadata), its longest gap, the refitted clocks, and, when ``<trial>.score.json`` lies
beside it, the scored people's tracking; against the ``[quality]`` limits the file was recorded under
(its ``rig`` metadata) or ``--rig``'s.

A writer killed mid-trial leaves every chunk it flushed, but no summary
section, no data-end record and no closing magic. The records before the cut
are intact, so a streaming read (``mcap.stream_reader.StreamReader``, the
reader behind ``NonSeekingReader``) yields every complete chunk; recovery copies
them, byte for byte per message, into a fresh file whose summary makes it
seekable again. The cut-off record (a chunk half-written at the kill) is
dropped and reported.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from rig import strict_json
from rig.errors import RigError
from rig.format import META_CLOCK_CONFIG, PROFILE, topics
from rig.outputs import atomic_output
from rig.profile import QualityProfile
from rig.quality import (TrialQuality, catalog_json, clock_quality, judge, limits_from_metadata, nominal_from_metadata,
                         streams_from_counters, tracking_from_scores)
from rig.recording import READ_ERRORS as _FILE_ERRORS
from rig.recording import Damage, _open, read_summary


@dataclass
class TopicScan:
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    times: list[int] = field(default_factory=list)

    def add(self, log_time: int, keep_times: bool) -> None:
        self.count += 1
        self.first_ns = log_time if self.first_ns is None else min(self.first_ns, log_time)
        self.last_ns = log_time if self.last_ns is None else max(self.last_ns, log_time)
        if keep_times:
            self.times.append(log_time)


@dataclass
class ScanResult:
    """Everything complete in a file, read front to back."""

    path: Path
    complete: bool
    """True when the file ended with its footer (a properly closed writer)."""
    cut_reason: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    topics: dict[str, TopicScan] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    damaged: list[Damage] = field(default_factory=list)
    """Chunks whose CRC or compression failed: their messages are not in the result (nor in a recovered copy)."""

    @property
    def span_ns(self) -> tuple[int, int] | None:
        firsts = [t.first_ns for t in self.topics.values() if t.first_ns is not None]
        lasts = [t.last_ns for t in self.topics.values() if t.last_ns is not None]
        return (min(firsts), max(lasts)) if firsts else None


_READ_ERRORS = (*_FILE_ERRORS, RuntimeError, MemoryError)


def scan(path: str | Path, sink: Writer | None = None, keep_times: bool = False,
         channel_ids: dict[int, int] | None = None) -> ScanResult:
    """Read every complete record; with ``sink``, copy them into that writer as they come."""
    path = Path(path)
    result = ScanResult(path=path, complete=False)
    schema_ids: dict[int, int] = {}
    channel_ids = {} if channel_ids is None else channel_ids
    with _open(path) as stream:
        # Chunks come whole so each one's CRC is checked: a damaged chunk is left out and named, the rest kept.
        reader = StreamReader(stream, emit_chunks=True, record_size_limit=1 << 30)
        try:
            for record in reader.records:
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except (CRCValidationError, *_READ_ERRORS) as exc:
                        result.damaged.append(Damage(path, record.message_start_time, record.message_end_time, None,
                                                     f"{type(exc).__name__}: {exc}".strip().rstrip(":")))
                        continue
                    for item in inner:
                        _take(item, result, sink, schema_ids, channel_ids, keep_times)
                    continue
                _take(record, result, sink, schema_ids, channel_ids, keep_times)
                if isinstance(record, Footer):
                    result.complete = True
        except _READ_ERRORS as exc:
            result.cut_reason = f"{type(exc).__name__}: {exc}".strip().rstrip(":")
    return result


def _take(record: Any, result: ScanResult, sink: Writer | None, schema_ids: dict[int, int],
          channel_ids: dict[int, int], keep_times: bool) -> None:
    if isinstance(record, Schema):
        if record.id not in result.schemas:
            result.schemas[record.id] = record
            if sink is not None:
                schema_ids[record.id] = sink.register_schema(record.name, record.encoding, record.data)
    elif isinstance(record, Channel):
        if record.id not in result.channels:
            result.channels[record.id] = record
            result.topics.setdefault(record.topic, TopicScan())
            if sink is not None:
                channel_ids[record.id] = sink.register_channel(record.topic, record.message_encoding,
                                                               schema_ids.get(record.schema_id, 0), record.metadata)
    elif isinstance(record, Message):
        channel = result.channels.get(record.channel_id)
        if channel is None:
            raise McapError(f"message on unknown channel {record.channel_id}")
        result.topics[channel.topic].add(record.log_time, keep_times)
        if sink is not None:
            sink.add_message(channel_ids[record.channel_id], record.log_time, record.data, record.publish_time,
                             record.sequence)
    elif isinstance(record, Metadata):
        result.metadata.append(record)
        if sink is not None:
            sink.add_metadata(record.name, record.metadata)
    elif isinstance(record, Attachment):
        result.attachments.append(record)
        if sink is not None:
            sink.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)


def default_output(path: Path) -> Path:
    return path.with_name(path.stem + ".recovered.mcap")


def recover(path: str | Path, output: str | Path | None = None, force: bool = False) -> ScanResult:
    """Copy every complete record of ``path`` into a valid, indexed MCAP at ``output``.

    Written under a temporary name and renamed when complete; an existing output is kept unless ``force``.
    """
    path = Path(path)
    out = Path(output) if output is not None else default_output(path)
    if not path.is_file():
        raise RigError(f"{path}: no such recording")
    with atomic_output(out, [path], force) as partial, open(partial, "wb") as stream:
        writer = Writer(stream, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="lidar-rig recover")
        result = scan(path, sink=writer)
        writer.add_metadata("recovery", {"source": str(path), "source_complete": json.dumps(result.complete),
                                         "cut": result.cut_reason,
                                         "damaged": json.dumps([[d.start_ns, d.end_ns, d.reason] for d in result.damaged])})
        writer.finish()
    return result


def _fmt_span(span: tuple[int, int] | None) -> str:
    if span is None:
        return "no messages"
    return f"{(span[1] - span[0]) / 1e9:.3f} s ({_iso(span[0])} → {_iso(span[1])})"


def _iso(ns: int) -> str:
    import datetime

    return datetime.datetime.fromtimestamp(ns / 1e9, datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def cli_recover(args: Any) -> int:
    path = Path(args.file)
    out = Path(args.output) if args.output else default_output(path)
    result = recover(path, out, force=args.force)
    state = "was complete (closed properly)" if result.complete else f"was cut off ({result.cut_reason or 'no footer'})"
    if result.damaged:
        state += f", with {len(result.damaged)} damaged chunk(s) left out"
    print(f"{path}: {state}; wrote {out}")
    for damage in result.damaged:
        print(f"  {damage.line()}")
    print(f"kept {sum(t.count for t in result.topics.values())} messages over {_fmt_span(result.span_ns)}")
    for topic, t in sorted(result.topics.items()):
        print(f"  {topic:<28} {t.count:>8}")
    if args.json:
        strict_json.emit({"source": str(path), "output": str(out), "complete": result.complete,
                          "cut_reason": result.cut_reason or None, "damaged": [d.line() for d in result.damaged],
                          "messages": {topic: t.count for topic, t in sorted(result.topics.items())}})
    return 0


# -- inspect --------------------------------------------------------------------------------------
@dataclass
class TopicReport:
    topic: str
    schema: str
    encoding: str
    count: int
    rate_hz: float
    gaps: int
    """Intervals longer than 3× the median interval."""
    max_gap_s: float
    dropped: int
    """All causes together (see ``drops``)."""
    drops: dict[str, int] = field(default_factory=dict)
    """By cause, for the device streams: device, driver queue, recorder; else the recorder's only."""
    nominal_hz: float | None = None


def _topic_report(topic: str, channel: Channel, schema: Schema | None, scan_: TopicScan,
                  dropped: int) -> TopicReport:
    times = np.sort(np.asarray(scan_.times, dtype=np.int64))
    rate, gaps, max_gap = math.nan, 0, 0.0
    if len(times) >= 2:
        dt = np.diff(times) / 1e9
        span = (times[-1] - times[0]) / 1e9
        rate = (len(times) - 1) / span if span > 0 else math.nan
        median = float(np.median(dt))
        gaps = int(np.sum(dt > 3 * median)) if median > 0 else 0
        max_gap = float(dt.max())
    return TopicReport(topic, schema.name if schema else "", channel.message_encoding, scan_.count, rate, gaps,
                       max_gap, dropped)


def _final_counters(metadata: list[Metadata]) -> dict[str, Any]:
    for m in reversed(metadata):
        if m.name == "recorder":
            return {k: _loads(v) for k, v in m.metadata.items()}
    return {}


def _loads(value: str) -> Any:
    try:
        return json.loads(value)
    except (json.JSONDecodeError, TypeError):
        return value


def sync_quality(path: Path) -> dict[str, dict[str, Any]]:
    """Refit each device clock from its /clock/<device> samples (what ``resync`` would do), as the gates see it."""
    from rig.clock import resync

    return {device: clock_quality(device, resync(record)).to_json()
            for device, record in read_sync_records(path).items()}


def read_sync_records(path: str | Path) -> dict[str, Any]:
    """Each device's ``SyncRecord`` (config from the channel metadata, raw samples from the messages)."""
    from mcap.reader import make_reader

    from rig.clock import SyncRecord

    path = Path(path)
    configs: dict[str, Any] = {}
    samples: dict[str, list[Any]] = defaultdict(list)
    with _open(path) as stream:
        try:
            for _schema, channel, message in make_reader(stream).iter_messages(log_time_order=False):
                device = topics.clock_device(channel.topic)
                if device is None:
                    continue
                if device not in configs:
                    configs[device] = _loads(channel.metadata.get(META_CLOCK_CONFIG, "null"))
                samples[device].append(json.loads(message.data))
        except _FILE_ERRORS as exc:
            raise RigError(f"{path}: corrupt MCAP while reading clock samples ({exc}); try `rig recover`") from None
    return {d: SyncRecord.from_dict({"config": configs[d], "samples": samples[d]}, where=f"{path}:{topics.clock(d)}")
            for d in configs}


def _file_quality(path: Path, result: ScanResult, counters: dict[str, Any], metadata: dict[str, Any],
                  sync: dict[str, dict[str, Any]], limits: QualityProfile | None) -> dict[str, Any] | None:
    """The quality gates over the file: its messages and gaps as read, the final drop counters, the refitted clocks.

    None for a file the rig's recorder did not make (``rig simulate``, an import): it has no devices
    metadata, so no nominal rates or device counters to judge it by.
    """
    if not isinstance(metadata.get("devices"), dict):
        return None
    dropped = counters.get("dropped") if isinstance(counters.get("dropped"), dict) else {}
    devices = counters.get("devices") if isinstance(counters.get("devices"), dict) else {}
    spans, gaps = {}, {}
    for topic, t in result.topics.items():
        if t.count:
            times = np.sort(np.asarray(t.times, dtype=np.int64))
            spans[topic] = [int(times[0]), int(times[-1])]
            gaps[topic] = float(np.diff(times).max() / 1e9) if times.size >= 2 else 0.0
    measured = TrialQuality(
        streams_from_counters({k: v.count for k, v in result.topics.items()}, dropped, spans, gaps, devices,
                              nominal_from_metadata(metadata)),
        [TrialQuality.from_json({"clocks": [q]}).clocks[0] for q in sync.values()],
        tracking_from_scores(_score_beside(path)))
    limits = limits or limits_from_metadata(metadata)
    return catalog_json(measured, judge(measured, limits), limits)


def _score_beside(path: Path) -> dict[str, Any] | None:
    """``<trial>.score.json`` beside the recording (``rig score`` writes it), for the tracking numbers."""
    score = path.with_name(path.stem + ".score.json")
    try:
        data = json.loads(score.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def inspect(path: str | Path, limits: QualityProfile | None = None) -> dict[str, Any]:
    """A summary like ``mcap info`` plus rates, gaps, drops by cause, clock-sync quality, the data-quality
    verdict (against ``limits``, else the ones the file was recorded under) and the metadata."""
    path = Path(path)
    with _open(path) as stream:
        summary = read_summary(path, stream)
    result = scan(path, keep_times=True)
    counters = _final_counters(result.metadata)
    dropped = counters.get("dropped", {}) if isinstance(counters.get("dropped"), dict) else {}
    metadata = {m.name: {k: _loads(v) for k, v in m.metadata.items()} for m in result.metadata}
    sync = sync_quality(path)
    quality = _file_quality(path, result, counters, metadata, sync, limits)
    streams = {s["topic"]: s for s in quality["streams"]} if quality is not None else {}
    topics = []
    for ch in sorted(result.channels.values(), key=lambda c: c.topic):
        report = _topic_report(ch.topic, ch, result.schemas.get(ch.schema_id), result.topics[ch.topic],
                               int(dropped.get(ch.topic, 0)))
        stream = streams.get(ch.topic)
        report.drops = dict(stream["drops"]) if stream else ({"recorder": report.dropped} if report.dropped else {})
        report.dropped = sum(report.drops.values())
        report.nominal_hz = stream["nominal_hz"] if stream else None
        topics.append(report)
    return {
        "path": str(path), "bytes": path.stat().st_size, "span": result.span_ns,
        "messages": sum(t.count for t in topics), "topics": topics,
        "dropped": dropped, "late": counters.get("late", {}),
        "sync": sync,
        "quality": quality,
        "metadata": metadata,
        "attachments": [(a.name, a.media_type, len(a.data)) for a in result.attachments],
        "chunks": summary.statistics.chunk_count if summary.statistics else 0,
        "damaged": [{"start_ns": d.start_ns, "end_ns": d.end_ns, "reason": d.reason, "line": d.line()}
                    for d in result.damaged],
    }


def cli_inspect(args: Any) -> int:
    from rig import terminal
    from rich.markup import escape
    from rich.table import Table

    limits = None
    if getattr(args, "rig", None) is not None:
        from rig.profile import find_profile

        limits = find_profile(args.rig).quality
    report = inspect(args.file, limits)
    if getattr(args, "json", False):
        out = dict(report)
        out["topics"] = [vars(t) for t in report["topics"]]
        strict_json.emit(out, default=str)
        return 1 if report["damaged"] else 0
    console = terminal.console()
    console.print(f"[bold]{report['path']}[/bold]  {report['bytes'] / 1e6:.1f} MB, {report['chunks']} chunks, "
                  f"{report['messages']} messages, {_fmt_span(report['span'])}")
    table = Table("topic", "schema", "messages", "rate Hz", "nominal Hz", "gaps", "max gap s",
                  "dropped (device / driver queue / recorder)")
    quality = report["quality"]
    streams = {s["topic"]: s for s in quality["streams"]} if quality is not None else {}
    for t in report["topics"]:
        stream = streams.get(t.topic)
        rate = f"{t.rate_hz:.2f}" if math.isfinite(t.rate_hz) else "–"
        nominal = "–" if stream is None else f"{stream['nominal_hz']:.4g}"
        if stream is not None:
            share = stream["delivered_share"]
            rate = f"{stream['delivered_hz']:.2f}" + (f" ({share * 100:.0f} %)" if share is not None else "")
        causes = t.drops
        dropped = (f"{t.dropped} ({causes.get('device', 0)} / {causes.get('driver queue', 0)} / "
                   f"{causes.get('recorder', 0)})") if stream is not None else str(t.dropped)
        table.add_row(t.topic, t.schema or t.encoding, str(t.count), rate, nominal, str(t.gaps),
                      f"{t.max_gap_s:.3f}", dropped)
    console.print(table)
    if report["sync"]:
        sync = Table("clock", "samples", "segments", "rejected", "drift ppm", "fit scale ms")

        def num(value: float | None, spec: str) -> str:
            return "–" if value is None else format(value, spec)

        for device, q in report["sync"].items():
            sync.add_row(device, str(q["samples"]), str(q["segments"]), f"{q['rejected']} of {q['accepted'] + q['rejected']}",
                         num(q["drift_ppm"], "+.1f"), num(q["scale_ms"], ".3f"))
        console.print(sync)
    if quality is None:
        console.print("quality: not judged (not recorded by rig record or rig run: no devices metadata)",
                      highlight=False)
    elif quality["status"] == "degraded":
        console.print("[bold red]quality: degraded[/]", highlight=False)
        for reason in quality["reasons"]:
            console.print(f"  [red]degraded:[/] {escape(reason)}", highlight=False, soft_wrap=True)
    else:
        console.print("[bold green]quality: ok[/] " + escape("(within the [quality] limits)"), highlight=False)
    for name, values in report["metadata"].items():
        if name == "recorder":
            continue
        console.print(f"[bold]metadata {name}[/bold]: " + ", ".join(f"{k}={json.dumps(v, default=str)}"
                                                                     for k, v in values.items()), soft_wrap=True)
    for name, media_type, size in report["attachments"]:
        console.print(f"attachment {name} ({media_type}, {size} bytes)")
    for damage in report["damaged"]:
        console.print(f"[red]damaged:[/red] {damage['line']}", soft_wrap=True, highlight=False)
    return 1 if report["damaged"] else 0

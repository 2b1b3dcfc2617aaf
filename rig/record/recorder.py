"""The trial recorder: device readers → bounded queues → one writer thread → one MCAP.

Why this shape: a device reader that waits on the disk loses frames on the
device side (librealsense's pool, the ESP32's USB buffer, BLE notifications),
where nobody counts them. So readers never block: :meth:`Stream.put` drops the
message when its queue is full and counts the drop per topic. One writer thread
owns the :class:`~rig.recording.RecordingWriter`; it finishes a chunk and
flushes (and fsyncs) every ``flush_interval_s``, so a ``kill -9`` loses at most
that much, and writes ``/rig/stats`` once a second. A failing disk (ENOSPC,
EIO) stops the writer cleanly: the trial is told to stop and what was flushed
stays readable (``rig recover``).

Taps (:meth:`Recorder.add_tap`): every message the writer writes, with its channel's schema,
encoding and metadata as written, is offered to each tap on the writer thread. A tap must
return at once (the live view enqueues into a bounded queue and drops when full): the
recording never waits for a viewer.

Times (docs/recording-format.md): ``log_time`` is the capture time on the host
timeline (``time.monotonic_ns()`` plus a UNIX-epoch offset fixed at the start
of the trial), ``publish_time`` the device's own clock.
"""

from __future__ import annotations

import errno
import logging
import os
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

from rig.errors import RigError
from rig.format import FORMAT_VERSION, schemas, topics
from rig.format.messages import Log
from rig.recording import RecordingWriter
from rig.version import software_version

log = logging.getLogger(__name__)

WriteOp = Callable[[RecordingWriter], None]
"""One deferred write, run on the writer thread (it may write several topics)."""

LOG_LEVELS = {"debug": Log.DEBUG, "info": Log.INFO, "warning": Log.WARNING, "error": Log.ERROR, "fatal": Log.FATAL}


@dataclass(frozen=True)
class RecorderConfig:
    """How the recorder trades crash safety, memory and disk checks."""

    flush_interval_s: float = 0.25
    """Finish the open chunk this often: a killed writer loses at most this much (plus queue latency)."""
    fsync: bool = True
    """fsync after each flush, so a power cut loses no more than a kill does."""
    chunk_size: int = 32 << 20
    """Byte limit of a chunk; large, so that time (flush_interval_s), not size, closes chunks."""
    queue_size: int = 128
    """Messages buffered per device stream (≥ 4 s of depth at 30 Hz)."""
    stats_interval_s: float = 1.0
    late_after_s: float = 1.0
    """A message reaching the writer this long after its capture time is counted late."""
    expected_bytes_per_s: float = 5.0e6
    """Disk budget per second of trial (all streams, before compression: conservative)."""
    reserve_bytes: int = 64 << 20
    """Free space always left on the disk; below it the writer stops the trial cleanly."""
    space_check_interval_s: float = 5.0

    def __post_init__(self) -> None:
        if not 0.05 <= self.flush_interval_s <= 1.0:
            raise RigError(f"recorder config flush_interval_s={self.flush_interval_s}: must be in [0.05, 1] s")
        if self.queue_size < 1:
            raise RigError(f"recorder config queue_size={self.queue_size}: must be ≥ 1")


@dataclass
class TopicCounters:
    """Per topic of a queued op; messages written are counted by the writer itself (one op may write several)."""

    dropped: int = 0
    late: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    max_gap_ns: int = 0
    """Longest interval between two written messages' log_time (the quality gates' gap, measured once here)."""

    def written(self, log_time_ns: int) -> None:
        if self.last_ns is not None:
            self.max_gap_ns = max(self.max_gap_ns, log_time_ns - self.last_ns)
        self.first_ns = log_time_ns if self.first_ns is None else min(self.first_ns, log_time_ns)
        self.last_ns = log_time_ns if self.last_ns is None else max(self.last_ns, log_time_ns)


@dataclass
class RecordSummary:
    """What a finished (or failed) trial recorded."""

    path: Path
    seconds: float
    messages: dict[str, int]
    dropped: dict[str, int]
    late: dict[str, int]
    bytes_written: int
    error: str | None = None
    devices: dict[str, Any] = field(default_factory=dict)
    span_ns: dict[str, list[int]] = field(default_factory=dict)
    """First and last log_time written per queued topic."""
    max_gap_s: dict[str, float] = field(default_factory=dict)
    """Longest interval between two written messages per queued topic."""

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["path"] = str(self.path)
        return out


@dataclass(frozen=True)
class _Pending:
    topic: str
    log_time_ns: int
    write: WriteOp


@dataclass(frozen=True, eq=False)
class TapChannel:
    """One channel of the recording as registered: enough to re-publish its messages byte for byte."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    """``protobuf`` (data: a FileDescriptorSet), ``jsonschema``, or empty for a schemaless channel."""
    schema_data: bytes
    metadata: Mapping[str, str]


@dataclass(frozen=True)
class TapMessage:
    """One message exactly as written into the MCAP."""

    channel: TapChannel
    log_time_ns: int
    publish_time_ns: int
    data: bytes


class RecordTap(Protocol):
    """A subscriber to the recorder's written messages."""

    def offer(self, message: TapMessage) -> None:
        """Called on the writer thread: must return at once (enqueue or drop), never wait."""


class _TappedWriter:
    """Wraps the mcap Writer inside the RecordingWriter: every schema, channel and message is seen as written,
    whichever RecordingWriter method (or later addition) wrote it."""

    def __init__(self, inner: Any, deliver: Callable[[TapMessage], None]) -> None:
        self._inner = inner
        self._deliver = deliver
        self._schemas: dict[int, tuple[str, str, bytes]] = {}
        self._channels: dict[int, TapChannel] = {}

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = self._inner.register_schema(name=name, encoding=encoding, data=data)
        self._schemas[schema_id] = (name, encoding, bytes(data))
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel_id = self._inner.register_channel(topic=topic, message_encoding=message_encoding,
                                                  schema_id=schema_id, metadata=metadata or {})
        name, encoding, data = self._schemas.get(schema_id, ("", "", b""))
        self._channels[channel_id] = TapChannel(channel_id, topic, message_encoding, name, encoding, data,
                                                dict(metadata or {}))
        return channel_id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        self._inner.add_message(channel_id=channel_id, log_time=log_time, data=data, publish_time=publish_time,
                                sequence=sequence)
        self._deliver(TapMessage(self._channels[channel_id], int(log_time), int(publish_time), data))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class Stream:
    """One device's bounded queue into the writer. ``put`` never blocks."""

    def __init__(self, name: str, maxlen: int, recorder: "Recorder") -> None:
        self.name = name
        self.maxlen = maxlen
        self._items: deque[_Pending] = deque()
        self._lock = threading.Lock()
        self._recorder = recorder

    def put(self, topic: str, log_time_ns: int, write: WriteOp) -> bool:
        """Queue one write; False (and a counted drop) when the queue is full or the writer has stopped."""
        if not self._recorder.accepting:
            self._recorder._count_drop(topic)
            return False
        with self._lock:
            if len(self._items) >= self.maxlen:
                full = True
            else:
                full = False
                self._items.append(_Pending(topic, int(log_time_ns), write))
        if full:
            self._recorder._count_drop(topic)
            return False
        self._recorder._wake.set()
        return True

    def take(self, limit: int) -> list[_Pending]:
        with self._lock:
            n = min(limit, len(self._items))
            return [self._items.popleft() for _ in range(n)]

    def __len__(self) -> int:
        return len(self._items)


def check_destination(path: Path, expected_bytes: float, reserve_bytes: int) -> None:
    """Before the trial: the folder exists or can be made, is writable and has room (one-line errors)."""
    folder = path.parent
    if path.is_dir():
        raise RigError(f"{path}: is a folder; give the .mcap file to write")
    if path.exists():
        raise RigError(f"{path}: exists; a recording is never overwritten: give another -o")
    existing = next((p for p in [folder, *folder.parents] if p.exists()), None)
    if existing is not None and not existing.is_dir():
        raise RigError(f"{folder}: cannot create the recording folder: {existing} is a file")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RigError(f"{folder}: cannot create the recording folder: {exc.strerror or exc}") from None
    probe = folder / f".{path.name}.write-test-{os.getpid()}"
    try:
        probe.write_bytes(b"lidar-rig")
    except OSError as exc:
        raise RigError(f"{folder}: folder is not writable: {exc.strerror or exc}") from None
    finally:
        try:
            probe.unlink()
        except OSError:
            pass
    free = shutil.disk_usage(folder).free
    needed = expected_bytes + reserve_bytes
    if free < needed:
        raise RigError(f"{folder}: {free / 1e6:.0f} MB free, the trial needs ~{needed / 1e6:.0f} MB "
                       f"({expected_bytes / 1e6:.0f} MB of data + {reserve_bytes / 1e6:.0f} MB reserve)")


class LowSpace(OSError):
    """Free space fell to the reserve: the trial stops, but the reserve still lets the file be closed properly."""


class Recorder:
    """One trial, one MCAP: ``start()``, readers ``put`` into their :meth:`stream`, ``close()``.

    ``on_failure`` is called (from the writer thread) with a one-line reason when
    the disk fails, so the session can stop its devices.
    """

    def __init__(self, path: str | Path, config: RecorderConfig | None = None,
                 expected_duration_s: float | None = 600.0,
                 on_failure: Callable[[str], None] | None = None) -> None:
        self.path = Path(path)
        self.config = config or RecorderConfig()
        self.expected_duration_s = expected_duration_s
        self.on_failure = on_failure
        self.epoch_offset_ns = time.time_ns() - time.monotonic_ns()
        self.counters: dict[str, TopicCounters] = {}
        self.error: str | None = None
        self._can_finish = False
        self.accepting = False
        self._streams: dict[str, Stream] = {}
        self._stats_sources: dict[str, Callable[[], dict[str, Any]]] = {}
        self._counter_lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer: RecordingWriter | None = None
        self._stream_file: Any = None
        self._start_mono_ns = 0
        self._closed = False
        self._taps: tuple[RecordTap, ...] = ()
        self.tap_errors = 0
        self._control = self.stream("rig", 1024)

    # -- timeline ---------------------------------------------------------------------------
    def host_ns(self, monotonic_ns: int) -> int:
        """A ``time.monotonic_ns()`` reading on the recording's host timeline."""
        return int(monotonic_ns) + self.epoch_offset_ns

    def host_ns_from_s(self, monotonic_s: float) -> int:
        return int(round(monotonic_s * 1e9)) + self.epoch_offset_ns

    def now_ns(self) -> int:
        return self.host_ns(time.monotonic_ns())

    # -- set-up -----------------------------------------------------------------------------
    def stream(self, name: str, maxlen: int | None = None) -> Stream:
        """The bounded queue of one device reader (created once per name)."""
        if name not in self._streams:
            self._streams[name] = Stream(name, maxlen or self.config.queue_size, self)
        return self._streams[name]

    def add_stats_source(self, name: str, source: Callable[[], dict[str, Any]]) -> None:
        """Device counters (driver drops, simulator skips) included in every /rig/stats message."""
        self._stats_sources[name] = source

    def add_tap(self, tap: RecordTap) -> None:
        """Offer every message written from now on to ``tap`` (see :class:`RecordTap`)."""
        self._taps = (*self._taps, tap)

    def _offer(self, message: TapMessage) -> None:
        """On the writer thread: a failing tap is counted and logged, never allowed to stop the recording."""
        for tap in self._taps:
            try:
                tap.offer(message)
            except Exception:  # noqa: BLE001 - a viewer's bug must not cost the trial
                self.tap_errors += 1
                if self.tap_errors == 1:
                    log.exception("recorder tap %r failed (counted; further failures not logged)", tap)

    def start(self) -> "Recorder":
        """Check the destination, open the file and start the writer thread."""
        expected = self.config.expected_bytes_per_s * (self.expected_duration_s or 0.0)
        check_destination(self.path, expected, self.config.reserve_bytes)
        try:
            self._stream_file = open(self.path, "xb")  # exclusive: a recording is never written over
        except FileExistsError:
            raise RigError(f"{self.path}: exists; a recording is never overwritten: give another -o") from None
        except OSError as exc:
            raise RigError(f"{self.path}: cannot write recording: {exc.strerror or exc}") from None
        try:
            self._writer = RecordingWriter(self._stream_file, chunk_size=self.config.chunk_size,
                                           wrap=lambda inner: _TappedWriter(inner, self._offer))
            self._stream_file.flush()
        except OSError as exc:
            self._stream_file.close()
            raise RigError(f"{self.path}: cannot write recording: {exc.strerror or exc}") from None
        self._start_mono_ns = time.monotonic_ns()
        self.accepting = True
        self._thread = threading.Thread(target=self._run, name="rig-recorder-writer", daemon=True)
        self._thread.start()
        self.add_metadata("software", {"lidar_rig": software_version(), "format_version": FORMAT_VERSION,
                                       "recorder": "rig.record"})
        return self

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record, written (and flushed) now."""
        self._locked_write(lambda w: w.add_metadata(name, data), f"metadata {name!r}")

    def attach_file(self, path: str | Path, media_type: str | None = None) -> None:
        """Attach a file (calibration, protocol script) by its name; a missing file is a one-line error."""
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise RigError(f"{path}: cannot attach: {exc.strerror or exc}") from None
        kind = media_type or _media_type(path)
        self._locked_write(lambda w: w.add_attachment(path.name, kind, data), f"attachment {path.name!r}")

    def event(self, message: str, level: str = "info", name: str = "rig", stamp_ns: int | None = None) -> None:
        """A trial event (start, phase, operator mark, device loss) on /rig/events as foxglove.Log."""
        stamp = self.now_ns() if stamp_ns is None else stamp_ns
        msg = Log(level=LOG_LEVELS.get(level, Log.INFO), message=message, name=name)
        msg.timestamp.seconds, msg.timestamp.nanos = divmod(stamp, 1_000_000_000)
        self._control.put(topics.EVENTS, stamp, lambda w: w.write_proto(topics.EVENTS, msg, stamp))

    def _locked_write(self, op: WriteOp, what: str) -> None:
        if self._writer is None or self.error is not None:
            raise RigError(f"{self.path}: cannot write {what}: recorder is not running ({self.error or 'not started'})")
        with self._write_lock:
            try:
                op(self._writer)
            except OSError as exc:
                self._fail(exc)
                raise RigError(self.error or str(exc)) from None

    # -- counting ---------------------------------------------------------------------------
    def _counter(self, topic: str) -> TopicCounters:
        c = self.counters.get(topic)
        if c is None:
            with self._counter_lock:
                c = self.counters.setdefault(topic, TopicCounters())
        return c

    def _count_drop(self, topic: str) -> None:
        with self._counter_lock:
            self.counters.setdefault(topic, TopicCounters()).dropped += 1

    # -- the writer thread --------------------------------------------------------------------
    def _run(self) -> None:
        cfg = self.config
        next_flush = time.monotonic() + cfg.flush_interval_s
        next_stats = time.monotonic() + cfg.stats_interval_s
        next_space = time.monotonic() + cfg.space_check_interval_s
        try:
            while True:
                self._wake.clear()
                wrote = self._drain()
                now = time.monotonic()
                if now >= next_stats:
                    self._write_stats()
                    next_stats = now + cfg.stats_interval_s
                if now >= next_flush:
                    self._flush()
                    next_flush = now + cfg.flush_interval_s
                if now >= next_space:
                    self._check_space()
                    next_space = now + cfg.space_check_interval_s
                if self._stop.is_set() and not wrote and not any(len(s) for s in self._streams.values()):
                    return
                if not wrote:
                    self._wake.wait(max(min(next_flush, next_stats) - time.monotonic(), 0.0))
        except OSError as exc:
            self._fail(exc)
        except Exception as exc:  # a bug must not leave readers filling queues forever
            log.exception("recorder writer thread failed")
            self._fail(exc)

    def _drain(self) -> int:
        """Write up to a batch from every stream, round robin, so one busy device cannot starve another."""
        assert self._writer is not None
        written = 0
        late_ns = int(self.config.late_after_s * 1e9)
        for stream in list(self._streams.values()):
            for item in stream.take(64):
                with self._write_lock:
                    item.write(self._writer)
                counter = self._counter(item.topic)
                counter.written(item.log_time_ns)
                if self.now_ns() - item.log_time_ns > late_ns:
                    counter.late += 1
                written += 1
        return written

    def _flush(self) -> None:
        """Finish the open chunk and push it to the disk: the crash-safety point."""
        assert self._writer is not None
        with self._write_lock:
            self._writer.flush()
            if self.config.fsync:
                os.fsync(self._stream_file.fileno())

    def _check_space(self) -> None:
        free = shutil.disk_usage(self.path.parent).free
        if free < self.config.reserve_bytes:
            raise LowSpace(errno.ENOSPC, f"only {free / 1e6:.0f} MB left (reserve {self.config.reserve_bytes / 1e6:.0f} MB)")

    def stats(self) -> dict[str, Any]:
        """The counters as /rig/stats publishes them."""
        with self._counter_lock:
            items = sorted(self.counters.items())
        written = dict(self._writer.counts) if self._writer is not None else {}  # every topic an op wrote
        devices: dict[str, Any] = {}
        for name, source in self._stats_sources.items():
            try:
                devices[name] = source()
            except Exception as exc:  # noqa: BLE001 - stats must not kill the writer
                devices[name] = {"error": str(exc)}
        return {
            "elapsed_s": round((time.monotonic_ns() - self._start_mono_ns) / 1e9, 3) if self._start_mono_ns else 0.0,
            "messages": dict(sorted(written.items())),
            "dropped": {t: c.dropped for t, c in items},
            "late": {t: c.late for t, c in items},
            "span_ns": {t: [c.first_ns, c.last_ns] for t, c in items if c.first_ns is not None},
            "max_gap_s": {t: round(c.max_gap_ns / 1e9, 6) for t, c in items if c.first_ns is not None},
            "queue_depth": {name: len(s) for name, s in self._streams.items()},
            "bytes_written": self._bytes_written(),
            "devices": devices,
        }

    def _write_stats(self) -> None:
        assert self._writer is not None
        stamp = self.now_ns()
        payload = self.stats()
        with self._write_lock:
            self._writer.write_json(topics.STATS, payload, stamp, schema=schemas.RECORDER_STATS)

    def _bytes_written(self) -> int:
        try:
            return self._stream_file.tell() if self._stream_file is not None and not self._stream_file.closed else 0
        except (OSError, ValueError):
            return 0

    def _fail(self, exc: BaseException) -> None:
        """Stop accepting, keep what is on disk, tell the session (once)."""
        if self.error is not None:
            return
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        self.error = f"{self.path}: recording stopped: {reason}"
        self.accepting = False
        self._can_finish = isinstance(exc, LowSpace)  # the reserve is still there: the file can be closed properly
        log.info("%s", self.error)  # the session reports it (once), the CLI prints it
        if self.on_failure is not None:
            try:
                self.on_failure(self.error)
            except Exception:  # noqa: BLE001
                log.exception("recorder on_failure callback failed")

    # -- closing ------------------------------------------------------------------------------
    def close(self, final: dict[str, Any] | None = None) -> RecordSummary:
        """Drain the queues, write the final stats and metadata, write the summary; idempotent."""
        if self._closed:
            return self._summary()
        self._closed = True
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=30.0)
        self.accepting = False
        summary_before = self._summary()
        if self._writer is not None and (self.error is None or self._can_finish):
            try:
                with self._write_lock:
                    self._writer.add_metadata("recorder", {**summary_before.to_dict(), **(final or {})})
                    self._writer.close()
            except OSError as exc:
                self._fail(exc)
        if self._stream_file is not None:
            try:
                self._stream_file.close()
            except OSError as exc:
                self._fail(exc)
        return self._summary()

    def _summary(self) -> RecordSummary:
        stats = self.stats()
        return RecordSummary(path=self.path, seconds=stats["elapsed_s"], messages=stats["messages"],
                             dropped={t: n for t, n in stats["dropped"].items() if n},
                             late={t: n for t, n in stats["late"].items() if n},
                             bytes_written=self.path.stat().st_size if self.path.exists() else 0,
                             error=self.error, devices=stats["devices"], span_ns=stats["span_ns"],
                             max_gap_s=stats["max_gap_s"])

    def __enter__(self) -> "Recorder":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def _media_type(path: Path) -> str:
    return {".json": "application/json", ".yaml": "application/yaml", ".yml": "application/yaml",
            ".py": "text/x-python", ".txt": "text/plain", ".md": "text/markdown",
            ".csv": "text/csv"}.get(path.suffix.lower(), "application/octet-stream")

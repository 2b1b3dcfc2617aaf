"""``rig replay FILE [FILE…] [--rate R] [--loop]``: recordings served on the live view's WebSocket.

Like ``ros2 bag play``: every channel of every file is advertised at once, its schema copied as
the file holds it (so the layout of a live trial shows a replay the same way), and the messages
are sent in ``log_time`` order across the files at real time × R, each with its recorded
``log_time``. Several files play as one: ``rig replay trial.mcap trial.pipeline.mcap`` shows the
pipeline outputs of ``rig analyze --outputs`` (or of ``rig run``'s scoring) beside the raw
streams, on the same timeline. With ``--loop`` each pass is shifted in time by the recording's
span, so ``log_time`` keeps increasing and Foxglove's plots don't jump back.

The foxglove-sdk cannot read MCAP; the files are read with the ``mcap`` package. Ctrl-C ends the
replay (exit 130).
"""

from __future__ import annotations

import argparse
import heapq
import math
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from rig.errors import RigError
from rig.live.server import LiveAddress, channel_key, live_address, make_channel, start_foxglove_server
from rig.record.recorder import TapChannel
from rig.recording import READ_ERRORS, read_summary


@dataclass(frozen=True)
class ReplayFile:
    path: Path
    start_ns: int
    end_ns: int
    messages: int
    channels: dict[int, TapChannel]
    """The file's channels by their id in the file."""


def open_replay_file(path: Path) -> ReplayFile:
    """A recording's span and channels from its summary; a missing, foreign or summary-less file is one line."""
    if not path.exists():
        raise RigError(f"{path}: no such file")
    if path.is_dir():
        raise RigError(f"{path}: is a folder, not an MCAP recording")
    with open(path, "rb") as stream:
        if stream.read(8) != b"\x89MCAP0\r\n":
            raise RigError(f"{path}: not an MCAP file (bad magic at byte 0)")
        stream.seek(0)
        summary = read_summary(path, stream)
    stats = summary.statistics
    if stats is None or stats.message_count == 0:
        raise RigError(f"{path}: no messages to replay")
    channels: dict[int, TapChannel] = {}
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id) if channel.schema_id else None
        if schema is None and channel.message_encoding != "json":
            raise RigError(f"{path}: channel {channel.topic}: {channel.message_encoding} messages without a schema "
                           "cannot be served")
        channels[channel.id] = TapChannel(channel.id, channel.topic, channel.message_encoding,
                                          schema.name if schema else "", schema.encoding if schema else "",
                                          bytes(schema.data) if schema else b"", dict(channel.metadata))
    return ReplayFile(path, stats.message_start_time, stats.message_end_time, stats.message_count, channels)


class Replay:
    """Serve recordings at real time × ``rate``: ``serve()``, then ``play()`` (until the end, or ``stop``)."""

    def __init__(self, paths: Sequence[Path], rate: float = 1.0, loop: bool = False) -> None:
        if not (rate > 0 and math.isfinite(rate)):
            raise RigError(f"--rate {rate}: must be a finite number > 0 (× real time)")
        self.files = [open_replay_file(Path(p)) for p in paths]
        self.rate = rate
        self.loop = loop
        self.start_ns = min(f.start_ns for f in self.files)
        self.end_ns = max(f.end_ns for f in self.files)
        self.messages = sum(f.messages for f in self.files)
        self.sent = 0
        self.passes = 0
        self.port = 0
        self._context: Any = None
        self._server: Any = None
        self._channels: dict[tuple[int, int], Any] = {}
        """(file index, channel id in that file) → the SDK channel (one per distinct topic and schema)."""

    @property
    def span_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def serve(self, address: LiveAddress) -> str:
        """Advertise every channel and listen; returns the ws:// URL."""
        from foxglove import Context

        self._context = Context()
        shared: dict[tuple[Any, ...], Any] = {}
        for index, replay_file in enumerate(self.files):
            for channel_id, channel in replay_file.channels.items():
                key = channel_key(channel)
                if key not in shared:
                    shared[key] = make_channel(self._context, channel)
                self._channels[(index, channel_id)] = shared[key]
        self._server = start_foxglove_server("lidar-rig replay", address, self._context,
                                             "give another --port, or stop what holds it")
        self.port = self._server.port
        return f"ws://{address.host}:{self.port}"

    def _messages(self, stack: ExitStack) -> Iterator[tuple[int, int, int, bytes]]:
        """(log_time, file index, channel id, data) of every file, merged in log_time order."""

        def one(index: int, replay_file: ReplayFile) -> Iterator[tuple[int, int, int, bytes]]:
            stream = stack.enter_context(open(replay_file.path, "rb"))
            try:
                for _schema, channel, message in make_reader(stream).iter_messages(log_time_order=True):
                    yield message.log_time, index, channel.id, message.data
            except READ_ERRORS as exc:
                raise RigError(f"{replay_file.path}: corrupt MCAP while replaying ({type(exc).__name__}: {exc}); "
                               f"try `rig recover {replay_file.path}`") from None

        return heapq.merge(*(one(i, f) for i, f in enumerate(self.files)), key=lambda m: (m[0], m[1]))

    def _one_pass(self, offset_ns: int, stop: threading.Event) -> bool:
        """Send every message once, paced on the monotonic clock; False when ``stop`` was set."""
        wall0 = time.monotonic()
        with ExitStack() as stack:
            for log_time, index, channel_id, data in self._messages(stack):
                delay = wall0 + (log_time - self.start_ns) / 1e9 / self.rate - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    return False
                if stop.is_set():
                    return False
                self._channels[(index, channel_id)].log(data, log_time=log_time + offset_ns)
                self.sent += 1
        return True

    def play(self, stop: threading.Event | None = None) -> None:
        """Until the last message (every pass with ``loop``) or ``stop``; Ctrl-C raises KeyboardInterrupt."""
        stop = stop or threading.Event()
        gap_ns = max((self.end_ns - self.start_ns) // max(self.messages - 1, 1), 1_000_000)
        offset = 0
        while self._one_pass(offset, stop):
            self.passes += 1
            if not self.loop:
                return
            offset += self.end_ns - self.start_ns + gap_ns
            if stop.wait(gap_ns / 1e9 / self.rate):
                return

    def close(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None


def cli_replay(args: argparse.Namespace) -> int:
    """``rig replay``: exit 0 at the end of the recording(s), 130 on Ctrl-C."""
    from rig.profile import find_profile

    replay = Replay([Path(f) for f in args.files], rate=args.rate, loop=args.loop)
    address = live_address(find_profile(args.rig), args.port)
    url = replay.serve(address)
    try:
        names = ", ".join(str(f.path) for f in replay.files)
        print(f"replaying {names} ({replay.messages} messages, {replay.span_s:.1f} s) at ×{args.rate:g}"
              f"{' in a loop' if args.loop else ''} on {url} (Foxglove: Open connection → Foxglove WebSocket; "
              "layout docs/foxglove-layout.json); Ctrl-C stops", file=sys.stderr, flush=True)
        replay.play()
    finally:
        replay.close()
    print(f"replayed {replay.sent} messages ({replay.passes} pass{'es' if replay.passes != 1 else ''})",
          file=sys.stderr)
    if args.json:
        from rig import strict_json

        strict_json.emit({"url": url, "files": [str(f.path) for f in replay.files], "rate": args.rate,
                          "loop": args.loop, "messages": replay.messages, "sent": replay.sent,
                          "passes": replay.passes, "span_s": replay.span_s})
    return 0


__all__ = ["Replay", "ReplayFile", "open_replay_file", "cli_replay"]

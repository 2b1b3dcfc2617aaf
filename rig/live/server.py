"""The live view: every message the recorder writes, served on a Foxglove WebSocket while it is written.

Why from the recorder's tap (:class:`rig.record.recorder.RecordTap`) and not from the devices: what
the operator watches is then exactly what the file holds — the same topics, the same schemas
(copied byte for byte from the channel as registered), the same ``log_time`` — so one Foxglove
layout (``docs/foxglove-layout.json``) serves a live trial, ``rig replay`` and an opened file,
and whatever else the recorder writes (the live analysis' ``/live/...`` topics) is served too
without this module knowing of it.

The recorder never waits for a viewer: :meth:`LiveServer.offer` runs on the writer thread and
only appends to a bounded queue (a full queue drops the message and counts it per topic); one
publishing thread hands the queue to the official ``foxglove-sdk`` server, whose own per-client
backlog drops the oldest messages of a slow client. With no client subscribed to a channel the
message is not even queued. A client subscribing to a channel is sent its latest message at once
(like a latched ROS topic), so the calibration, the last event and the last stats show without
waiting for the next one — and the first message of a channel, written before anyone could
subscribe to it, is not lost.

One server spans a whole ``rig run`` session (each trial's recorder gets the tap), so Foxglove
stays connected from trial to trial. ``foxglove._foxglove_py.shutdown()`` is never called: it
ends the SDK's runtime for the rest of the process.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from rig.errors import RigError
from rig.profile import RigProfile
from rig.record.recorder import TapChannel, TapMessage

log = logging.getLogger(__name__)

ENV_PORT = "RIG_LIVE_PORT"
"""Overrides the profile's ``[live] port`` (0: any free port); the test suite sets it to 0."""
QUEUE_SIZE = 1024
"""Messages waiting for the publishing thread (~7 s of every stream of a trial) before drops."""


@dataclass(frozen=True)
class LiveAddress:
    host: str
    port: int
    """0: any free port (the server's ``port`` is then the one it got)."""


def live_address(profile: RigProfile, port: int | None = None) -> LiveAddress:
    """The profile's ``[live]`` host and port, the port overridden by ``port`` or ``$RIG_LIVE_PORT``."""
    if port is None and (env := os.environ.get(ENV_PORT)) is not None:
        try:
            port = int(env)
        except ValueError:
            port = -1
        if not 0 <= port <= 65535:
            raise RigError(f"${ENV_PORT}={env!r}: expected a TCP port 0–65535 (0: any free port)")
    if port is not None and not 0 <= port <= 65535:
        raise RigError(f"--port {port}: expected a TCP port 0–65535 (0: any free port)")
    return LiveAddress(profile.live.host, profile.live.port if port is None else port)


def channel_key(channel: TapChannel) -> tuple[Any, ...]:
    return (channel.topic, channel.message_encoding, channel.schema_name, channel.schema_encoding,
            channel.schema_data, tuple(sorted(channel.metadata.items())))


def make_channel(context: Any, channel: TapChannel) -> Any:
    """A generic SDK channel advertising ``channel``'s schema exactly as the recording holds it."""
    from foxglove import Channel, Schema

    schema = (Schema(name=channel.schema_name, encoding=channel.schema_encoding, data=channel.schema_data)
              if channel.schema_encoding else None)
    return Channel(channel.topic, message_encoding=channel.message_encoding, schema=schema,
                   metadata=dict(channel.metadata), context=context)


def start_foxglove_server(name: str, address: LiveAddress, context: Any, what: str, listener: Any = None) -> Any:
    """``foxglove.start_server`` with a bind failure as one line naming the address and the way out (``what``)."""
    import foxglove

    try:
        return foxglove.start_server(name=name, host=address.host, port=address.port, context=context,
                                     server_listener=listener)
    except RuntimeError as exc:
        reason = str(exc).removeprefix("FoxgloveError: ")
        if "in use" in reason.lower():
            reason = "the port is already in use (another rig record, rig run or rig replay, or a Foxglove bridge?)"
        raise RigError(f"live view: cannot listen on {address.host}:{address.port}: {reason}; {what}") from None


class LiveServer:
    """A Foxglove WebSocket fed by recorder taps: ``start()``, ``recorder.add_tap(server)``, ``stop()``."""

    def __init__(self, address: LiveAddress, queue_size: int = QUEUE_SIZE, name: str = "lidar-rig") -> None:
        if queue_size < 1:
            raise ValueError("queue_size must be ≥ 1")
        self.address = address
        self.queue_size = queue_size
        self.name = name
        self.port = address.port
        self.sent = 0
        """Messages handed to the SDK while a client was subscribed to their channel."""
        self.dropped: dict[str, int] = {}
        """Per topic: messages the full queue refused (the recorder wrote them all the same)."""
        self.errors = 0
        self._queue: deque[TapMessage] = deque()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = False
        self._context: Any = None
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._by_key: dict[tuple[Any, ...], Any] = {}
        self._by_topic: dict[str, tuple[tuple[Any, ...], Any]] = {}
        self._by_tap: dict[TapChannel, Any] = {}
        """The SDK channel of each recorder channel seen (identity-keyed), read by :meth:`offer` without a lock."""
        self._latest: dict[str, TapMessage] = {}
        """Per topic: the newest message offered (kept even when nobody watches), for new subscribers."""
        self._done: dict[str, tuple[TapMessage, int | None]] = {}
        """Per topic: the newest message no longer queued, and when it was published (None: it was not)."""
        self._subscribed: deque[tuple[int, str, int]] = deque()
        """(client id, topic, monotonic ns) of subscriptions not yet sent their topic's latest message."""

    @property
    def url(self) -> str:
        return f"ws://{self.address.host}:{self.port}"

    def start(self) -> "LiveServer":
        """Listen (a busy port is one RigError line naming it and ``--no-live``) and start publishing."""
        from foxglove import Context, ServerListener

        server = self

        class Listener(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:  # on the SDK's thread: hand over, return
                server._subscribed.append((client.id, channel.topic, time.monotonic_ns()))
                server._wake.set()

        self._context = Context()  # private: a test process may run several servers
        self._server = start_foxglove_server(self.name, self.address, self._context,
                                             "record without it with --no-live, or set [live] port in the rig profile",
                                             listener=Listener())
        self.port = self._server.port
        self._thread = threading.Thread(target=self._run, name="rig-live-view", daemon=True)
        self._thread.start()
        return self

    # -- the writer thread's side ----------------------------------------------------------------
    def offer(self, message: TapMessage) -> None:
        """Queue ``message`` for the viewers, or drop it (counted): never waits."""
        topic = message.channel.topic
        channel = self._by_tap.get(message.channel)
        if channel is not None and not channel.has_sinks():
            self._done[topic] = (message, None)  # nobody watches this channel: not even queued
            self._latest[topic] = message
            return
        with self._lock:
            if len(self._queue) >= self.queue_size:
                self.dropped[topic] = self.dropped.get(topic, 0) + 1
                self._done[topic] = (message, None)
                self._latest[topic] = message
                return
            self._queue.append(message)
            self._latest[topic] = message
        self._wake.set()

    def stats(self) -> dict[str, Any]:
        """What ``/rig/stats`` carries under ``devices.live_view``."""
        with self._lock:
            dropped = dict(sorted(self.dropped.items()))
            queued = len(self._queue)
        return {"url": self.url, "sent": self.sent, "dropped": sum(dropped.values()), "dropped_by_topic": dropped,
                "queued": queued, "errors": self.errors}

    # -- the publishing thread -------------------------------------------------------------------
    def _take(self, limit: int) -> list[TapMessage]:
        with self._lock:
            n = min(limit, len(self._queue))
            return [self._queue.popleft() for _ in range(n)]

    def _run(self) -> None:
        while not self._stopping:
            self._wake.wait()
            self._wake.clear()
            while not self._stopping and (batch := self._take(256)):
                for message in batch:
                    self._publish(message)
                self._send_latest()
            self._send_latest()

    def _send_latest(self) -> None:
        """Each new subscriber gets its topic's latest message, unless it got it or will (still queued)."""
        while self._subscribed:
            client_id, topic, subscribed_ns = self._subscribed.popleft()
            message = self._latest.get(topic)
            done = self._done.get(topic)
            if message is None or done is None or done[0] is not message:
                continue  # nothing yet, or the latest is still queued: published to this client too
            if done[1] is not None and done[1] >= subscribed_ns:
                continue  # published after it subscribed
            try:
                self._channel(message.channel).log(message.data, log_time=message.log_time_ns, sink_id=client_id)
            except Exception:  # noqa: BLE001
                self.errors += 1

    def _publish(self, message: TapMessage) -> None:
        try:
            channel = self._channel(message.channel)
            published = None
            if channel.has_sinks():
                published = time.monotonic_ns()  # before: a client subscribing meanwhile gets it again, never not
                channel.log(message.data, log_time=message.log_time_ns)
                self.sent += 1
            self._done[message.channel.topic] = (message, published)
        except Exception:  # noqa: BLE001 - a viewer problem must never reach the recording
            self.errors += 1
            if self.errors == 1:
                log.exception("live view: cannot publish %s (counted; further failures not logged)",
                              message.channel.topic)

    def _channel(self, tap: TapChannel) -> Any:
        """The SDK channel of a recorder channel: one per topic across trials, replaced if its schema changes."""
        channel = self._by_tap.get(tap)
        if channel is not None:
            return channel
        key = channel_key(tap)
        channel = self._by_key.get(key)
        if channel is None:
            previous = self._by_topic.get(tap.topic)
            if previous is not None:  # same topic, another schema or metadata: advertise the new one
                self._by_key.pop(previous[0], None)
                previous[1].close()
            channel = make_channel(self._context, tap)
            self._by_key[key] = channel
            self._by_topic[tap.topic] = (key, channel)
        self._by_tap[tap] = channel
        return channel

    # -- closing ---------------------------------------------------------------------------------
    def stop(self) -> None:
        """Stop publishing and listening (clients see the connection close); idempotent."""
        self._stopping = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> "LiveServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


@contextlib.contextmanager
def live_view(profile: RigProfile, enabled: bool,
              announce: Callable[[str], None] | None = None) -> Iterator[LiveServer | None]:
    """The live view of ``rig record`` / ``rig run`` while the block runs (None with ``--no-live``): it listens
    before any device starts, so a busy port fails before anything moves; ``announce`` gets :func:`url_line`."""
    if not enabled:
        yield None
        return
    server = LiveServer(live_address(profile)).start()
    try:
        if announce is not None:
            announce(url_line(server))
        yield server
    finally:
        server.stop()


def url_line(server: LiveServer) -> str:
    """What the operator is told: where to point Foxglove."""
    return f"live view: {server.url} (Foxglove: Open connection → Foxglove WebSocket; layout docs/foxglove-layout.json)"


__all__ = ["LiveServer", "LiveAddress", "live_address", "live_view", "url_line", "make_channel", "channel_key",
           "start_foxglove_server", "ENV_PORT"]

"""Where live results go: into the recording through its own bounded queue, beside the raw streams.

Why a separate stream: the recorder drops per queue, so a burst of live output can never take a slot of
a device's queue. Every channel is marked ``live=true`` and stamped on the recording's timeline.
"""

from __future__ import annotations

from typing import Any, Protocol

from rig.format import META_LIVE

LIVE_METADATA = {META_LIVE: "true"}
LIVE_QUEUE = 512
"""Live messages buffered (≈ 3 s of every live topic of two people)."""


class LiveSink(Protocol):
    """What the live analysers write to (a recorder in the rig, a list in tests)."""

    def json(self, topic: str, stamp_ns: int, payload: dict[str, Any], schema: dict[str, Any]) -> None: ...

    def proto(self, topic: str, stamp_ns: int, message: Any) -> None: ...

    def now_ns(self) -> int: ...


class RecorderSink:
    """Writes into a :class:`rig.record.recorder.Recorder` on the ``live`` stream; never blocks (drops count)."""

    def __init__(self, recorder: Any) -> None:
        self.recorder = recorder
        self.stream = recorder.stream("live", LIVE_QUEUE)

    def json(self, topic: str, stamp_ns: int, payload: dict[str, Any], schema: dict[str, Any]) -> None:
        self.stream.put(topic, stamp_ns, lambda w: w.write_json(topic, payload, stamp_ns, schema=schema,
                                                                 metadata=LIVE_METADATA))

    def proto(self, topic: str, stamp_ns: int, message: Any) -> None:
        self.stream.put(topic, stamp_ns, lambda w: w.write_proto(topic, message, stamp_ns, metadata=LIVE_METADATA))

    def now_ns(self) -> int:
        return self.recorder.now_ns()

"""A one-slot "newest frame" mailbox: the producer never waits, the consumer gets the latest.

Why: the recorder's readers must never block on the live analysis. A queue would either block the
reader or hand the analyser a backlog of stale frames; a single slot that the producer overwrites
keeps the analyser on the newest frame and counts what it skipped.
"""

from __future__ import annotations

import threading
from typing import Generic, TypeVar

T = TypeVar("T")


class Mailbox(Generic[T]):
    """``offer`` replaces the waiting item (counted as skipped); ``take`` waits for one."""

    def __init__(self) -> None:
        self._item: T | None = None
        self._ready = threading.Condition(threading.Lock())
        self._closed = False
        self.offered = 0
        self.taken = 0
        self.skipped = 0
        """Items replaced before the consumer took them."""

    def offer(self, item: T) -> None:
        """Put ``item`` in the slot; whatever was waiting there is dropped. Never blocks beyond the swap."""
        with self._ready:
            if self._item is not None:
                self.skipped += 1
            self._item = item
            self.offered += 1
            self._ready.notify()

    def take(self, timeout_s: float | None = None) -> T | None:
        """The newest item, waiting up to ``timeout_s``; None on timeout or once closed and empty."""
        with self._ready:
            if self._item is None and not self._closed:
                self._ready.wait(timeout_s)
            item, self._item = self._item, None
            if item is not None:
                self.taken += 1
            return item

    def close(self) -> None:
        """Wake a waiting consumer; later ``take`` calls return at once."""
        with self._ready:
            self._closed = True
            self._ready.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

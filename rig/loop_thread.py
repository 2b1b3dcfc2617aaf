"""An asyncio event loop on its own thread, for async drivers inside a threaded session.

The robot-base driver (bleak) is async; the recorder and the operator's flow are
threads. The session runs one loop on a daemon thread and hands coroutines to it
with a bound on how long it waits, so a wedged BLE call becomes a one-line error
instead of a hang.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Coroutine
from typing import Any, TypeVar

from rig.errors import RigError

T = TypeVar("T")


class LoopThread:
    def __init__(self, name: str) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name=name, daemon=True)

    def start(self) -> "LoopThread":
        self._thread.start()
        return self

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def run(self, coroutine: Coroutine[Any, Any, T], timeout_s: float, what: str) -> T:
        """Run ``coroutine`` on the loop from another thread; RigError if it takes longer than ``timeout_s``."""
        future = asyncio.run_coroutine_threadsafe(coroutine, self.loop)
        try:
            return future.result(timeout=timeout_s)
        except TimeoutError:
            future.cancel()
            raise RigError(f"{what} did not finish within {timeout_s:g} s") from None

    def stop(self, timeout_s: float = 2.0) -> None:
        if not self._thread.is_alive():
            return
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=timeout_s)
        if not self._thread.is_alive():
            self.loop.close()


__all__ = ["LoopThread"]

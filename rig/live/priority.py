"""Lower a live thread's CPU priority, so the recorder and the devices' readers always run first.

On Linux a thread is a task with its own niceness, and threads it starts later (onnxruntime's pool)
inherit it. Elsewhere, or where it is not permitted, nothing happens: the mailbox still keeps the
recorder from ever waiting on the live analysis.
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)


def lower_this_thread(nice: int) -> None:
    """Raise the calling thread's niceness by ``nice`` (no-op for ``nice`` ≤ 0)."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except OSError as exc:
        log.debug("live analysis: cannot renice its thread: %s", exc)

"""Ctrl-C and SIGTERM for the commands that drive devices: one handler, and a shutdown that cannot be cut short.

While a trial records, SIGTERM raises :class:`OperatorAbort` (a KeyboardInterrupt), so
``kill`` ends a trial exactly as Ctrl-C does. While the devices are shut down (base
first, then the file), both signals are only remembered (:func:`deferred_interrupts`),
as pymeasure's procedures always run their shutdown.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any


class OperatorAbort(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C."""


@contextlib.contextmanager
def sigterm_as_abort() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def abort(_signum: int, _frame: Any) -> None:
        raise OperatorAbort("SIGTERM")

    previous = signal.signal(signal.SIGTERM, abort)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def deferred_interrupts(on_signal: Callable[[str], None] | None = None) -> Iterator[list[str]]:
    """Shutdown must run to the end: Ctrl-C/SIGTERM meanwhile are remembered (and ``on_signal`` told,
    so the operator knows why nothing happens at once), not raised."""
    pending: list[str] = []
    if threading.current_thread() is not threading.main_thread():
        yield pending
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def remember(signum: int, _frame: Any) -> None:
        name = signal.Signals(signum).name
        if not pending and on_signal is not None:
            on_signal(name)
        pending.append(name)

    for sig in previous:
        signal.signal(sig, remember)
    try:
        yield pending
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def reason_of(error: BaseException | None) -> str | None:
    """One line for the catalog and the file: why a trial ended early (None: it did not)."""
    if error is None:
        return None
    if isinstance(error, OperatorAbort):
        return str(error) or "SIGTERM"
    if isinstance(error, KeyboardInterrupt):
        return "Ctrl-C"
    return str(error).splitlines()[0] if str(error) else type(error).__name__


__all__ = ["OperatorAbort", "sigterm_as_abort", "deferred_interrupts", "reason_of"]

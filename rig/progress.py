"""Progress bars for anything that takes more than a second (rich, to stderr)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from typing import Any
from contextlib import contextmanager

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

_console = Console(stderr=True)


@contextmanager
def progress_bar(description: str, total: int, enabled: bool = True) -> Iterator[Callable[[int], None]]:
    """Yields ``advance(n=1)``; silent when disabled or when stderr is not a terminal."""
    if not enabled or not sys.stderr.isatty():
        yield lambda n=1: None
        return
    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        console=_console, transient=True,
    ) as progress:
        task = progress.add_task(description, total=total)
        yield lambda n=1: progress.advance(task, n)


class CountsBar:
    """A bar with done / failed / remaining counts and a note (the Dask dashboard's address); lines printed
    through :meth:`line` appear above it. Plain lines on stderr when it is not a terminal or disabled."""

    def __init__(self, progress: Progress | None, task: Any, total: int) -> None:
        self.progress, self.task, self.total = progress, task, total

    def set_total(self, total: int) -> None:
        self.total = total
        if self.progress is not None:
            self.progress.update(self.task, total=total, remaining=total)

    def update(self, done: int, failed: int) -> None:
        if self.progress is not None:
            self.progress.update(self.task, completed=done + failed, done=done, failed=failed,
                                 remaining=self.total - done - failed)

    def line(self, text: str) -> None:
        if self.progress is not None:
            self.progress.console.print(text, highlight=False, markup=False, soft_wrap=True)
        else:
            print(text, file=sys.stderr, flush=True)


@contextmanager
def counts_bar(description: str, total: int, enabled: bool = True) -> Iterator[CountsBar]:
    """:class:`CountsBar` over ``total`` items (silent bar, plain lines, when stderr is not a terminal)."""
    if not enabled or not sys.stderr.isatty():
        yield CountsBar(None, None, total)
        return
    with Progress(
        TextColumn("{task.description}"), BarColumn(),
        TextColumn("{task.fields[done]} done · {task.fields[failed]} failed · {task.fields[remaining]} remaining"),
        TimeRemainingColumn(), console=_console, transient=True,
    ) as progress:
        task = progress.add_task(description, total=total, done=0, failed=0, remaining=total)
        yield CountsBar(progress, task, total)

"""Strict JSON for every ``--json``: non-finite numbers become ``null``, never the invalid ``NaN``.

With ``--json`` a command's standard output is exactly one JSON document: :func:`json_output`
(entered by the CLI) sends everything else the command prints to standard error, and the command
writes its result with :func:`emit`.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
from collections.abc import Iterator
from typing import Any, TextIO


def clean(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (containers walked, dataclass-free)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    return value


def dumps(value: Any, **kwargs: Any) -> str:
    """One strict JSON document (``allow_nan=False`` after :func:`clean`); ``default`` as json.dumps."""
    return json.dumps(clean(value), allow_nan=False, **kwargs)


class JsonOutput:
    """Where :func:`emit` writes while a ``--json`` command runs, and whether it has."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.emitted = False


_active: JsonOutput | None = None


def emit(value: Any, **kwargs: Any) -> None:
    """Print ``value`` as the command's one JSON document (to the real standard output)."""
    stream = _active.stream if _active is not None else sys.stdout
    stream.write(dumps(value, **kwargs) + "\n")
    stream.flush()
    if _active is not None:
        _active.emitted = True


@contextlib.contextmanager
def json_output() -> Iterator[JsonOutput]:
    """Run a ``--json`` command: its ordinary prints (tables, progress, prompts) go to standard error."""
    global _active
    previous, _active = _active, JsonOutput(sys.stdout)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield _active
    finally:
        _active = previous


__all__ = ["clean", "dumps", "emit", "json_output", "JsonOutput"]

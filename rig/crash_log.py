"""Unexpected errors: one line for the operator, the traceback in a log file.

Expected faults (bad input, a missing device, a full disk) are :class:`~rig.errors.RigError`
lines raised where they happen. Anything else is a bug: the CLI's one guard writes the
traceback to ``$RIG_LOG_DIR`` (else ``$XDG_STATE_HOME/lidar-rig/logs``, else
``~/.local/state/lidar-rig/logs``, else the temporary folder) and prints one line naming it.
"""

from __future__ import annotations

import os
import tempfile
import time
import traceback
from pathlib import Path


def log_dir() -> Path:
    if os.environ.get("RIG_LOG_DIR"):
        return Path(os.environ["RIG_LOG_DIR"])
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "lidar-rig" / "logs"


def write_crash_log(exc: BaseException, argv: list[str]) -> Path | None:
    """The traceback of ``exc`` and the command line in a new file; None if no folder is writable."""
    text = (f"rig {' '.join(argv)}\n{time.strftime('%Y-%m-%dT%H:%M:%S%z')} pid {os.getpid()}\n\n"
            + "".join(traceback.format_exception(exc)))
    name = f"rig-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    for folder in (log_dir(), Path(tempfile.gettempdir()) / "lidar-rig-logs"):
        try:
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / name
            path.write_text(text, encoding="utf-8")
            return path
        except OSError:
            continue
    return None


def one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


__all__ = ["write_crash_log", "log_dir", "one_line"]

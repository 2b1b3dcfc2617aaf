"""The rich console that tables and reports print on.

On a terminal it takes the terminal's width; piped into a file or another program (CI logs, ``| less``,
a test capturing output) rich would assume 80 columns and fold every header of a wide table, so it gets
160 instead.
"""

from __future__ import annotations

from typing import Any

PIPED_WIDTH = 160


def console(**kwargs: Any) -> Any:
    """A ``rich.console.Console`` (keyword arguments as rich's) that is wide enough when piped."""
    from rich.console import Console

    found = Console(**kwargs)
    if not found.is_terminal and "width" not in kwargs:
        found.width = PIPED_WIDTH
    return found


__all__ = ["console", "PIPED_WIDTH"]

"""The software version recorded into every file, and the pipeline version stored with every re-analysis."""

from __future__ import annotations

import functools
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path


def software_version() -> str:
    try:
        return version("lidar-rig")
    except PackageNotFoundError:
        return "0+unknown"


@functools.lru_cache(maxsize=1)
def pipeline_version() -> str:
    """:func:`software_version`, and where the code runs from a git checkout its ``git describe``
    (``0.1.0 (git 9f3ec29a1b2c-dirty)``): the package version alone does not change between commits,
    and a re-analysis result should say which code made it."""
    base = software_version()
    source = Path(__file__).resolve().parents[1]
    if not (source / ".git").exists():
        return base
    try:
        described = subprocess.run(["git", "-C", str(source), "describe", "--always", "--dirty", "--abbrev=12"],
                                   capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return base
    text = described.stdout.strip()
    return f"{base} (git {text})" if described.returncode == 0 and text else base

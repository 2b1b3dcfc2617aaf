"""The report folder: which files in it are the report's own, and writing them without half-files.

A report regenerates its own files in its folder (as it always has: ``rig run`` and ``rig demo``
rebuild a session's report after every change), each written under a temporary name and renamed
(:func:`rig.outputs.atomic_output`), the page last. Its own files are those the previous report's
``report.json`` lists, and for folders from before that manifest the names earlier reports used.
Any other file that a report would overwrite is refused unless ``--force``; files a new report
no longer writes are removed only if they are its own; nothing else in the folder is touched.
"""

from __future__ import annotations

import json
from fnmatch import fnmatch
from pathlib import Path

from rig.errors import RigError
from rig.outputs import atomic_output

MANIFEST = "report.json"
GENERATOR = "lidar-rig report"
LEGACY_PATTERNS = ("index.html", "waveform_*.png", "translations_*.png", "fig10_*.png", "fig11_*.png",
                   "bland_altman.png", "table1_*.png")
"""What reports wrote before they kept a manifest."""


def own_files(folder: Path) -> set[str]:
    """Names in ``folder`` that an earlier report wrote (its manifest, else the legacy names)."""
    names: set[str] = set()
    manifest = folder / MANIFEST
    if manifest.is_file():
        try:
            data = json.loads(manifest.read_text(encoding="utf-8"))
            if isinstance(data, dict) and data.get("generator") == GENERATOR:
                names |= {n for n in data.get("files", []) if isinstance(n, str) and "/" not in n}
                names.add(MANIFEST)
        except (OSError, ValueError):
            pass
    if folder.is_dir():
        names |= {p.name for p in folder.iterdir() if any(fnmatch(p.name, pattern) for pattern in LEGACY_PATTERNS)}
    return names


def prepare(folder: Path, names: list[str], force: bool) -> set[str]:
    """Check that every file to write is new or the report's own (else RigError naming it); returns the own set."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RigError(f"{folder}: cannot create the report folder ({exc.strerror or exc}); give -o another folder") from None
    own = own_files(folder)
    foreign = [n for n in names if (folder / n).exists() and n not in own]
    if foreign and not force:
        raise RigError(f"{folder / foreign[0]}: exists and is not from an earlier report; give -o another folder, "
                       "or --force to replace it")
    return own


def write_all(folder: Path, files: dict[str, bytes], own: set[str], last: str) -> None:
    """Write every file atomically (``last`` after the rest), then remove the earlier report's leftovers."""
    for name in sorted(files, key=lambda n: n == last):
        with atomic_output(folder / name, force=True) as partial:
            partial.write_bytes(files[name])
    for name in sorted(own - set(files)):
        (folder / name).unlink(missing_ok=True)

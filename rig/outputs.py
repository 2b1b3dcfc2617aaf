"""Derived outputs are never half-written and never replace anything unless asked.

Every command that writes a file or folder from other files (imports, resync, recover,
export, reports, simulations) goes through :func:`atomic_output`: the output is refused when
it is one of the inputs or already exists (unless ``force``), is written under a temporary
name in the same folder, and is renamed into place only once complete, so a killed or failed
command leaves no partial file behind. Recordings themselves are created exclusively by the
recorder (``open(…, "xb")``): two recorders can never share a file.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path

from rig.errors import RigError


def _same(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_output(path: str | Path, inputs: Sequence[str | Path] = (), force: bool = False) -> Path:
    """``path`` is safe to write: not an input, not existing (unless ``force``), its folder writable."""
    path = Path(path)
    for source in inputs:
        source = Path(source)
        if _same(path, source) or path.resolve() == source.resolve():
            raise RigError(f"{path}: the output must differ from the input; give another output path")
    if path.exists() and not force:
        raise RigError(f"{path}: exists; give another output path, or --force to replace it")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise RigError(f"{path}: folder {folder} does not exist")
    probe = folder / f".{path.name}.write-test-{os.getpid()}"
    try:  # a real write, not os.access: root passes access checks on folders no one can write (/proc)
        probe.open("xb").close()
        probe.unlink()
    except OSError as exc:
        raise RigError(f"{path}: folder {folder} is not writable ({exc.strerror or exc})") from None
    return path


@contextlib.contextmanager
def atomic_output(path: str | Path, inputs: Sequence[str | Path] = (), force: bool = False,
                  directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it to ``path``, on failure remove it.

    ``directory``: the output is a folder (created empty). With ``force`` an existing output is
    replaced only after the new one is complete.
    """
    path = check_output(path, inputs, force)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    if directory:
        tmp.mkdir()
    try:
        yield tmp
        if directory and path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except OSError as exc:
        _remove(tmp)
        if exc.filename is not None and Path(exc.filename).name.startswith(f".{path.name}."):
            raise RigError(f"{path}: cannot write: {exc.strerror or exc}") from None
        raise
    except BaseException:
        _remove(tmp)
        raise


def _remove(tmp: Path) -> None:
    if tmp.is_dir():
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        tmp.unlink(missing_ok=True)


__all__ = ["check_output", "atomic_output"]

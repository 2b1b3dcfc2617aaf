"""Command tables whose modules load only when their command runs (``rig bench …``, ``rig check …``).

Each row names a module and two of its functions: one that adds the command's options to
its parser, one that runs it. Importing those modules is slow (drivers, numba, onnxruntime),
so ``rig --help`` and every other command never import them.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable

Row = tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]


def _lazy(module: str, attr: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(module), attr)(args)

    return run


def _arguments(module: str, attr: str) -> Callable[[argparse.ArgumentParser], None]:
    def add(parser: argparse.ArgumentParser) -> None:
        getattr(importlib.import_module(module), attr)(parser)

    return add


def lazy_table(table: dict[str, tuple[str, str, str, str]]) -> dict[str, tuple[str, str, Callable, Callable]]:
    """``{name: (help, module, add-arguments function, runner)}`` with the two functions imported on first use."""
    return {name: (help_text, module, _arguments(module, add), _lazy(module, runner))
            for name, (help_text, module, add, runner) in table.items()}


__all__ = ["lazy_table"]

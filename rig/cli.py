"""The ``rig`` console script: one entry point, one subcommand per task.

Each subcommand's parser is declared here and its work is imported lazily from
the module that owns it, so ``rig --help`` stays fast and a reader finds the
implementation by the import in the handler.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

from rig.errors import RigError

Handler = Callable[[argparse.Namespace], int | None]


def _add_models(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("models", help="build, locate or verify the person-segmentation model")
    msub = p.add_subparsers(dest="models_cmd", required=True)
    b = msub.add_parser("build", help="download MediaPipe selfie segmentation and convert it to ONNX (cached)")
    b.add_argument("--force", action="store_true", help="rebuild even if a verified cached model exists")
    msub.add_parser("path", help="print the cached ONNX model's path")
    msub.add_parser("check", help="verify the cached model's sha256 and run it once")

    def run(args: argparse.Namespace) -> int:
        from pipeline.models import registry

        return registry.cli(args)

    p.set_defaults(func=run)


COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_models,
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rig",
        description="lidar-rig: contactless respiration sensing with a moving LiDAR (ICP/MICP).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except RigError as exc:
        print(f"rig: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rig: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

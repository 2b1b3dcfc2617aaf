"""The ``rig`` console script: one entry point, one subcommand per task.

Each subcommand's parser is declared here and its work is imported lazily from
the module that owns it, so ``rig --help`` stays fast and a reader finds the
implementation by the import in the handler.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from collections.abc import Callable

from rig.errors import RigError

Handler = Callable[[argparse.Namespace], int | None]


SHARED_HELP = {
    "--root": "archive root, a folder (default: $RIG_RECORDINGS, else the rig profile's [archive] root, else ./recordings)",
    "--rig": "rig profile, a TOML file (default: $RIG_PROFILE, ./rig.toml, ~/.config/lidar-rig/rig.toml; "
             "builtin:sim is the simulated rig's)",
    "--json": "print one strict JSON object to stdout (everything else goes to stderr)",
}


def _shared(defaults: bool) -> argparse.ArgumentParser:
    """``--root``, ``--rig`` and ``--json``: accepted by every command, before or after its name.

    The top-level parser holds the defaults; each sub-command's copy leaves them alone unless given
    (``SUPPRESS``), so ``rig --root R sessions list`` and ``rig sessions list --root R`` are one command.
    """
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--root", default=None if defaults else argparse.SUPPRESS, metavar="DIR", help=SHARED_HELP["--root"])
    p.add_argument("--rig", default=None if defaults else argparse.SUPPRESS, metavar="FILE", help=SHARED_HELP["--rig"])
    p.add_argument("--json", action="store_true", default=False if defaults else argparse.SUPPRESS,
                   help=SHARED_HELP["--json"])
    return p


SHARED = _shared(defaults=False)


def command(sub: argparse._SubParsersAction, name: str, **kwargs) -> argparse.ArgumentParser:
    """A sub-command parser carrying the shared options."""
    return sub.add_parser(name, parents=[SHARED], **kwargs)


def _add_models(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "models", help="build, locate or verify the person-segmentation model")
    msub = p.add_subparsers(dest="models_cmd", required=True)
    b = command(msub, "build", help="download MediaPipe selfie segmentation and convert it to ONNX (cached)")
    b.add_argument("--force", action="store_true", help="rebuild even if a verified cached model exists")
    command(msub, "path", help="print the cached ONNX model's path")
    command(msub, "check", help="verify the cached model's sha256 and run it once")

    def run(args: argparse.Namespace) -> int:
        from pipeline.models import registry

        return registry.cli(args)

    p.set_defaults(func=run)


def _add_import(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "import", help="convert a recording from another tool into the rig's MCAP format")
    # One sub-subparser per source format: add a parser to `isub` with its own lazy handler.
    isub = p.add_subparsers(dest="import_kind", required=True)
    r = command(isub, "realsense", help="a RealSense .bag (realsense-viewer recording) -> MCAP")
    r.add_argument("file", help="the .bag file")
    r.add_argument("-o", "--output", help="the .mcap to write (default: FILE with .mcap suffix)")
    r.add_argument("--force", action="store_true", help="replace an existing output file")

    def run(args: argparse.Namespace) -> int:
        from drivers.l515.bag import cli_import_realsense

        return cli_import_realsense(args)

    r.set_defaults(func=run)

    s = command(isub, "strayscanner", help="a Stray Scanner (iPhone LiDAR) capture folder -> MCAP")
    s.add_argument("folder", help="the capture folder (depth/, confidence/, camera_matrix.csv, odometry.csv)")
    s.add_argument("-o", "--output", help="the .mcap to write (default: FOLDER.mcap beside the folder)")
    s.add_argument("--min-confidence", type=int, default=1, choices=(0, 1, 2),
                   help="zero depth pixels whose ARKit confidence is below this (default 1; 0 keeps all)")
    s.add_argument("--participant", help="participant pseudonym recorded in the trial metadata (e.g. P07; never a name)")
    s.add_argument("--force", action="store_true", help="replace an existing output file")

    def run_strayscanner(args: argparse.Namespace) -> int:
        from rig.importers.strayscanner import cli_import_strayscanner

        return cli_import_strayscanner(args)

    s.set_defaults(func=run_strayscanner)

def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "simulate", help="record a simulated trial (scene → depth frames + truth) to MCAP")
    p.add_argument("--speed", type=float, default=0.2, help="base speed, m/s (back and forth along the optical axis)")
    p.add_argument("--distance", type=float, default=2.0, help="device-to-person distance at the nominal position, m")
    p.add_argument("--duration", type=float, default=60.0, help="trial length, s (default 60)")
    p.add_argument("--rate", type=float, default=15.0, help="frame rate recorded, Hz (default 15; the L515 runs at 30)")
    p.add_argument("--people", type=int, default=1, help="people seated side by side (default 1)")
    p.add_argument("--sensor", default="l515", help="l515 or iphone13promax")
    p.add_argument("--seed", type=int, default=1, help="scene seed (default 1)")
    p.add_argument("--span", type=float, default=0.5, help="travel of the back-and-forth motion, m")
    p.add_argument("--breathing-rate", type=float, default=None, help="bpm (default: drawn from the seed)")
    p.add_argument("-o", "--output", required=True, help="the .mcap to write")
    p.add_argument("--force", action="store_true", help="replace an existing output file")

    def run(args: argparse.Namespace) -> int:
        from pathlib import Path

        from rig.simulate import SimulatedTrial, simulate_to_mcap

        trial = SimulatedTrial(speed_m_s=args.speed, distance_m=args.distance, duration_s=args.duration,
                               rate_hz=args.rate, people=args.people, sensor=args.sensor, seed=args.seed,
                               span_m=args.span, rate_bpm=args.breathing_rate)
        out = simulate_to_mcap(trial, Path(args.output), force=args.force)
        print(f"wrote {out}")
        if args.json:
            from rig import strict_json

            strict_json.emit({"output": str(out)})
        return 0

    p.set_defaults(func=run)


def _add_analyze(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "analyze", help="respiration of every person in a recording (MCAP or Stray Scanner folder)")
    p.add_argument("path", help="an .mcap recording or a Stray Scanner capture folder")
    p.add_argument("--roi", default="auto", help="auto | u0,v0,u1,v1 (pixels, first frame) | a mask image")
    p.add_argument("--roi-weight", type=float, default=0.2, help="MICP weight of RoI points")
    p.add_argument("--eq4-abs", action="store_true", help="use eq. 4's |ICP| − |MICP| instead of the signed difference")
    p.add_argument("--projection", default="z", metavar="z|normal|principal",
                   help="axis of the ICP − MICP difference: z (camera, the paper's; default), normal (of the RoI "
                        "surface) or principal (of the difference over the trial)")
    p.add_argument("--model", default=None, help="another ONNX person-segmentation model")
    p.add_argument("--truth-masks", action="store_true", help="use the simulator's masks instead of segmentation")
    p.add_argument("--outputs", default=None, metavar="FILE",
                   help="write translations, y(t) and rates to this .mcap, on the recording's timeline (for Foxglove)")
    p.add_argument("--force", action="store_true", help="with --outputs: replace an existing file")

    def run(args: argparse.Namespace) -> int:
        from rig.analyze_cli import run_analyze

        return run_analyze(args)

    p.set_defaults(func=run)


def _add_lazy_commands(p: argparse.ArgumentParser, name: str, table: dict) -> None:
    """One sub-command per row of a lazy table (rig/lazy_commands.py): each declares its own options in
    the module it runs, and importing those is slow, so only the one on this command line is loaded."""
    sub = p.add_subparsers(dest=f"{name}_name", required=True)
    wanted = _ARGV[1] if len(_ARGV) > 1 and _ARGV[0] == name else None
    for row, (help_text, _module, add_arguments, runner) in table.items():
        c = command(sub, row, help=help_text)
        if row == wanted:
            add_arguments(c)
        c.set_defaults(func=runner)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    from rig.bench import BENCHMARKS

    p = command(sub, "bench", help="benchmarks: accuracy and speed targets, printed as tables (--json)")
    _add_lazy_commands(p, "bench", BENCHMARKS)


def _add_check(sub: argparse._SubParsersAction) -> None:
    from rig.check import CHECKS

    p = command(sub, "check", help="firmware conformance: run a device's PROTOCOL.md contract against it (pass/fail table)")
    _add_lazy_commands(p, "check", CHECKS)


DEMO_ROOT = "recordings/demo"
"""The demo's archive unless --root names another: kept apart from the lab's ./recordings."""


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "demo", help="the speed protocol on the simulated rig: record, analyse, score, report "
                                  f"(archive: --root, default {DEMO_ROOT})")
    p.add_argument("--trial-s", type=float, default=22.0, help="seconds per trial, s (≥ 22 to be scored)")
    p.add_argument("--speeds", type=float, nargs="+", default=[0.0, 0.05, 0.10, 0.15, 0.20],
                   help="base speeds, m/s (default the paper's 0–0.20)")
    p.add_argument("--participant", default="P01", help="the simulated participant's pseudonym")
    p.set_defaults(demo_root=DEMO_ROOT)

    def run(args: argparse.Namespace) -> int:
        from rig.demo import run_demo

        return run_demo(args)

    p.set_defaults(func=run)


def _add_devices(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "devices", help="list and probe attached L515s, X4M05 radars and robot bases (--sim: the simulators)")
    p.add_argument("--sim", action="store_true",
                   help="start the simulated L515, X4M05 and robot base (one scene) and probe those instead")
    p.add_argument("--timeout", type=float, default=5.0, help="each probe's timeout, s (default 5)")
    p.add_argument("--scan-timeout", type=float, default=None,
                   help="BLE scan duration, s (default 3; 1 with --sim, whose base advertises every 20 ms)")
    p.add_argument("--write-profile", metavar="FILE", default=None,
                   help="write a commented rig profile naming the devices found (and a fresh pairing key)")
    p.add_argument("--force", action="store_true", help="with --write-profile: replace an existing file")

    def run(args: argparse.Namespace) -> int:
        from rig.devices import cli_devices

        return cli_devices(args)

    p.set_defaults(func=run)


def _add_sessions(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "sessions", help="the session archive: list, show, verify, export (and create, add)")

    from rig.archive import add_arguments

    add_arguments(p)

    def run(args: argparse.Namespace) -> int:
        from rig.archive import run_sessions

        return run_sessions(args)

    p.set_defaults(func=run)


def _add_score(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "score", help="LiDAR respiration against the UWB reference (a recording or a session)")
    p.add_argument("target", help="an .mcap recording, or a session id in the archive (scores every trial)")
    p.add_argument("--truth-masks", action="store_true", help="use the simulator's masks instead of segmentation")
    p.add_argument("--window", type=float, default=None, help="rate window, s (default 20)")
    p.add_argument("--hop", type=float, default=None, help="rate window hop, s (default 2)")
    p.add_argument("--include-degraded", action="store_true",
                   help="pool a session's degraded trials too (left out of the pooled statistics by default)")

    def run(args: argparse.Namespace) -> int:
        from rig.archive import archive_root
        from rig.score import run_score

        args.root = archive_root(args.root, args.rig)
        return run_score(args)

    p.set_defaults(func=run)


def _add_record(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "record", help="record a trial: every device stream into one crash-safe MCAP (lab or --sim)")
    p.add_argument("--sim", action="store_true", help="the three simulators on one scene (L515, X4M05, robot base)")
    p.add_argument("--duration", type=float, default=None, help="recording time, s (default: until Ctrl-C)")
    p.add_argument("-o", "--output", default=None,
                   help="the .mcap to write (default: recordings/lab-<time>.mcap, or sim-<time>.mcap with --sim)")
    p.add_argument("--distance", type=float, default=2.0,
                   help="the participant's distance to their back, m (simulated with --sim; the clearance check uses it)")
    p.add_argument("--speed", type=float, default=0.0, help="drive the base back and forth at this speed, m/s (0: still)")
    p.add_argument("--span", type=float, default=0.3, help="travel of the back-and-forth motion, m")
    p.add_argument("--color", action="store_true", help="also record the L515 colour camera on /lidar/color")
    p.add_argument("--participant", default="S01", help="participant pseudonym for the trial metadata")
    p.add_argument("--seed", type=int, default=1, help="scene seed (simulation only)")
    p.add_argument("--no-live", action="store_true",
                   help="no live view (Foxglove WebSocket) and no live analysis (/live/... topics, live rates on the console)")

    def run(args: argparse.Namespace) -> int:
        from rig.record.free_running import cli_record

        return cli_record(args)

    p.set_defaults(func=run)


def _add_inspect(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "inspect", help="summarise a recording: topics, counts, rates, gaps, drops, clock sync, metadata")
    p.add_argument("file", help="an .mcap recording")

    def run(args: argparse.Namespace) -> int:
        from rig.record.recover import cli_inspect

        return cli_inspect(args)

    p.set_defaults(func=run)


def _add_recover(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "recover", help="turn a killed recorder's MCAP (no summary) into a valid file")
    p.add_argument("file", help="the damaged .mcap")
    p.add_argument("-o", "--output", default=None, help="where to write (default: FILE.recovered.mcap)")
    p.add_argument("--force", action="store_true", help="replace an existing output file")

    def run(args: argparse.Namespace) -> int:
        from rig.record.recover import cli_recover

        return cli_recover(args)

    p.set_defaults(func=run)


def _add_resync(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "resync", help="re-map device timestamps of a recording with clocks refitted over the whole trial")
    p.add_argument("file", help="a recording made by `rig record` (it carries /clock/<device> samples)")
    p.add_argument("-o", "--output", default=None, help="where to write (default: FILE.resynced.mcap)")
    p.add_argument("--force", action="store_true", help="replace an existing output file")

    def run(args: argparse.Namespace) -> int:
        from rig.record.resync import cli_resync

        return cli_resync(args)

    p.set_defaults(func=run)


def _add_report(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "report", help="a session's results as one self-contained HTML page, with its PNGs, CSVs and JSON",
                description="Per trial: MICP next to the ICP-only and direct-RoI baselines against the UWB "
                            "reference (mm, with the simulator's truth where recorded) and the translations "
                            "with the base's odometry. Per session, only what its trials' conditions make "
                            "meaningful: error against speed or distance where the trials vary it, per "
                            "participant where there are several, a Bland-Altman of non-overlapping windows, "
                            "Table I where trials carry segmentation scores.")
    p.add_argument("session", help="a session id in the archive")
    p.add_argument("-o", "--output", default=None, help="report folder (default: <session folder>/report)")
    p.add_argument("--truth-masks", action="store_true", help="use the simulator's masks instead of segmentation")
    p.add_argument("--window", type=float, default=None,
                   help="rate window, s (default 20, as rig score; also the Bland-Altman's non-overlapping window)")
    p.add_argument("--hop", type=float, default=None, help="rate window hop, s (default 2, as rig score)")
    p.add_argument("--refresh", action="store_true", help="recompute the cached series instead of reusing them")
    p.add_argument("--include-degraded", action="store_true",
                   help="pool degraded trials too (default: drawn and marked, left out of pooled numbers)")
    p.add_argument("--force", action="store_true",
                   help="replace files in the report folder that an earlier report did not write")
    p.add_argument("--settings", metavar="HASH", default=None,
                   help="show the results rig reanalyze stored under these settings (a unique prefix will do), the "
                        "series computed with them; default: the trials' original scores")
    p.add_argument("--sweep", action="store_true",
                   help="add the sweep: MICP error (median, 25–75 %%) per speed and distance against each parameter "
                        "the session's stored settings vary (rig reanalyze --sweep)")

    def run(args: argparse.Namespace) -> int:
        from rig.archive import archive_root
        from rig.report import run_report

        args.root = archive_root(args.root, args.rig)
        return run_report(args)

    p.set_defaults(func=run)


def _add_reanalyze(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "reanalyze", help="the pipeline and scoring again over archived trials as Dask tasks "
                                       "(sweeps too), results stored per settings hash (docs/reanalysis.md)")
    from rig.reanalyze.cli import add_arguments  # light: argparse only until it runs

    add_arguments(p)

    def run(args: argparse.Namespace) -> int:
        from rig.reanalyze.cli import run_reanalyze

        return run_reanalyze(args)

    p.set_defaults(func=run)


def _add_run(sub: argparse._SubParsersAction) -> None:
    from protocols import PROTOCOLS  # light: dataclasses and scripts only

    p = command(sub, "run", help="run a trial protocol (plan, limit checks, prompts, record, score, catalog)")
    p.add_argument("protocol", choices=list(PROTOCOLS), help="; ".join(f"{k}: {v.description}" for k, v in PROTOCOLS.items()))
    p.add_argument("--participant", action="append", required=True,
                   help="pseudonym, e.g. P07 (repeat for protocols that seat two)")
    p.add_argument("--sim", action="store_true", help="the simulated rig, its scene set from each trial's conditions")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a protocol parameter, e.g. --set trial_s=20 --set speeds_m_s=0,0.2")
    p.add_argument("--dry-run", action="store_true", help="print the plan and every limit it checks; move nothing")
    p.add_argument("--yes", action="store_true", help="answer operator prompts automatically")
    p.add_argument("--resume", metavar="SESSION", help="continue an interrupted session; finished trials are skipped")
    p.add_argument("--no-live", action="store_true",
                   help="no live view (Foxglove WebSocket) and no live analysis (/live/... topics, live rates on the console)")

    def run(args: argparse.Namespace) -> int:
        from rig.run_cli import cli_run

        return cli_run(args)

    p.set_defaults(func=run)


def _add_replay(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "replay", help="serve recordings on the live Foxglove WebSocket at real time × R (like ros2 bag play)")
    p.add_argument("files", nargs="+", metavar="FILE",
                   help=".mcap recordings played together in log_time order (e.g. trial.mcap trial.pipeline.mcap)")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed, s of recording per s of real time (default 1; 2 plays twice as fast)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.add_argument("--port", type=int, default=None, help="TCP port (default: the rig profile's [live] port)")

    def run(args: argparse.Namespace) -> int:
        from rig.live.replay import cli_replay

        return cli_replay(args)

    p.set_defaults(func=run)


COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_models,
    _add_simulate,
    _add_analyze,
    _add_bench,
    _add_check,
    _add_demo,
    _add_import,
    _add_devices,
    _add_sessions,
    _add_score,
    _add_record,
    _add_inspect,
    _add_recover,
    _add_resync,
    _add_report,
    _add_reanalyze,
    _add_run,
    _add_replay,
]


_ARGV: list[str] = []

EXIT_CODES = """exit codes (every command):
  0    done; for rig run, rig demo and rig record: every trial complete and within the quality limits
  1    done, but something failed or a trial is degraded (rig sessions verify: problems found;
       rig reanalyze: a trial could not be analysed;
       rig devices: a device missing or not answering; rig check: a clause failed); also an internal error
  2    usage or input error: one line names the file, field or frame (nothing was changed)
  130  interrupted (Ctrl-C or SIGTERM); what was recorded is kept and catalogued"""


class UsageError(Exception):
    """A command line argparse refused: its usage and message, so ``--json`` can still answer in JSON."""

    def __init__(self, usage: str, message: str) -> None:
        super().__init__(message)
        self.usage, self.message = usage, message


class RigParser(argparse.ArgumentParser):
    """argparse, but a refused command line raises :class:`UsageError` instead of exiting from deep inside."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(self.format_usage(), f"{self.prog}: error: {message}")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; ``argv`` (default: sys.argv) decides which benchmark's options are loaded."""
    global _ARGV
    _ARGV = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")][:2]
    parser = RigParser(
        prog="rig", parents=[_shared(defaults=True)],
        description="lidar-rig: contactless respiration sensing with a moving LiDAR (ICP/MICP).",
        epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub)
    return parser


def _run(args: argparse.Namespace, argv: list[str]) -> tuple[int, str | None]:
    """The command's exit code and, when it failed, the one line that says why (printed to stderr)."""
    try:
        return int(args.func(args) or 0), None
    except RigError as exc:
        return 2, f"rig: error: {exc}"
    except KeyboardInterrupt:
        return 130, "rig: interrupted"
    except Exception as exc:  # noqa: BLE001 - the one guard: a bug is one line and a log file, never a traceback
        from rig.crash_log import one_line, write_crash_log

        log = write_crash_log(exc, argv)
        where = f"; the traceback is in {log}" if log is not None else "; no folder was writable for the traceback"
        return 1, f"rig: internal error: {one_line(exc)}{where}"


def main(argv: list[str] | None = None) -> int:
    from rig import strict_json  # light: json and math only

    words = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:  # exit 2 as argparse would, and under --json still one JSON object
        sys.stderr.write(exc.usage + exc.message + "\n")
        if "--json" in words:
            strict_json.emit({"command": None, "exit_code": 2, "error": exc.message.split(": error: ", 1)[-1]})
        return 2
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    # With --json, stdout is exactly one JSON object whatever happens (the command's, else this one).
    with strict_json.json_output() if args.json else contextlib.nullcontext() as out:
        code, line = _run(args, words)
        if line:
            print(line, file=sys.stderr)
        if out is not None and not out.emitted:
            strict_json.emit({"command": args.command, "exit_code": code,
                              "error": line.removeprefix("rig: ").removeprefix("error: ") if line else None})
    return code


if __name__ == "__main__":
    sys.exit(main())

"""One CLI convention: shared options after every command, SI units in every flag's help, strict JSON."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import pytest

from rig import cli, recording
from rig.archive import Archive
from rig.bench import BENCHMARKS
from rig.check import CHECKS

SHARED = {"--root", "--rig", "--json"}
UNIT = re.compile(r"(\bm\b|\bs\b|m/s|\bHz\b|\bbpm\b|\bppm\b|\bpx\b|pixels|weight|\bdegrees?\b|°)")


def _leaves() -> dict[tuple[str, ...], argparse.ArgumentParser]:
    """Every command's parser, with each benchmark's and check's own options loaded."""
    found: dict[tuple[str, ...], argparse.ArgumentParser] = {}

    def walk(parser: argparse.ArgumentParser, path: tuple[str, ...]) -> None:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        found.setdefault(path, parser)
        for name, child in (subs[0].choices.items() if subs else ()):
            walk(child, (*path, name))

    for prefix in [[], *[["bench", b] for b in BENCHMARKS], *[["check", c] for c in CHECKS]]:
        parser = cli.build_parser(prefix)
        walk(parser, ())
        for path in [p for p in list(found) if prefix and p[:2] == tuple(prefix)]:
            found[path] = _find(parser, path)
    return {path: p for path, p in found.items() if path}


def _find(parser: argparse.ArgumentParser, path: tuple[str, ...]) -> argparse.ArgumentParser:
    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return parser


LEAVES = _leaves()


def test_every_command_takes_the_shared_options_after_its_name() -> None:
    assert len(LEAVES) > 30  # every command, sub-command, benchmark and check
    missing = [" ".join(path) for path, p in LEAVES.items()
               if not SHARED <= {o for a in p._actions for o in a.option_strings}]
    assert missing == []


@pytest.mark.parametrize("argv", [["sessions", "list", "--root", "R"], ["--root", "R", "sessions", "list"],
                                  ["sessions", "--root", "R", "list"], ["report", "S", "--root", "R"],
                                  ["inspect", "f.mcap", "--root", "R"], ["models", "path", "--root", "R"]])
def test_root_is_the_same_option_wherever_it_is_given(argv: list[str]) -> None:
    args = cli.build_parser(argv).parse_args(argv)
    assert args.root == "R" and args.json is False and args.rig is None


def test_every_flag_is_documented_and_every_number_says_its_unit() -> None:
    undocumented, unitless = [], []
    for path, parser in LEAVES.items():
        for action in parser._actions:
            if not action.option_strings or action.dest == "help":
                continue
            where = f"{' '.join(path)} {action.option_strings[-1]}"
            if not action.help:
                undocumented.append(where)
            elif action.type is float and not UNIT.search(action.help):
                unitless.append(f"{where}: {action.help!r}")
    assert undocumented == [] and unitless == []


def test_no_flag_is_in_a_non_si_unit() -> None:
    flags = {o for p in LEAVES.values() for a in p._actions for o in a.option_strings}
    assert not [f for f in flags if re.search(r"(-mm|-cm|-minutes|-ms|-fps|fps)$", f)]


def _strict(text: str) -> object:
    def refuse(constant: str) -> None:
        raise AssertionError(f"invalid JSON constant {constant}")

    lines = text.strip().splitlines()
    assert len(lines) == 1, f"--json printed {len(lines)} lines: {text[:300]}"
    return json.loads(lines[0], parse_constant=refuse)


def test_json_is_one_strict_object_on_stdout_even_for_errors(tmp_path: Path, capsys) -> None:
    assert cli.main(["sessions", "list", "--root", str(tmp_path / "nowhere"), "--json"]) == 2
    out = capsys.readouterr()
    failure = _strict(out.out)
    assert failure["exit_code"] == 2 and "no archive here" in failure["error"]
    assert out.err.startswith("rig: error: ")
    assert cli.main(["models", "path", "--json"]) == 0
    assert _strict(capsys.readouterr().out)["path"].endswith(".onnx")


def test_a_refused_command_line_is_exit_2_and_under_json_still_one_object(capsys) -> None:
    assert cli.main(["sessions", "list", "--bogus", "--json"]) == 2
    out = capsys.readouterr()
    assert _strict(out.out) == {"command": None, "exit_code": 2, "error": "unrecognized arguments: --bogus"}
    assert out.err.startswith("usage: rig") and out.err.rstrip().endswith("rig: error: unrecognized arguments: --bogus")
    assert cli.main(["bench", "nosuch"]) == 2
    out = capsys.readouterr()
    assert out.out == "" and "invalid choice: 'nosuch'" in out.err


def test_json_of_inspect_and_sessions_parses_strictly(tmp_path: Path, capsys) -> None:
    trial = tmp_path / "t.mcap"
    with recording.RecordingWriter(trial) as writer:  # one depth frame: rates are undefined (NaN before)
        import numpy as np

        writer.write_calibration(np.diag([500.0, 500.0, 1.0]), 8, 6, 10)
        writer.write_depth(np.full((6, 8), 2000, np.uint16), 0.001, 10)
    assert cli.main(["inspect", str(trial), "--json"]) == 0
    _strict(capsys.readouterr().out)
    root = tmp_path / "archive"
    with Archive(root) as archive:
        session = archive.create_session("P07", "seated")
        archive.add_trial(session.id, trial)
    for argv in (["sessions", "list"], ["sessions", "show", session.id], ["sessions", "verify"]):
        code = cli.main([*argv, "--root", str(root), "--json"])
        out = _strict(capsys.readouterr().out)
        assert code in (0, 1) and out is not None


def test_report_of_an_unknown_session_says_what_to_do(tmp_path: Path, capsys) -> None:
    root = tmp_path / "archive"
    with Archive(root) as archive:
        archive.create_session("P07", "speed")
    assert cli.main(["report", "2026-01-01_P01_speed_1", "--root", str(root)]) == 2
    err = capsys.readouterr().err
    assert "not in the catalog" in err and "the latest here: " in err and f"rig sessions list --root {root}" in err


def test_exit_codes_are_in_the_help_and_the_readme() -> None:
    text = cli.build_parser([]).format_help()
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    for code in ("0", "1", "2", "130"):
        assert re.search(rf"^\s+{code}\s", text, re.M), code
        assert re.search(rf"^\| `{code}` \|", readme, re.M), code


def test_sessions_list_after_the_demo_points_at_the_demo_archive(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("RIG_RECORDINGS", raising=False)
    monkeypatch.delenv("RIG_PROFILE", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no user profile naming another archive
    with Archive(tmp_path / "recordings" / "demo") as archive:
        archive.create_session("P01", "speed")
    assert cli.main(["sessions", "list"]) == 2
    assert "archives inside it: --root recordings/demo" in capsys.readouterr().err
    assert not (tmp_path / "recordings" / "catalog.sqlite").exists()
    assert cli.main(["sessions", "list", "--root", "recordings/demo"]) == 0
    assert "P01" in capsys.readouterr().out

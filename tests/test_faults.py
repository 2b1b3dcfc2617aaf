"""The fault suite: nothing recorded is lost or overwritten, the catalog tells the truth, and every
fault is one line (an unexpected one: one line and a log file), never a traceback.

Each test is one case a new user hit (issue "Nothing lost, nothing overwritten, no tracebacks"),
run against the real commands and files, so that none comes back. The cases that need the whole
simulated rig (kill -9 during ``rig run``, a lost device) are in ``tests/test_protocols.py``.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rig import cli
from rig.archive import SCHEMA_VERSION, Archive
from rig.errors import RigError
from rig.recording import RecordingWriter, read_info

REPO = Path(__file__).resolve().parents[1]
START_NS = 1_700_000_000_000_000_000


def _recording(path: Path, frames: int = 5) -> Path:
    k = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    with RecordingWriter(path) as writer:
        writer.add_metadata("trial", {"protocol": "seated", "source": "simulator", "sensor": "l515", "distance_m": 2.0})
        for i in range(frames):
            stamp = START_NS + int(i * 1e8)
            writer.write_calibration(k, 160, 120, stamp)
            writer.write_depth(np.full((120, 160), 8000 + i, np.uint16), 0.00025, stamp, sensor="l515")
    return path


def _one_line_error(capsys: pytest.CaptureFixture[str], prefix: str = "rig: error: ") -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(prefix), err
    return lines[0]


# -- one guard at the CLI's top -----------------------------------------------------------------
def test_an_unexpected_error_is_one_line_and_a_log_file_with_the_traceback(tmp_path: Path, capsys, monkeypatch) -> None:
    import rig.record.recover as recover_module

    def broken(_args):  # a bug deep inside a command
        return {}["missing key"]

    monkeypatch.setattr(recover_module, "cli_inspect", broken)
    monkeypatch.setenv("RIG_LOG_DIR", str(tmp_path / "logs"))
    assert cli.main(["inspect", "whatever.mcap"]) == 1
    line = _one_line_error(capsys, "rig: internal error: KeyError: 'missing key'; the traceback is in ")
    log = Path(line.rsplit(" ", 1)[-1])
    assert log.parent == tmp_path / "logs"
    text = log.read_text()
    assert "Traceback (most recent call last)" in text and "broken" in text and "inspect whatever.mcap" in text


# -- outputs are never overwritten, never the input, never half-written ---------------------------
@pytest.mark.parametrize("command", ["recover", "resync"])
def test_derived_outputs_refuse_the_input_and_existing_files(tmp_path: Path, capsys, command: str) -> None:
    source = _recording(tmp_path / "a.mcap")
    before = source.read_bytes()
    assert cli.main([command, str(source), "-o", str(source)]) == 2
    assert "the output must differ from the input" in _one_line_error(capsys)
    existing = tmp_path / "b.mcap"
    existing.write_bytes(b"keep me")
    assert cli.main([command, str(source), "-o", str(existing)]) == 2
    assert f"{existing}: exists; give another output path, or --force" in _one_line_error(capsys)
    assert existing.read_bytes() == b"keep me" and source.read_bytes() == before


def test_a_failed_resync_leaves_no_partial_file(tmp_path: Path, capsys) -> None:
    source = _recording(tmp_path / "a.mcap")  # no /clock samples: nothing to resync from
    assert cli.main(["resync", str(source), "-o", str(tmp_path / "out.mcap")]) == 2
    assert "no clock-sync samples" in _one_line_error(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mcap"]


def test_recover_with_force_replaces_only_once_complete(tmp_path: Path, capsys) -> None:
    source = _recording(tmp_path / "a.mcap")
    target = tmp_path / "r.mcap"
    target.write_bytes(b"old")
    assert cli.main(["recover", str(source), "-o", str(target), "--force"]) == 0
    assert read_info(target).topics["/lidar/depth"] == 5
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]


def test_rig_record_never_writes_over_an_existing_recording(tmp_path: Path, capsys) -> None:
    existing = _recording(tmp_path / "trial.mcap")
    before = existing.read_bytes()
    assert cli.main(["record", "--sim", "--duration", "1", "-o", str(existing)]) == 2
    assert "exists; a recording is never overwritten" in _one_line_error(capsys)
    assert existing.read_bytes() == before


def test_export_to_an_unwritable_place_is_one_line(tmp_path: Path, capsys, monkeypatch) -> None:
    root = tmp_path / "rec"
    with Archive(root) as arch:
        session = arch.create_session("P07", "seated")
        arch.add_trial(session.id, _recording(tmp_path / "t.mcap"))
    monkeypatch.setenv("RIG_RECORDINGS", str(root))
    assert cli.main(["sessions", "export", session.id, "-o", "/proc/x.zip"]) == 2
    assert "/proc/x.zip: folder /proc is not writable" in _one_line_error(capsys)
    out = tmp_path / "out.zip"
    assert cli.main(["sessions", "export", session.id, "-o", str(out)]) == 0
    capsys.readouterr()
    first = out.read_bytes()
    assert cli.main(["sessions", "export", session.id, "-o", str(out)]) == 2  # the first export is kept
    assert "exists" in _one_line_error(capsys) and out.read_bytes() == first


# -- the catalog under concurrency ---------------------------------------------------------------
def _create(root: str) -> str:
    with Archive(root) as arch:
        return arch.create_session("P07", "speed").id


def test_eight_processes_creating_sessions_at_once_all_get_their_own(tmp_path: Path) -> None:
    Archive(tmp_path).close()
    with multiprocessing.get_context("spawn").Pool(8) as pool:
        ids = pool.map(_create, [str(tmp_path)] * 8)
    assert len(set(ids)) == 8 and sorted(int(i.rsplit("_", 1)[1]) for i in ids) == list(range(1, 9))


def test_one_writer_per_session_and_a_dead_writers_lock_is_taken_over(tmp_path: Path, caplog) -> None:
    with Archive(tmp_path) as arch:
        session = arch.create_session("P07", "speed")
        with arch.lock_session(session.id):
            assert arch.session_locked(session.id)
            code = ("from rig.archive import Archive\n"
                    f"a = Archive({str(tmp_path)!r})\n"
                    f"with a.lock_session({session.id!r}):\n    pass\n")
            proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
            assert proc.returncode != 0
            assert f"session {session.id} is being recorded by pid {os.getpid()}" in proc.stderr
        assert not arch.session_locked(session.id)
        # A writer killed while holding the lock: the kernel released the flock, its note stays behind.
        lock = arch.session_dir(session) / ".rig-session.lock"
        lock.write_text(json.dumps({"pid": 999999, "host": "lab-laptop", "since": "2026-01-01T00:00:00",
                                    "command": "run speed"}))
        with caplog.at_level("WARNING"), arch.lock_session(session.id):
            pass
        assert "taking over the lock of pid 999999 on lab-laptop" in caplog.text


def test_a_killed_writer_shows_as_interrupted_and_recovers_without_losing_its_file(tmp_path: Path) -> None:
    with Archive(tmp_path / "rec") as arch:
        session = arch.create_session("P07", "speed")
        trial = arch.begin_trial(session.id, "speed_0")
        assert trial.status == "recording"
        path = arch.trial_path(trial)
        full = _recording(tmp_path / "full.mcap", frames=20).read_bytes()
        path.write_bytes(full[: len(full) * 2 // 3])  # the writer was killed: no footer, no summary
        (arch.session_dir(session) / "stray.mcap").write_bytes(full)
        problems = {p.kind: p for p in arch.verify(session.id)}
        assert set(problems) == {"interrupted", "uncatalogued"}
        assert problems["uncatalogued"].path.name == "stray.mcap"
        recovered = arch.recover_trial(trial.id)
        assert recovered.status == "recovered" and recovered.original == trial.path
        assert path.read_bytes() == full[: len(full) * 2 // 3]  # the interrupted file is kept as it was
        assert 0 < read_info(arch.trial_path(recovered)).topics["/lidar/depth"] <= 20
        assert {p.kind for p in arch.verify(session.id)} == {"uncatalogued"}


def test_a_version_1_catalog_is_migrated_keeping_every_trial(tmp_path: Path) -> None:
    db = sqlite3.connect(tmp_path / "catalog.sqlite")
    db.executescript("""
        CREATE TABLE schema_version (version INTEGER NOT NULL); INSERT INTO schema_version VALUES (1);
        CREATE TABLE sessions (id TEXT PRIMARY KEY, date TEXT NOT NULL, participant TEXT NOT NULL, protocol TEXT NOT NULL,
            conditions TEXT NOT NULL DEFAULT '{}', devices TEXT NOT NULL DEFAULT '[]', notes TEXT NOT NULL DEFAULT '',
            created_at TEXT NOT NULL);
        CREATE TABLE trials (id TEXT PRIMARY KEY, session_id TEXT NOT NULL REFERENCES sessions(id), name TEXT NOT NULL,
            path TEXT NOT NULL UNIQUE, sha256 TEXT NOT NULL, size_bytes INTEGER NOT NULL, duration_s REAL,
            devices TEXT NOT NULL DEFAULT '[]', conditions TEXT NOT NULL DEFAULT '{}',
            status TEXT NOT NULL CHECK (status IN ('complete', 'aborted', 'recovered')), scores TEXT, added_at TEXT NOT NULL);
        INSERT INTO sessions VALUES ('s1', '2026-01-01', 'P07', 'speed', '{}', '[]', '', 'x');
        INSERT INTO trials VALUES ('s1/a', 's1', 'a', '2026-01-01/s1/a.mcap', 'abc', 1, 1.0, '[]', '{}', 'aborted', NULL, 'x');
    """)
    db.close()
    with Archive(tmp_path) as arch:
        (trial,) = arch.trials("s1")
        assert (trial.status, trial.reason, trial.original) == ("aborted", "", "")
        arch.mark_trial("s1/a", "interrupted", "writer killed")  # the new statuses are allowed
        assert arch.trial("s1/a").status == "interrupted"
        version = arch.db.execute("SELECT max(version) AS v FROM schema_version").fetchone()["v"]
    assert version == SCHEMA_VERSION


def test_a_trial_that_never_wrote_a_byte_is_forgotten_but_one_with_a_file_is_not(tmp_path: Path) -> None:
    with Archive(tmp_path) as arch:
        session = arch.create_session("P07", "speed")
        empty = arch.begin_trial(session.id, "a")
        arch.forget_trial(empty.id)
        assert arch.trials(session.id) == []
        kept = arch.begin_trial(session.id, "b")
        arch.trial_path(kept).write_bytes(b"partial")
        with pytest.raises(RigError, match="never wrote a byte"):
            arch.forget_trial(kept.id)


# -- imports ------------------------------------------------------------------------------------
@pytest.mark.parametrize("make", ["garbage", "empty", "missing", "folder"])
def test_a_failed_realsense_import_leaves_nothing_behind(tmp_path: Path, capsys, make: str) -> None:
    bag = tmp_path / "in.bag"
    if make == "garbage":
        bag.write_bytes(b"not a bag" * 100)
    elif make == "empty":
        bag.write_bytes(b"")
    elif make == "folder":
        bag.mkdir()
    assert cli.main(["import", "realsense", str(bag), "-o", str(tmp_path / "out.mcap")]) == 2
    _one_line_error(capsys)
    assert not (tmp_path / "out.mcap").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_an_import_never_overwrites_its_input(tmp_path: Path, capsys) -> None:
    source = _recording(tmp_path / "a.mcap")
    before = source.read_bytes()
    # no -o: the default output (the input with .mcap) is the input itself
    assert cli.main(["import", "realsense", str(source)]) == 2
    assert "the output must differ from the input" in _one_line_error(capsys)
    assert source.read_bytes() == before


@pytest.mark.parametrize("who", ["Jane Doe", "jane.doe@example.org"])
def test_every_way_a_participant_enters_refuses_a_name(tmp_path: Path, capsys, who: str) -> None:
    assert cli.main(["record", "--sim", "--participant", who, "-o", str(tmp_path / "r.mcap")]) == 2
    assert "participant" in _one_line_error(capsys)
    folder = tmp_path / "capture"
    (folder / "depth").mkdir(parents=True)
    assert cli.main(["import", "strayscanner", str(folder), "--participant", who, "-o", str(tmp_path / "s.mcap")]) == 2
    assert "participant" in _one_line_error(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture"]


# -- the archive root ---------------------------------------------------------------------------
def test_reading_commands_never_create_an_archive_where_a_typo_points(tmp_path: Path, capsys) -> None:
    typo = tmp_path / "recordngs"
    assert cli.main(["sessions", "list", "--root", str(typo)]) == 2
    assert f"{typo}: no archive here" in _one_line_error(capsys)
    assert not typo.exists()
    afile = tmp_path / "file"
    afile.write_text("x")
    assert cli.main(["sessions", "list", "--root", str(afile)]) == 2
    assert "is a file, not an archive folder" in _one_line_error(capsys)


def test_a_report_into_an_unwritable_folder_is_one_line(tmp_path: Path, capsys, monkeypatch) -> None:
    root = tmp_path / "rec"
    with Archive(root) as arch:
        session = arch.create_session("P07", "seated")
    assert cli.main(["report", session.id, "--root", str(root), "-o", "/proc/report"]) == 2
    assert "/proc/report: cannot create the report folder" in _one_line_error(capsys)
    assert cli.main(["report", session.id, "--root", str(tmp_path / "nowhere")]) == 2
    assert "no archive" in _one_line_error(capsys) and not (tmp_path / "nowhere").exists()


# -- damaged bytes --------------------------------------------------------------------------------
def _damaged(tmp_path: Path) -> Path:
    """A recording of 3 chunks, 10 bytes flipped in the middle one."""
    k = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    path = tmp_path / "damaged.mcap"
    rng = np.random.default_rng(0)
    with RecordingWriter(path, chunk_size=40_000) as writer:
        writer.add_metadata("trial", {"protocol": "seated", "source": "simulator", "sensor": "l515"})
        for i in range(30):
            stamp = START_NS + int(i * 1e8)
            writer.write_calibration(k, 160, 120, stamp)
            writer.write_depth(rng.integers(7000, 9000, (120, 160)).astype(np.uint16), 0.00025, stamp, sensor="l515")
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    for i in range(10):
        data[middle + i] ^= 0xA5
    path.write_bytes(bytes(data))
    return path


def test_flipped_bytes_are_named_by_time_range_and_the_rest_is_read(tmp_path: Path, capsys) -> None:
    from rig.recording import iter_depth_frames

    path = _damaged(tmp_path)
    damage: list = []
    frames = list(iter_depth_frames(path, damage=damage))
    assert len(damage) == 1 and 0 < len(frames) < 30
    hurt = damage[0]
    assert hurt.start_ns >= START_NS and hurt.end_ns <= START_NS + int(29 * 1e8)
    assert not any(hurt.start_ns <= f.stamp_ns <= hurt.end_ns for f in frames)
    # inspect names it and fails; recover leaves it out and says so; resync refuses to write a copy
    assert cli.main(["inspect", str(path)]) == 1
    assert "damaged:" in capsys.readouterr().out
    assert cli.main(["recover", str(path), "-o", str(tmp_path / "r.mcap")]) == 0
    out = capsys.readouterr().out
    assert "1 damaged chunk(s) left out" in out
    assert read_info(tmp_path / "r.mcap").topics["/lidar/depth"] == len(frames)
    assert cli.main(["resync", str(path), "-o", str(tmp_path / "s.mcap")]) == 2
    assert "damaged" in _one_line_error(capsys) and not (tmp_path / "s.mcap").exists()


def test_a_file_of_only_the_magic_is_one_line_everywhere(tmp_path: Path, capsys) -> None:
    path = tmp_path / "magic.mcap"
    path.write_bytes(b"\x89MCAP0\r\n")
    for argv in (["inspect", str(path)], ["score", str(path)], ["analyze", str(path)]):
        assert cli.main(argv) == 2, argv
        assert str(path) in _one_line_error(capsys)


def test_a_report_over_a_tampered_trial_leaves_it_out_and_says_why(tmp_path: Path) -> None:
    from rig.report import build_report

    root = tmp_path / "rec"
    with Archive(root) as arch:
        session = arch.create_session("P07", "seated")
        trial = arch.add_trial(session.id, _damaged(tmp_path))
        path = arch.trial_path(trial)
    data = bytearray(path.read_bytes())
    data[100] ^= 0xFF  # after cataloguing: the sha256 no longer matches
    path.write_bytes(bytes(data))
    page = build_report(session.id, root=root)
    assert "sha256 differs" in page.read_text()


def test_two_ctrl_c_in_a_row_still_close_the_recording_with_the_base_stopped(tmp_path: Path) -> None:
    import signal
    import time

    out = tmp_path / "r.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "record", "--sim", "-o", str(out)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = ""
        while "all devices streaming" not in line:  # an event, not a time: the recording has started
            line = proc.stderr.readline()
            assert line or proc.poll() is None, "rig record ended before streaming"
        proc.send_signal(signal.SIGINT)
        time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stdout
    info = read_info(out)  # a properly closed file: summary and footer
    assert info.metadata["recorder"]["stop_reason"] == "Ctrl-C"
    from rig.recording import iter_checked_messages

    commands = [json.loads(m.data) for _s, _c, m, _d in iter_checked_messages(out, ["/robot/command"])]
    assert commands[-1]["command"] == "stop" and commands[-1]["ok"]


def _leaf_commands() -> list[list[str]]:
    from rig.bench import BENCHMARKS
    from rig.check import CHECKS

    parser = cli.build_parser(["--help"])
    top = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")  # noqa: SLF001
    leaves = [[name] for name in top.choices if name not in ("bench", "check")]
    return leaves + [["bench", n] for n in BENCHMARKS] + [["check", n] for n in CHECKS]


@pytest.mark.parametrize("argv", _leaf_commands(), ids=" ".join)
def test_every_command_s_help_prints_without_a_traceback(argv: list[str], capsys) -> None:
    with pytest.raises(SystemExit) as done:
        cli.main([*argv, "--help"])
    assert done.value.code == 0
    assert "usage: rig" in capsys.readouterr().out

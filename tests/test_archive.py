"""The session archive: catalog round trip, integrity checks, export, pseudonym rules, CLI."""

import json
import sqlite3
import zipfile
from pathlib import Path

import numpy as np
import pytest

from rig import archive as archive_module
from rig.archive import Archive, parse_conditions, validate_pseudonym
from rig.cli import main
from rig.errors import RigError
from rig.recording import RecordingWriter, read_info

START_NS = 1_700_000_000_000_000_000


def _recording(path: Path, frames: int = 5, speed: float = 0.2, rate_hz: float = 10.0) -> Path:
    """A small real recording: depth, calibration and trial metadata, as the recorder writes them."""
    k = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    with RecordingWriter(path) as writer:
        writer.add_metadata("trial", {"protocol": "seated", "source": "simulator", "sensor": "l515",
                                      "speed_m_s": speed, "distance_m": 2.0})
        for i in range(frames):
            stamp = START_NS + int(i * 1e9 / rate_hz)
            writer.write_calibration(k, 160, 120, stamp)
            writer.write_depth(np.full((120, 160), 8000 + i, np.uint16), 0.00025, stamp, sensor="l515")
    return path


@pytest.fixture()
def filled(tmp_path):
    """An archive with one session of two trials (0.2 and 0.1 m/s)."""
    root = tmp_path / "recordings"
    arch = Archive(root)
    session = arch.create_session("P07", "seated", conditions={"room": "lab"}, devices=["l515", "x4m05"],
                                  date="2025-03-04")
    a = arch.add_trial(session.id, _recording(tmp_path / "fast.mcap", speed=0.2))
    b = arch.add_trial(session.id, _recording(tmp_path / "slow.mcap", speed=0.1), status="aborted")
    yield arch, session, a, b
    arch.close()


def test_trials_are_copied_into_the_layout_with_checksum_duration_and_devices(filled, tmp_path):
    arch, session, a, b = filled
    assert session.id == "2025-03-04_P07_seated_1"
    path = arch.trial_path(a)
    assert path == arch.root / "2025-03-04" / session.id / "fast.mcap" and path.is_file()
    assert (tmp_path / "fast.mcap").exists()  # copied, not moved
    import hashlib

    assert a.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert a.duration_s == pytest.approx(0.4, abs=1e-6)
    assert a.devices == ["lidar:l515"]
    assert a.conditions["speed_m_s"] == 0.2 and "protocol" not in a.conditions
    assert (a.status, b.status) == ("complete", "aborted")
    assert [t.id for t in arch.trials(session.id)] == [a.id, b.id]
    assert arch.find_trial(path).id == a.id and arch.find_trial(tmp_path / "fast.mcap") is None


def test_a_second_session_of_the_same_kind_gets_the_next_number(filled):
    arch, session, _, _ = filled
    assert arch.create_session("P07", "seated", date="2025-03-04").id == "2025-03-04_P07_seated_2"


def test_mark_and_scores_persist_across_connections(filled):
    arch, _, a, _ = filled
    arch.mark_trial(a.id, "recovered")
    arch.set_scores(a.id, {"pairs": [{"rate_error_bpm": 0.4}]})
    with Archive(arch.root) as again:
        trial = again.trial(a.id)
    assert trial.status == "recovered" and trial.scores == {"pairs": [{"rate_error_bpm": 0.4}]}
    with pytest.raises(RigError, match="status 'done'"):
        arch.mark_trial(a.id, "done")


def test_queries_filter_by_participant_protocol_and_conditions(filled):
    arch, session, _, _ = filled
    other = arch.create_session("P08", "walking", conditions={"room": "corridor"}, date="2025-03-05")
    assert [s.id for s in arch.sessions(participant="P08")] == [other.id]
    assert [s.id for s in arch.sessions(protocol="seated")] == [session.id]
    assert [s.id for s in arch.sessions(conditions={"room": "lab"})] == [session.id]
    # trial conditions (from the recording's metadata) match too; numbers compare as numbers
    assert [s.id for s in arch.sessions(conditions=parse_conditions(["speed_m_s=0.1"]))] == [session.id]
    assert arch.sessions(conditions={"speed_m_s": 0.3}) == []
    with pytest.raises(RigError, match="key=value"):
        parse_conditions(["speed"])


def test_verify_passes_then_reports_modified_missing_and_unreadable_files(filled, tmp_path):
    arch, session, a, b = filled
    assert {(p.trial_id, p.kind) for p in arch.verify(session.id)} == {(t.id, "unscored") for t in (a, b)
                                                                          if t.status == "complete"} != set()
    for trial in (a, b):
        arch.set_scores(trial.id, {"pairs": []})
    assert arch.verify() == [] and arch.verify(session.id) == []
    path_a, path_b = arch.trial_path(a), arch.trial_path(b)
    data = bytearray(path_a.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path_a.write_bytes(bytes(data))
    path_b.unlink()
    problems = {p.trial_id: p for p in arch.verify(session.id)}
    assert problems[a.id].kind == "modified" and problems[b.id].kind == "missing"
    # a file that matches its checksum but is not a readable recording
    path_b.write_bytes(b"not an mcap file")
    with arch.db:
        arch.db.execute("UPDATE trials SET sha256 = ? WHERE id = ?", (archive_module.sha256_of(path_b), b.id))
    problems = {p.trial_id: p for p in arch.verify(session.id)}
    assert problems[b.id].kind == "unreadable" and "bad magic" in problems[b.id].detail


def test_export_writes_files_and_manifest_to_a_folder_and_a_zip(filled, tmp_path):
    arch, session, a, b = filled
    arch.trial_path(a).with_name("fast.score.json").write_text('{"pairs": []}')
    folder = arch.export(session.id, tmp_path / "out")
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["session"]["participant"] == "P07"
    assert {t["file"]: t["sha256"] for t in manifest["trials"]} == {"fast.mcap": a.sha256, "slow.mcap": b.sha256}
    assert (folder / "fast.mcap").read_bytes() == arch.trial_path(a).read_bytes()
    assert (folder / "fast.score.json").exists()
    zipped = arch.export(session.id, tmp_path / "out.zip")
    with zipfile.ZipFile(zipped) as z:
        names = set(z.namelist())
        assert {f"{session.id}/manifest.json", f"{session.id}/fast.mcap", f"{session.id}/slow.mcap"} <= names
        assert json.loads(z.read(f"{session.id}/manifest.json"))["trials"][1]["status"] == "aborted"


def test_export_refuses_a_session_that_fails_verification(filled, tmp_path):
    arch, session, a, _ = filled
    arch.trial_path(a).unlink()
    with pytest.raises(RigError, match="fail verification"):
        arch.export(session.id, tmp_path / "out")


@pytest.mark.parametrize("bad, reason", [
    ("Jane Doe", "person's name"), ("Jane_Doe", "person's name"), ("Jean-Luc Picard", "person's name"),
    ("jane.doe@example.org", "e-mail"), ("Alice", "not a pseudonym"), ("P 07", "not a pseudonym"),
    ("../P07", "not a pseudonym"), ("", "not a pseudonym"),
])
def test_names_and_addresses_are_not_pseudonyms(bad, reason):
    with pytest.raises(RigError, match=reason):
        validate_pseudonym(bad)


@pytest.mark.parametrize("good", ["P07", "S01-b", "sub_12", "A1"])
def test_codes_are_pseudonyms(good):
    assert validate_pseudonym(good) == good


def test_bad_input_is_refused_with_one_line(tmp_path):
    arch = Archive(tmp_path / "r")
    with pytest.raises(RigError, match="not in the catalog"):
        arch.add_trial("nope", _recording(tmp_path / "x.mcap"))
    session = arch.create_session("P01", "seated")
    with pytest.raises(RigError, match="not an MCAP"):
        (tmp_path / "junk.mcap").write_bytes(b"junk" * 10)
        arch.add_trial(session.id, tmp_path / "junk.mcap")
    arch.add_trial(session.id, tmp_path / "x.mcap")
    with pytest.raises(RigError, match="already exists"):
        arch.add_trial(session.id, tmp_path / "x.mcap")
    with pytest.raises(RigError, match="protocol"):
        arch.create_session("P01", "../escape")


def test_a_catalog_from_a_newer_rig_is_refused(tmp_path):
    Archive(tmp_path).close()
    with sqlite3.connect(tmp_path / "catalog.sqlite") as db:
        db.execute("UPDATE schema_version SET version = 99")
    with pytest.raises(RigError, match="schema version 99 is newer"):
        Archive(tmp_path)


def test_cli_round_trip(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RIG_RECORDINGS", str(tmp_path / "rec"))
    assert main(["sessions", "create", "--participant", "P09", "--protocol", "seated", "--condition", "room=lab"]) == 0
    session_id = capsys.readouterr().out.strip()
    assert main(["sessions", "add", session_id, str(_recording(tmp_path / "t1.mcap"))]) == 0
    capsys.readouterr()
    assert main(["sessions", "list", "--participant", "P09", "--condition", "room=lab", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [s["id"] for s in listed] == [session_id] and listed[0]["trials"] == 1
    assert main(["sessions", "show", session_id]) == 0
    assert "t1  complete" in capsys.readouterr().out
    assert main(["sessions", "verify"]) == 1  # added but never scored
    assert capsys.readouterr().out.splitlines()[0].startswith("unscored: ")
    with Archive(tmp_path / "rec") as arch:
        arch.set_scores(f"{session_id}/t1", {"pairs": []})
    assert main(["sessions", "verify"]) == 0
    capsys.readouterr()
    trial_path = next((tmp_path / "rec").rglob("t1.mcap"))
    trial_path.write_bytes(trial_path.read_bytes()[:-7] + b"garbage")
    assert main(["sessions", "verify", session_id]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("modified: ") and out[-1] == "1 trial(s) checked, 1 problem(s)"
    assert main(["sessions", "create", "--participant", "John Smith", "--protocol", "seated"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "looks like a person's name" in err
    assert main(["sessions", "show", "missing-session"]) == 2
    assert read_info(tmp_path / "t1.mcap").topics  # the source file is left alone

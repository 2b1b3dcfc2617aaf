"""`rig reanalyze` on a small simulated archive: Dask worker processes give the serial numbers, a killed run
resumes, sweeps store one result per combination, the original scores stay, the catalog migrates 3 → 4."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rig import strict_json
from rig.archive import Archive, sha256_of
from rig.cli import main
from rig.reanalyze.settings import canonical, settings_hash
from rig.reanalyze.task import Job, run_job
from rig.score import add_simulated_uwb
from rig.simulate import SimulatedTrial, simulate_to_mcap

ORIGINAL = {"pairs": [{"lidar_target": 0, "uwb_target": 0, "rate_error_bpm": 0.123}], "note": "from rig run"}
"""A stand-in for the score rig run stored: re-analysis must never touch it."""
REPO = Path(__file__).resolve().parents[1]


def _corrupt(archive: Archive, trial_id: str) -> None:
    """Zero the file's header (a damaged chunk the reader skips with a warning; no header, no file) and
    catalogue the damaged bytes' sha256, so the worker meets the corrupt MCAP itself, not a checksum."""
    path = archive.trial_path(archive.trial(trial_id))
    data = bytearray(path.read_bytes())
    data[:64] = bytes(64)
    path.write_bytes(bytes(data))
    archive.db.execute("UPDATE trials SET sha256 = ? WHERE id = ?", (sha256_of(path), trial_id))
    archive.db.commit()


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Session ``…speed_1``: two short simulated trials (21 s at 5 Hz, with UWB) and a corrupt third;
    session ``…seated_1``: one trial, for sweeps. Every trial carries an original score."""
    work = tmp_path_factory.mktemp("reanalyze")
    root = work / "archive"
    files = []
    for k, speed in enumerate((0.0, 0.1)):
        lidar = simulate_to_mcap(SimulatedTrial(speed_m_s=speed, distance_m=2.0, duration_s=21.0, rate_hz=5.0,
                                                seed=k + 2, rate_bpm=13.0 + 3 * k), work / f"lidar{k}.mcap",
                                 show_progress=False)
        files.append(add_simulated_uwb(lidar, work / f"speed_{k}.mcap"))
    with Archive(root) as archive:
        speed = archive.create_session("P01", "speed")
        for path in files:
            archive.add_trial(speed.id, path)
        archive.add_trial(speed.id, files[0], name="broken")
        seated = archive.create_session("P02", "seated")
        archive.add_trial(seated.id, files[1], name="still")
        for trial in archive.trials():
            archive.set_scores(trial.id, ORIGINAL)
        _corrupt(archive, f"{speed.id}/broken")
    return root


@pytest.fixture()
def root(study: Path, tmp_path: Path) -> Path:
    """A copy of the study archive for one test."""
    copy = tmp_path / "archive"
    shutil.copytree(study, copy)
    return copy


def _ids(root: Path) -> tuple[str, str]:
    with Archive(root) as archive:
        sessions = {s.protocol: s.id for s in archive.sessions()}
    return sessions["speed"], sessions["seated"]


def test_two_worker_processes_give_the_serial_numbers_and_a_corrupt_trial_one_line(root: Path, capsys) -> None:
    speed, _ = _ids(root)
    code = main(["reanalyze", speed, "--root", str(root), "--workers", "2", "--truth-masks", "--json"])
    out = json.loads(capsys.readouterr().out)
    err = capsys.readouterr().err
    assert code == 1  # one trial failed
    assert out["workers"] == 2 and out["done"] == 2 and out["total"] == 3
    assert [f["trial"] for f in out["failed"]] == [f"{speed}/broken"]
    assert "\n" not in out["failed"][0]["error"] and "broken.mcap" in out["failed"][0]["error"]
    workers = {r["worker"] for r in out["results"]}
    assert all(int(w.rsplit(":", 1)[1]) != os.getpid() for w in workers)  # worker processes, not this one
    (hash_,) = {r["settings_hash"] for r in out["results"]}
    with Archive(root) as archive:
        for trial in archive.trials(speed):
            assert trial.scores == ORIGINAL  # the original score is never overwritten
            stored = archive.analysis(trial.id, hash_)
            assert stored is not None and stored.settings_hash == settings_hash(stored.settings)
            if trial.name == "broken":
                assert stored.status == "failed" and stored.scores is None
                continue
            # The serial reference: the same task in this process, one trial after the other.
            from rig.reanalyze.settings import config_from_settings

            serial = run_job(Job(trial.id, str(archive.trial_path(trial)), trial.sha256, hash_,
                                 config_from_settings(stored.settings), None))
            assert serial.ok, serial.error
            assert stored.status == "ok" and stored.scores == json.loads(strict_json.dumps(serial.scores))
            assert stored.scores["pairs"][0]["windows"] >= 1


def test_a_killed_run_resumes_where_it_stopped(root: Path, capsys) -> None:
    speed, _ = _ids(root)
    argv = [sys.executable, "-m", "rig.cli", "reanalyze", f"{speed}/speed_0", f"{speed}/speed_1", "--root",
            str(root), "--workers", "1", "--truth-masks"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    run = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, start_new_session=True)
    catalog = root / "catalog.sqlite"
    deadline = time.monotonic() + 240
    stored = 0
    try:
        while stored == 0:  # wait for the event: the first result committed to the catalog
            assert run.poll() is None, run.stderr.read().decode() if run.stderr else run.returncode
            assert time.monotonic() < deadline, "no result was committed in 240 s"
            time.sleep(0.05)
            with sqlite3.connect(catalog, timeout=10) as db:
                if db.execute("SELECT name FROM sqlite_master WHERE name = 'analyses'").fetchone():
                    stored = db.execute("SELECT count(*) FROM analyses WHERE status = 'ok'").fetchone()[0]
    finally:
        os.killpg(run.pid, signal.SIGKILL)  # the main process and its local cluster's workers, as a kill -9 would
        run.wait()
    with Archive(root) as archive:
        before = {a.trial_id: a for a in archive.analyses()}
    assert len(before) == 1  # the second trial was still running on the one worker
    code = main(["reanalyze", speed, "--root", str(root), "--serial", "--truth-masks", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and out["skipped"] == 1 and out["done"] == 1  # the corrupt trial fails again
    ran = {r["trial"] for r in out["results"]}
    assert not ran & set(before)  # only the rest ran
    with Archive(root) as archive:
        after = {a.trial_id: a for a in archive.analyses() if a.status == "ok"}
        assert set(after) == {t.id for t in archive.trials(speed) if t.name != "broken"}
        for trial_id, analysis in before.items():
            assert after[trial_id] == analysis  # kept as it was committed before the kill


def test_a_sweep_stores_one_result_per_combination_and_the_report_plots_it(root: Path, capsys) -> None:
    _, seated = _ids(root)
    code = main(["reanalyze", seated, "--root", str(root), "--serial", "--truth-masks", "--json",
                 "--sweep", "roi_weight=0,0.5", "--sweep", "icp.max_iterations=4,8"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["done"] == 4
    with Archive(root) as archive:
        stored = archive.analyses(f"{seated}/still")
        assert archive.trial(f"{seated}/still").scores == ORIGINAL
    combos = {(a.settings["pipeline"]["roi_weight"], a.settings["pipeline"]["icp"]["max_iterations"]) for a in stored}
    assert combos == {(0.0, 4), (0.0, 8), (0.5, 4), (0.5, 8)}
    for a in stored:
        assert a.settings_hash == settings_hash(a.settings) and a.status == "ok" and a.pipeline_version
        assert json.loads(canonical(a.settings)) == a.settings
    chosen = next(a for a in stored if a.settings["pipeline"]["roi_weight"] == 0.5
                  and a.settings["pipeline"]["icp"]["max_iterations"] == 8)
    assert main(["sessions", "show", seated, "--root", str(root), "--settings", chosen.settings_hash[:10],
                 "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["scores_shown"] == chosen.settings_hash and shown["trials"][0]["scores"] == ORIGINAL
    assert shown["trials"][0]["analysis"]["scores"] == chosen.scores
    report = root / "report"
    assert main(["report", seated, "--root", str(root), "-o", str(report), "--settings",
                 chosen.settings_hash[:10], "--sweep"]) == 0
    data = json.loads((report / "report.json").read_text())
    assert data["settings_shown"]["settings_hash"] == chosen.settings_hash
    assert data["config"]["truth_masks"] is True  # the series computed with the stored settings
    assert data["rates"][0]["source"] == f"re-analysis {chosen.settings_hash[:12]}"
    assert data["sweep"]["parameters"] == ["icp.max_iterations", "roi_weight"]
    assert {r["value"] for r in data["sweep"]["rows"] if r["parameter"] == "roi_weight"} == {0.0, 0.5}
    assert (report / "sweep_roi_weight.png").is_file() and "Scores shown" in (report / "index.html").read_text()
    assert main(["sessions", "export", seated, "--root", str(root), "-o", str(root / "export")]) == 0
    manifest = json.loads((root / "export" / seated / "manifest.json").read_text())
    assert sorted(a["settings_hash"] for a in manifest["analyses"]) == sorted(a.settings_hash for a in stored)


@pytest.mark.parametrize("argv, message", [
    (["--sweep", "roi_weigt=0,1"], "--sweep roi_weigt: unknown setting (did you mean roi_weight?)"),
    (["--sweep", "roi_weight=0,x"], "--sweep roi_weight=x: expected a number"),
    (["--sweep", "icp=3"], "--sweep icp: names a group of settings"),
    (["--sweep", "roi_weight"], "--sweep 'roi_weight': expected KEY=VALUE,VALUE,…"),
])
def test_a_bad_sweep_is_one_line_before_anything_runs(root: Path, capsys, argv: list[str], message: str) -> None:
    assert main(["reanalyze", "--all", "--root", str(root), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"rig: error: {message}") and "\n" not in err
    with Archive(root) as archive:
        assert archive.analyses() == []


def test_an_unknown_settings_prefix_is_one_line(root: Path, capsys) -> None:
    speed, _ = _ids(root)
    assert main(["sessions", "show", speed, "--root", str(root), "--settings", "abc"]) == 2
    assert "--settings abc: no stored results in session" in capsys.readouterr().err


def test_a_version_3_catalog_migrates_to_4_and_keeps_its_trials(study: Path, tmp_path: Path) -> None:
    copy = tmp_path / "old"
    shutil.copytree(study, copy)
    with sqlite3.connect(copy / "catalog.sqlite") as db:  # as schema 3 left it: no analyses table
        db.execute("DROP TABLE analyses")
        db.execute("DELETE FROM schema_version")
        db.execute("INSERT INTO schema_version(version) VALUES (3)")
        before = db.execute("SELECT * FROM trials ORDER BY id").fetchall()
    with Archive(copy) as archive:
        assert archive.db.execute("SELECT max(version) FROM schema_version").fetchone()[0] == 4
        assert [tuple(r) for r in archive.db.execute("SELECT * FROM trials ORDER BY id")] == before
        assert archive.analyses() == [] and all(t.scores == ORIGINAL for t in archive.trials())
        schema = archive.db.execute("SELECT sql FROM sqlite_master WHERE name = 'analyses'").fetchone()[0]
    assert "settings_hash" in schema and "pipeline_version" in schema


def test_trials_are_chosen_by_session_trial_and_filters(study: Path) -> None:
    import datetime as dt

    from rig.errors import RigError
    from rig.reanalyze.cli import select_trials

    with Archive(study) as archive:
        speed, seated = (s.id for s in sorted(archive.sessions(), key=lambda s: s.protocol != "speed"))
        today = archive.session(speed).date
        tomorrow = (dt.date.fromisoformat(today) + dt.timedelta(days=1)).isoformat()
        names = lambda trials: sorted(t.name for t in trials)  # noqa: E731
        assert names(select_trials(archive, [], True)) == ["broken", "speed_0", "speed_1", "still"]
        assert names(select_trials(archive, [seated, f"{speed}/speed_1"], False)) == ["speed_1", "still"]
        assert names(select_trials(archive, [], True, protocol="seated")) == ["still"]
        assert names(select_trials(archive, [], True, participant="P01", until=today)) == ["broken", "speed_0",
                                                                                           "speed_1"]
        assert select_trials(archive, [], True, since=tomorrow) == []
        assert select_trials(archive, [], True, statuses=["aborted"]) == []
        with pytest.raises(RigError, match="or --all"):
            select_trials(archive, [], False)
        with pytest.raises(RigError, match="--since 'May 1': expected a date YYYY-MM-DD"):
            select_trials(archive, [], True, since="May 1")
        with pytest.raises(RigError, match="session 'nope' is not in the catalog"):
            select_trials(archive, ["nope"], False)

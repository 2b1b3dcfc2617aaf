"""Data-quality gates (issue 10, item 1): a trial with dropped frames is degraded, with the reason; a clean one is not.

The drops are made where the lab makes them: the simulated L515 stalls (``L515Simulator.stall``), its
frame numbers jump, the driver counts the gap, the recorder and the gates see it. The gate functions
are also tested on their own with chosen numbers, next to the real path.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import math
import sqlite3
import time
from pathlib import Path

import numpy as np
import pytest

from rig import cli, quality, strict_json
from rig.archive import SCHEMA_VERSION, Archive
from rig.errors import RigError
from rig.profile import QualityProfile, parse_profile
from rig.recording import RecordingWriter

START_NS = 1_700_000_000_000_000_000
RECORD_S = 4.0
STALL_S = 0.2
"""Short stalls: the driver declares a camera lost after 0.5 s without a frame, a trial then aborts."""
STALLS = 15


def _strict(text: str):
    """json.loads that refuses NaN and Infinity, as a strict parser does."""
    def refuse(name: str):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def _one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rig: error: "), err
    return lines[0]


# -- the gates on chosen numbers ---------------------------------------------------------------------
def _stream(delivered: int, window_s: float = 10.0, nominal: float = 30.0, gap: float = 0.05, **drops: int):
    return quality.StreamQuality("depth", "/lidar/depth", nominal, delivered, window_s,
                                 {"device": drops.get("device", 0), "driver queue": drops.get("queue", 0),
                                  "recorder": drops.get("recorder", 0)}, gap)


def test_each_gate_names_its_number_its_limit_and_passes_inside_it() -> None:
    limits = QualityProfile()
    half = _stream(153, device=147, gap=1.6)
    (rate, drops, gap) = quality.stream_reasons(half, limits)
    assert rate == "depth 15.2 Hz of 30 Hz nominal (51 %; limit ≥ 90 %)"
    assert drops == "depth: 147 of 300 frames dropped (49 %; limit 5 %): device 147, driver queue 0, recorder 0"
    assert gap == "depth: gap of 1.60 s (limit 1 s)"
    assert quality.stream_reasons(_stream(301), limits) == []
    assert quality.stream_reasons(_stream(0), limits) == ["depth: no messages (30 Hz nominal)"]

    reset = quality.ClockQuality("l515", samples=370, accepted=130, rejected=240, segments=8, scale_ms=7.25,
                                 drift_ppm=1001.0)
    assert quality.clock_reasons(reset, limits) == [
        "l515 clock: fit residual 7.25 ms (limit 5 ms)",
        "l515 clock: 240 of 370 samples rejected (65 %; limit 20 %)",
        "l515 clock: 7 reset(s), 8 fit segments (limit 0 reset(s))"]
    assert quality.clock_reasons(quality.ClockQuality("l515", 300, 299, 1, 1, 0.3, 30.0), limits) == []

    lost = quality.TrackingQuality(target=0, frames_total=600, frames=590, reseeds=200, failed_frames=10, roi_points=40)
    assert quality.tracking_reasons(lost, limits) == [
        "person 0: tracked without re-seed in 65 % of 600 frames (200 re-seeds, 10 failed; limit ≥ 90 %)",
        "person 0: RoI of 40 points (limit ≥ 100)"]
    looser = QualityProfile(min_tracking_share=0.5, min_roi_points=10)
    assert quality.tracking_reasons(lost, looser) == []

    verdict = quality.judge(quality.TrialQuality([half], [reset], [lost]), limits)
    assert verdict.degraded and len(verdict.reasons) == 8
    assert not quality.judge(quality.TrialQuality([_stream(301)]), limits).degraded


def test_quality_round_trips_through_the_catalog_json_strictly() -> None:
    measured = quality.TrialQuality([_stream(300)], [quality.ClockQuality("x4m05", 3, 0, 0, 0, math.nan, math.nan)])
    limits = QualityProfile()
    stored = quality.catalog_json(measured, quality.judge(measured, limits), limits)
    text = strict_json.dumps(stored)
    back = quality.TrialQuality.from_json(_strict(text))
    assert back.streams[0].delivered == 300 and back.clocks[0].segments == 0
    assert stored["status"] == "degraded" and stored["reasons"] == ["x4m05 clock: never fitted (3 samples)"]


# -- the profile's [quality] section ---------------------------------------------------------------
def test_an_out_of_range_quality_limit_is_one_line_naming_file_and_key(tmp_path: Path, capsys) -> None:
    with pytest.raises(RigError, match=r"^x.toml \[quality\] min_delivered_share = 1.5: outside 0–1 share$"):
        parse_profile("[quality]\nmin_delivered_share = 1.5\n", "x.toml")
    with pytest.raises(RigError, match=r"\[quality\] max_gap_s = 0: outside 0.05–60 s"):
        parse_profile("[quality]\nmax_gap_s = 0\n", "x.toml")
    with pytest.raises(RigError, match=r"\[quality\] min_tracking: unknown key"):
        parse_profile("[quality]\nmin_tracking = 0.5\n", "x.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[quality]\nmax_drop_share = -0.1\n")
    assert cli.main(["inspect", str(tmp_path / "any.mcap"), "--rig", str(bad)]) == 2
    assert _one_line_error(capsys) == f"rig: error: {bad} [quality] max_drop_share = -0.1: outside 0–1 share"


def test_the_shipped_profiles_state_every_limit_at_its_default() -> None:
    from rig.profile import builtin_profile, load_profile

    example = Path(__file__).resolve().parents[1] / "docs" / "rig.example.toml"
    assert builtin_profile("sim").quality == QualityProfile() == load_profile(example).quality
    for name in ("[quality]", "min_delivered_share", "min_roi_points"):
        assert name in example.read_text()


# -- the real path: a stalled L515 under rig record, and a clean recording -----------------------------
class Stalls:
    """Stall the simulated L515 ``count`` times for ``seconds`` each, each time once ``every`` frames came in
    since the last stall (the frames counted by the driver: the event, not a clock)."""

    def __init__(self, count: int = STALLS, seconds: float = STALL_S, every: int = 6) -> None:
        self.count, self.seconds, self.every = count, seconds, every
        self.done = 0
        self._frames_at_last = -every
        self.world = None
        """The simulated world stalled (its L515 simulator's counters outlive the recording)."""

    def poll(self, session, world) -> bool:
        """One step: stall if it is time; True while stalls are left."""
        frames = session.l515.stats()["frames"]
        self.world = world
        if self.done < self.count and frames - self._frames_at_last >= self.every:
            world.l515.stall(self.seconds)
            self.done += 1
            self._frames_at_last = frames
        return self.done < self.count


def _record(path: Path, stalls: Stalls | None) -> tuple[int, str]:
    """``rig record --sim`` on the real path; with ``stalls`` the simulated L515 stalls again and again first."""
    from rig.record import free_running

    original = free_running.record_free_running

    def with_fault(device_set, run, on_started=None, **kwargs):
        def started(session):
            on_started(session)
            deadline = time.monotonic() + 30.0
            while stalls is not None and session.failure() is None and stalls.poll(session, device_set.world):
                assert time.monotonic() < deadline, f"only {stalls.done} stalls within 30 s"
                time.sleep(0.01)

        return original(device_set, run, on_started=started, **kwargs)

    out = io.StringIO()
    free_running.record_free_running = with_fault
    try:
        with contextlib.redirect_stdout(out):
            code = cli.main(["record", "--sim", "--duration", str(RECORD_S), "-o", str(path)])
    finally:
        free_running.record_free_running = original
    return code, out.getvalue()


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, int, str, Stalls | None]]:
    folder = tmp_path_factory.mktemp("quality")
    out = {}
    for name, stalls in (("clean", None), ("stalled", Stalls())):
        path = folder / f"{name}.mcap"
        code, text = _record(path, stalls)
        out[name] = (path, code, text, stalls)
    return out


def test_a_stalled_l515_makes_rig_record_say_degraded_with_the_reasons_and_exit_1(recordings) -> None:
    path, code, text, stalls = recordings["stalled"]
    assert code == 1 and stalls.done == STALLS, text
    assert "quality: degraded" in text
    reasons = [line.strip().removeprefix("degraded: ") for line in text.splitlines() if "degraded: " in line]
    assert any(r.startswith("depth ") and "Hz of 30 Hz nominal" in r for r in reasons), reasons
    assert any(r.startswith("depth: ") and "frames dropped" in r and "device " in r for r in reasons), reasons
    assert not any(r.startswith(("UWB", "base telemetry")) for r in reasons), reasons  # only the L515 stalled


def test_a_clean_simulated_recording_is_not_degraded(recordings) -> None:
    path, code, text, _ = recordings["clean"]
    assert code == 0 and "quality: ok" in text, text
    report = _strict(_inspect_json(path))
    assert report["quality"]["status"] == "ok" and report["quality"]["reasons"] == []


def _inspect_json(path: Path) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(["inspect", str(path), "--json"]) == 0
    return out.getvalue()


def test_inspect_json_carries_the_verdict_and_drops_by_cause_and_strict_parses(recordings) -> None:
    path, _, _, stalls = recordings["stalled"]
    report = _strict(_inspect_json(path))
    verdict = report["quality"]
    assert verdict["status"] == "degraded" and verdict["limits"]["min_delivered_share"] == 0.9
    depth = next(s for s in verdict["streams"] if s["topic"] == "/lidar/depth")
    # every frame the simulated camera did not send is a frame-number gap the driver counted as a device drop
    lost_by_simulator = stalls.world.l515.stats.stalled
    assert lost_by_simulator >= STALLS and depth["drops"]["device"] >= lost_by_simulator
    assert depth["drops"]["recorder"] == 0
    assert depth["max_gap_s"] >= 0.9 * STALL_S
    assert depth["delivered_share"] < 0.9
    # the topic table's dropped column is the same number, no longer 0
    (row,) = [t for t in report["topics"] if t["topic"] == "/lidar/depth"]
    assert row["dropped"] == depth["dropped"] > 0 and row["drops"] == depth["drops"]
    # the recorder measured each topic's longest gap once, where it wrote it (final recorder metadata)
    recorded_gap = report["metadata"]["recorder"]["max_gap_s"]["/lidar/depth"]
    assert recorded_gap == pytest.approx(depth["max_gap_s"], abs=0.01)


def test_inspect_against_a_stricter_profile_judges_a_clean_file_degraded(recordings, tmp_path: Path, capsys) -> None:
    path, _, _, _ = recordings["clean"]
    strict = tmp_path / "strict.toml"
    strict.write_text("[quality]\nmax_gap_s = 0.05\n")  # 30 Hz depth has 33 ms intervals, telemetry 50 ms
    assert cli.main(["inspect", str(path), "--rig", str(strict)]) == 0
    out = capsys.readouterr().out
    assert "quality: degraded" in out and "gap of" in out


# -- the catalog ---------------------------------------------------------------------------------------
def _small_recording(path: Path) -> Path:
    k = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    with RecordingWriter(path) as writer:
        writer.add_metadata("trial", {"protocol": "speed", "source": "simulator", "sensor": "l515", "distance_m": 2.0})
        for i in range(5):
            stamp = START_NS + int(i * 1e8)
            writer.write_calibration(k, 160, 120, stamp)
            writer.write_depth(np.full((120, 160), 8000 + i, np.uint16), 0.00025, stamp, sensor="l515")
    return path


def test_a_version_2_catalog_is_migrated_to_degraded_and_quality(tmp_path: Path) -> None:
    with Archive(tmp_path) as arch:  # today's schema, then rolled back to what version 2 looked like
        session = arch.create_session("P07", "speed")
        trial = arch.add_trial(session.id, _small_recording(tmp_path / "t.mcap"))
    db = sqlite3.connect(tmp_path / "catalog.sqlite")
    db.executescript("""
        ALTER TABLE trials RENAME TO t3; DROP INDEX trials_by_session;
        CREATE TABLE trials (id TEXT PRIMARY KEY, session_id TEXT NOT NULL REFERENCES sessions(id), name TEXT NOT NULL,
            path TEXT NOT NULL UNIQUE, sha256 TEXT NOT NULL, size_bytes INTEGER NOT NULL, duration_s REAL,
            devices TEXT NOT NULL DEFAULT '[]', conditions TEXT NOT NULL DEFAULT '{}',
            status TEXT NOT NULL CHECK (status IN ('recording', 'complete', 'aborted', 'interrupted', 'recovered')),
            scores TEXT, added_at TEXT NOT NULL, reason TEXT NOT NULL DEFAULT '', original TEXT NOT NULL DEFAULT '');
        INSERT INTO trials SELECT id, session_id, name, path, sha256, size_bytes, duration_s, devices, conditions,
            status, scores, added_at, reason, original FROM t3;
        DROP TABLE t3; DELETE FROM schema_version; INSERT INTO schema_version VALUES (2);
    """)
    db.close()
    with Archive(tmp_path) as arch:
        (migrated,) = arch.trials(session.id)
        assert (migrated.id, migrated.sha256, migrated.status, migrated.quality) == (trial.id, trial.sha256,
                                                                                    "complete", None)
        degraded = {"status": "degraded", "reasons": ["depth 15.2 Hz of 30 Hz nominal (51 %)"], "streams": []}
        assert arch.set_quality(trial.id, degraded).status == "degraded"
        assert arch.trial(trial.id).quality_reasons == degraded["reasons"] == [arch.trial(trial.id).reason]
        cleared = arch.set_quality(trial.id, {"status": "ok", "reasons": []})
        assert (cleared.status, cleared.reason) == ("complete", "")
        assert arch.db.execute("SELECT max(version) AS v FROM schema_version").fetchone()["v"] == SCHEMA_VERSION
        assert arch.db.execute("SELECT 1 FROM sqlite_master WHERE name = 'trials_by_session'").fetchone()


def test_an_aborted_trial_keeps_its_status_and_gets_its_numbers(tmp_path: Path) -> None:
    with Archive(tmp_path) as arch:
        session = arch.create_session("P07", "speed")
        trial = arch.add_trial(session.id, _small_recording(tmp_path / "t.mcap"), status="aborted")
        gated = arch.set_quality(trial.id, {"status": "degraded", "reasons": ["UWB: no messages (17 Hz nominal)"]})
        assert gated.status == "aborted" and gated.quality_reasons == ["UWB: no messages (17 Hz nominal)"]
        assert gated.reason == trial.reason  # why it ended early stays


def test_sessions_show_and_verify_list_a_degraded_trial_with_its_reasons(tmp_path: Path, capsys) -> None:
    with Archive(tmp_path) as arch:
        session = arch.create_session("P07", "speed")
        trial = arch.add_trial(session.id, _small_recording(tmp_path / "t.mcap"))
        arch.set_scores(trial.id, {"pairs": []})
        arch.set_quality(trial.id, {"status": "degraded", "reasons": ["depth: gap of 2.00 s (limit 1 s)"]})
    assert cli.main(["sessions", "--root", str(tmp_path), "show", session.id]) == 0
    out = capsys.readouterr().out
    assert " degraded " in out and "degraded: depth: gap of 2.00 s (limit 1 s)" in out
    assert cli.main(["sessions", "--root", str(tmp_path), "show", session.id, "--json"]) == 0
    (shown,) = _strict(capsys.readouterr().out)["trials"]
    assert shown["status"] == "degraded" and shown["quality"]["reasons"] == ["depth: gap of 2.00 s (limit 1 s)"]
    assert cli.main(["sessions", "--root", str(tmp_path), "verify", session.id]) == 0  # the file itself is intact
    out = capsys.readouterr().out
    assert f"degraded: {tmp_path / trial.path} (trial {trial.id}): depth: gap of 2.00 s" in out
    assert "1 trial(s) checked, 0 problem(s), 1 degraded" in out


# -- pooled statistics ---------------------------------------------------------------------------------
def _scored(name: str, status: str, lidar: list[float], uwb: list[float]):
    from rig.score.cli import Scored

    pair = {"lidar_window_bpm": lidar, "uwb_window_bpm": uwb}
    return Scored(name, {"pairs": [pair]}, status, ["depth 15.2 Hz of 30 Hz nominal (51 %)"] if status == "degraded" else [])


def test_pooled_statistics_leave_degraded_trials_out_unless_asked() -> None:
    from rig.score.cli import pool

    trials = [_scored("speed_0", "complete", [15.0, 15.5], [15.0, 15.0]),
              _scored("speed_10", "degraded", [9.0, 9.0], [15.0, 15.0])]
    pooled = pool(trials)
    assert pooled["trials"] == ["speed_0"] and pooled["windows"] == 2
    assert pooled["mean_abs_error_bpm"] == pytest.approx(0.25)
    assert pooled["excluded"] == [{"trial": "speed_10", "reasons": ["depth 15.2 Hz of 30 Hz nominal (51 %)"]}]
    everything = pool(trials, include_degraded=True)
    assert everything["trials"] == ["speed_0", "speed_10"] and everything["excluded"] == []
    assert everything["mean_abs_error_bpm"] == pytest.approx((0.0 + 0.5 + 6.0 + 6.0) / 4)


# -- rig run on the simulated rig: catalogue, console, exit code, pooled score -------------------------
@pytest.mark.slow
def test_rig_run_catalogues_a_stalled_trial_degraded_exits_1_and_pooling_leaves_it_out(tmp_path: Path, capsys,
                                                                                         monkeypatch) -> None:
    """Two trials of the speed protocol; the L515 stalls 15 times in the second. The clean one is complete,
    the stalled one degraded with its reasons (catalog, console, --json), ``rig run`` exits 1, and
    ``rig score SESSION`` pools only the clean one unless ``--include-degraded``."""
    from rig import run_cli
    from rig.run import RunHooks, run_protocol

    stalls = Stalls(count=STALLS, every=15)

    def stall(trial, waited_s: float) -> None:  # called every 0.25 s of the trial's wait
        if trial.conditions.name == "speed_10" and waited_s >= 3.0:
            stalls.poll(trial.recording, trial.recording.device_set.world)

    monkeypatch.setattr(run_cli, "run_protocol", functools.partial(run_protocol, hooks=RunHooks(on_tick=stall)))
    code = cli.main(["run", "speed", "--participant", "P07", "--sim", "--yes", "--root", str(tmp_path), "--json",
                     "--set", "trial_s=21", "--set", "countdown_s=2", "--set", "speeds_m_s=0,0.1"])
    captured = capsys.readouterr()
    out, err = captured.out, captured.err  # --json: the one JSON object on stdout, the console on stderr
    assert code == 1 and stalls.done == stalls.count, out + err
    result = _strict(out)
    statuses = {t["name"]: t["status"] for t in result["trials"]}
    assert statuses == {"speed_0": "complete", "speed_10": "degraded"}, result
    assert "degraded: depth" in err and "frames dropped" in err  # the console's lines under the trial
    archive = Archive(tmp_path)
    trials = {t.name: t for t in archive.trials()}
    clean, degraded = trials["speed_0"], trials["speed_10"]
    assert clean.quality["status"] == "ok" and clean.quality["tracking"], clean.quality
    assert degraded.status == "degraded"
    assert any(r.startswith("depth: ") and "frames dropped" in r for r in degraded.quality_reasons), degraded.quality
    depth = next(s for s in degraded.quality["streams"] if s["topic"] == "/lidar/depth")
    assert depth["drops"]["device"] >= stalls.world.l515.stats.stalled >= STALLS
    session = result["session_id"]

    assert cli.main(["score", session, "--root", str(tmp_path), "--json"]) == 0
    pooled = _strict(capsys.readouterr().out)["pooled"]
    assert pooled["trials"] == ["speed_0"] and [e["trial"] for e in pooled["excluded"]] == ["speed_10"]
    assert cli.main(["score", session, "--root", str(tmp_path), "--json", "--include-degraded"]) == 0
    assert _strict(capsys.readouterr().out)["pooled"]["trials"] == ["speed_0", "speed_10"]
    assert Archive(tmp_path).trial(degraded.id).status == "degraded"  # rescoring keeps the recording's verdict


def test_a_file_the_rig_did_not_record_is_not_judged(tmp_path: Path, capsys) -> None:
    path = _small_recording(tmp_path / "imported.mcap")  # depth only, no devices metadata: nothing to judge by
    assert cli.main(["inspect", str(path), "--json"]) == 0
    assert _strict(capsys.readouterr().out)["quality"] is None
    assert cli.main(["inspect", str(path)]) == 0
    assert "quality: not judged" in capsys.readouterr().out

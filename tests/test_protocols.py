"""Trial protocols and ``rig run``: plans and limit checks, overrides, pseudonyms, and the speed
protocol end to end on the simulated rig (L515 software device, X4M05 emulator on a pty, robot
base over bleak/bumble): recorded, catalogued, scored; aborted mid-trial with a stopped base and
a readable file; resumed without redoing the finished trial.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from drivers.robot_base.protocol import BaseState
from protocols import PROTOCOLS
from protocols.api import Limits, PlanningRig, apply_overrides, make_plan, parse_overrides
from rig import cli, recording
from rig.archive import Archive
from rig.connect import MissingDevice
from rig.errors import RigError
from rig.format import topics
from rig.profile import builtin_profile
from rig.run import LiveTrial, RunHooks, run_protocol

RECORDED = ("complete", "degraded")
"""A trial that ran its course. On a loaded host the simulated camera renders late and drops frames, and the
quality gates rightly catalogue the trial degraded; these tests are about the flow, not the data quality,
which tests/test_quality.py checks with faults injected on purpose."""

FAST = {"trial_s": "21", "countdown_s": "2", "speeds_m_s": "0,0.1"}
"""Two speeds, 23 s trials: the shortest that still give the score its 20 s of LiDAR/UWB overlap."""


def plan_of(name: str, overrides: dict[str, str] | None = None, participants: tuple[str, ...] = ("P07", "P08")):
    spec = PROTOCOLS[name]
    params = apply_overrides(spec.params_type(), overrides or {}, name)
    return make_plan(name, spec.run, params, participants[: spec.participants],
                     Limits.of_profile(builtin_profile("sim"), params.min_clearance_m))


# -- plans, parameters, participants (no devices) -----------------------------------------------
def test_default_plans_are_the_papers_trials() -> None:
    speed = plan_of("speed")
    assert [t.conditions.speed_m_s for t in speed.trials] == [0.0, 0.05, 0.10, 0.15, 0.20]
    assert {t.conditions.distance_m for t in speed.trials} == {2.0}
    assert all(t.duration_s == 63 for t in speed.trials)  # 1 min + 3 s countdown
    assert all(m.span_m == 0.5 for t in speed.trials for m in t.motions)
    assert not speed.trials[0].motions  # 0 cm/s: the base stays still
    distance = plan_of("distance")
    assert [t.conditions.distance_m for t in distance.trials] == [1, 2, 3, 4, 5]
    assert {t.conditions.speed_m_s for t in distance.trials} == {0.20}
    (multi,) = plan_of("multi_person").trials
    assert [(p.pseudonym, p.distance_m, p.yaw_deg) for p in multi.conditions.people] == [("P07", 2.5, 90.0), ("P08", 2.5, 0.0)]
    (overall,) = plan_of("overall").trials
    assert overall.duration_s == 303 and overall.conditions.speed_m_s == 0.20
    seg = plan_of("segmentation")
    assert [t.conditions.distance_m for t in seg.trials] == [1, 2, 3, 4] and all(t.conditions.color for t in seg.trials)
    assert not any(t.conditions.color for t in speed.trials + distance.trials)
    for plan in (speed, distance, seg):
        assert plan.ok, plan.failures()


def test_each_limit_check_fails_when_it_should() -> None:
    too_fast = plan_of("speed", {"speeds_m_s": "0.1,0.4"})
    assert [c.what for c in too_fast.failures()] == ["speed_40: speed ≤ base limit"]
    too_close = plan_of("speed", {"distance_m": "0.85", "speeds_m_s": "0.2"})
    (failure,) = too_close.failures()
    assert failure.what == "speed_20: clearance to P07" and "closest 0.78 m" in failure.detail
    too_far = plan_of("distance", {"span_m": "0.95"})
    assert {c.what.split(": ")[1] for c in too_far.failures()} == {"travel within limits"}
    too_short = plan_of("overall", {"trial_s": "10"})
    assert [c.what for c in too_short.failures()] == ["overall: long enough to score"]


def test_overrides_are_typed_and_bad_ones_are_one_line_errors() -> None:
    params = apply_overrides(PROTOCOLS["speed"].params_type(), parse_overrides(["trial_s=20", "speeds_m_s=0, 0.2"]), "speed")
    assert params.trial_s == 20.0 and params.speeds_m_s == (0.0, 0.2)
    cases = {"trial_s=abc": "--set trial_s=abc: expected a number",
             "countdown_s=1.5": "--set countdown_s=1.5: expected an integer",
             "speeds_m_s=,": "--set speeds_m_s=,: expected comma-separated numbers",
             "trail_s=3": "--set trail_s: protocol speed has no parameter 'trail_s'",
             "trial_s=-3": "--set trial_s: -3.0 must not be negative"}
    for pair, message in cases.items():
        with pytest.raises(RigError, match="^" + message.replace("(", r"\(")) as err:
            apply_overrides(PROTOCOLS["speed"].params_type(), parse_overrides([pair]), "speed")
        assert "\n" not in str(err.value)
    with pytest.raises(RigError, match="expected key=value"):
        parse_overrides(["trial_s"])


def test_the_planner_refuses_a_protocol_that_reuses_a_trial_name() -> None:
    rig = PlanningRig(["P07"])
    with rig.trial("a", distance_m=2.0):
        pass
    with pytest.raises(RigError, match="trial 'a' twice"):
        with rig.trial("a", distance_m=2.0):
            pass


@pytest.mark.parametrize("who", ["Jane Doe", "jane.doe@example.org", "Jane_Doe", "anna"])
def test_a_name_or_email_as_participant_is_rejected_before_anything(tmp_path: Path, who: str) -> None:
    with pytest.raises(RigError, match="participant"):
        run_protocol("speed", who, sim=True, overrides=FAST, root=tmp_path)
    assert not list(tmp_path.iterdir())  # no catalog, no session folder


def test_multi_person_needs_two_distinct_pseudonyms(tmp_path: Path) -> None:
    with pytest.raises(RigError, match="seats 2 participant"):
        run_protocol("multi_person", "P07", dry_run=True, root=tmp_path)
    with pytest.raises(RigError, match="same pseudonym twice"):
        run_protocol("multi_person", ["P07", "P07"], dry_run=True, root=tmp_path)


def test_a_failing_limit_moves_nothing_and_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["run", "speed", "--participant", "P07", "--sim", "--yes", "--root", str(tmp_path),
            "--set", "speeds_m_s=0,0.4", "--set", "trial_s=21"]
    assert cli.main(argv) == 2
    out, err = capsys.readouterr()
    assert err.strip().splitlines() == ["rig: error: plan check failed, nothing moved: speed_40: speed ≤ base limit: "
                                        "0.400 m/s vs max 0.30 m/s"]
    assert "FAIL" in out and "limit checks" in out  # the plan and its checks were printed first
    assert not list(tmp_path.rglob("*.mcap"))
    assert Archive(tmp_path).sessions() == []  # no session was even created


def test_dry_run_prints_plan_duration_and_limits(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["run", "speed", "--participant", "P07", "--dry-run", "--root", str(tmp_path), "--set", "speeds_m_s=0,0.2"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "2 trial(s), 126 s of recording; nothing moved" in out and "63 s (3 s countdown + 60 s)" in out
    # Passing checks are one summary line naming each kind; only failures get rows.
    assert "limit checks: 11, all passed" in out and "failed limit checks" not in out
    for check in ("speed ≤ base limit", "travel within limits", "clearance to P07", "long enough to score"):
        assert check in out and f"speed_20: {check}" not in out
    assert not tmp_path.exists() or not list(tmp_path.iterdir())


@pytest.mark.skipif(os.environ.get("RIG_HARDWARE") == "1", reason="asserts that nothing is attached")
def test_without_sim_and_without_lab_devices_is_one_line_naming_each(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The lab path with nothing attached: one line naming each device and where it was looked for,
    and nothing created in the archive (no catalog, no session folder)."""
    profile = tmp_path / "rig.toml"
    profile.write_text('[lidar]\nserial = "f1230001"\n[radar]\nusb_serial = "X4-LAB-7"\n[robot_base]\nname = "lab-base-7"\n')
    monkeypatch.setenv("DBUS_SYSTEM_BUS_ADDRESS", "unix:path=/nonexistent/rig-test-no-system-bus")
    root = tmp_path / "archive"
    with pytest.raises(MissingDevice) as err:
        run_protocol("speed", "P07", sim=False, rig=profile, overrides=FAST, root=root, quiet=True)
    message = str(err.value)
    assert "\n" not in message
    assert "L515 #f1230001 not found among librealsense devices on USB" in message
    assert "X4M05 (USB id 303A:1001 serial X4-LAB-7) not found among serial ports" in message
    assert "robot base (name 'lab-base-7')" in message
    assert not root.exists()


# -- end to end on the simulated rig ------------------------------------------------------------
class AbortDuring:
    """Hooks that raise KeyboardInterrupt (as Ctrl-C does) ``after_s`` into the wait of trial ``name``."""

    def __init__(self, name: str, after_s: float) -> None:
        self.name, self.after_s = name, after_s
        self.trial: LiveTrial | None = None
        self.world = None
        """The simulated world the aborted trial ran in (it stays inspectable after the trial closed)."""

    def on_tick(self, trial: LiveTrial, waited_s: float) -> None:
        if trial.conditions.name == self.name and waited_s >= self.after_s:
            self.trial = trial
            self.world = trial.recording.device_set.world
            raise KeyboardInterrupt


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, AbortDuring]:
    """The speed protocol at 0 and 10 cm/s, Ctrl-C 4 s into the second trial."""
    root = tmp_path_factory.mktemp("archive")
    abort = AbortDuring("speed_10", after_s=4.0)
    with pytest.raises(KeyboardInterrupt):
        run_protocol("speed", "P07", sim=True, overrides=FAST, root=root, hooks=RunHooks(on_tick=abort.on_tick))
    (session,) = Archive(root).sessions()
    return root, session.id, abort


def _events(path: Path) -> list[str]:
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=recording.decoders())
        return [m.message for _s, _c, _m, m in reader.iter_decoded_messages(topics=["/rig/events"])]


def _scene_rate_bpm(path: Path) -> float:
    """The simulated person's mean breathing rate, from the scene a simulated recording carries."""
    (person,) = recording.read_info(path).metadata["scene"]["people"]
    return float(person["breathing"]["rate_bpm"])


def _assert_scored_sensibly(scores: dict, true_rate_bpm: float) -> None:
    (pair,) = scores["pairs"]
    assert scores["overlap_s"] >= 20.0
    # 20 s hold ~5 breaths whose lengths vary by 8 % each (drivers/sim/breathing.py): their rate is the
    # scene's mean ± ~4 % (1 sigma); seed 1's first trial measures 13.8 against 15. 20 % is ~5 sigma.
    assert abs(pair["uwb_rate_bpm"] - true_rate_bpm) < 0.2 * true_rate_bpm, (pair, true_rate_bpm)
    assert pair["rate_error_bpm"] < 2.0, pair
    assert abs(pair["lidar_rate_bpm"] - pair["uwb_rate_bpm"]) < 2.0, pair


def test_finished_trial_is_recorded_catalogued_and_scored(interrupted) -> None:
    root, session_id, _ = interrupted
    archive = Archive(root)
    session = archive.session(session_id)
    assert session.protocol == "speed" and session.participant == "P07"
    assert session.conditions["params"]["speeds_m_s"] == [0.0, 0.1]
    trial = archive.trial(f"{session_id}/speed_0")
    assert trial.status in RECORDED and trial.conditions["speed_m_s"] == 0.0 and trial.conditions["distance_m"] == 2.0
    path = archive.trial_path(trial)
    info = recording.read_info(path)
    assert info.metadata["outcome"]["status"] == "complete"
    assert info.topics["/lidar/depth"] > 100 and info.topics["/uwb/baseband"] > 300 and info.topics["/robot/telemetry"] > 100
    assert path.with_name("speed_0.score.json").exists()
    _assert_scored_sensibly(trial.scores, _scene_rate_bpm(path))
    # The pipeline outputs, written after scoring, lie on the recording's own timeline.
    outputs_path = path.with_name("speed_0.pipeline.mcap")
    counts = recording.read_info(outputs_path).topics
    assert counts[topics.pipeline_output(0, "translation")] > 100 and counts[topics.uwb_output(0, "respiration")] > 100
    with path.open("rb") as raw, outputs_path.open("rb") as derived:
        trial_stats = recording.read_summary(path, raw).statistics
        output_stats = recording.read_summary(outputs_path, derived).statistics
    assert trial_stats.message_start_time <= output_stats.message_start_time
    assert output_stats.message_end_time <= trial_stats.message_end_time
    assert archive.verify(session_id) == []


def test_ctrl_c_mid_trial_stops_the_base_and_keeps_a_readable_aborted_file(interrupted) -> None:
    root, session_id, abort = interrupted
    archive = Archive(root)
    trial = archive.trial(f"{session_id}/speed_10")
    assert trial.status == "aborted" and trial.scores is None
    path = archive.trial_path(trial)
    info = recording.read_info(path)  # a properly closed MCAP: summary, metadata
    assert info.metadata["outcome"]["status"] == "aborted" and info.metadata["outcome"]["reason"] == "Ctrl-C"
    assert info.metadata["recorder"]["stop_reason"] == "aborted: Ctrl-C"
    assert info.topics["/lidar/depth"] > 20
    assert "trial aborted: Ctrl-C" in _events(path)
    # The base had been moving (10 cm/s) and is at rest: the simulator's own physics and state …
    assert abort.world is not None
    firmware = abort.world.robot_base.firmware
    assert firmware.physics.at_rest and firmware.state == BaseState.IDLE
    # … and what the recording says: a STOP command, then telemetry at rest.
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=recording.decoders())
        commands = [m for _s, _c, _m, m in reader.iter_decoded_messages(topics=["/robot/command"])]
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=recording.decoders())
        telemetry = [m for _s, _c, _m, m in reader.iter_decoded_messages(topics=["/robot/telemetry"])]
    assert any(c["command"] == "move_by" for c in commands) and commands[-1]["command"] == "stop"
    assert max(abs(t["velocity_m_s"]) for t in telemetry) > 0.05
    assert telemetry[-1]["velocity_m_s"] == 0.0 and telemetry[-1]["state"] == "IDLE"


def test_resume_skips_the_finished_trial_and_retries_the_aborted_one(interrupted) -> None:
    root, session_id, _ = interrupted
    archive = Archive(root)
    before = archive.trial(f"{session_id}/speed_0")
    with pytest.raises(RigError, match="keeps its parameters"):
        run_protocol("speed", "P07", sim=True, overrides={"trial_s": "30"}, root=root, resume=session_id, quiet=True)
    result = run_protocol("speed", "P07", sim=True, overrides={}, root=root, resume=session_id)
    assert result.session_id == session_id
    assert [t.name for t in result.trials] == ["speed_0", "speed_10"]
    assert result.trials[0].status == "skipped" and result.trials[1].status in RECORDED
    trials = {t.name: t for t in archive.trials(session_id)}
    assert set(trials) == {"speed_0", "speed_10", "speed_10-2"}
    assert trials["speed_0"].sha256 == before.sha256 and trials["speed_0"].added_at == before.added_at
    assert trials["speed_10"].status == "aborted" and trials["speed_10-2"].status in RECORDED
    assert result.trials[1].path == archive.trial_path(trials["speed_10-2"])
    speed_10 = archive.trial_path(trials["speed_10-2"])
    _assert_scored_sensibly(trials["speed_10-2"].scores, _scene_rate_bpm(speed_10))
    assert trials["speed_10-2"].conditions["speed_m_s"] == 0.10


@pytest.mark.slow
def test_sigint_to_rig_run_aborts_the_trial_and_exits_130(tmp_path: Path) -> None:
    argv = [sys.executable, "-m", "rig.cli", "run", "speed", "--participant", "P07", "--sim", "--yes",
            "--root", str(tmp_path), "--set", "speeds_m_s=0.1", "--set", "trial_s=60"]
    proc = subprocess.Popen(argv, cwd=Path(__file__).parents[1], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    from rig.record.recover import scan

    deadline = time.monotonic() + 120  # an upper bound only: we wait for frames on disk and the base moving
    moving = False
    while not moving:
        assert proc.poll() is None and time.monotonic() < deadline, "the trial never got going"
        time.sleep(0.2)
        files = list(tmp_path.rglob("speed_10.mcap"))
        topics = scan(files[0]).topics if files else {}
        moving = bool(topics.get("/robot/command")) and topics.get("/lidar/depth", None) is not None \
            and topics["/lidar/depth"].count >= 60
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    (trial,) = Archive(tmp_path).trials()
    assert trial.status == "aborted"
    assert recording.read_info(Archive(tmp_path).trial_path(trial)).metadata["outcome"]["reason"] == "Ctrl-C"


@pytest.mark.slow
def test_segmentation_protocol_stores_table_one_scores(tmp_path: Path) -> None:
    from protocols.segmentation import segmentation_eval_available

    missing = segmentation_eval_available()
    if missing:
        pytest.skip(missing)
    result = run_protocol("segmentation", "P07", sim=True, root=tmp_path, quiet=True,
                          overrides={"distances_m": "2", "trial_s": "21", "countdown_s": "2", "eval_frames": "3"})
    (trial,) = result.trials
    assert trial.status in RECORDED, trial.error
    assert "segmentation" in trial.scores, trial.scores
    seg = trial.scores["segmentation"]
    assert seg["distance_m"] == 2.0 and seg["frames"] == 3
    for variant in ("raw", "clahe"):
        assert 0.0 <= seg[variant]["details_lost_pct"] <= 100.0
        assert seg[variant]["environment_pct"] >= 0.0
        assert isinstance(seg[variant]["rel_err_below_5pct"], bool)
    assert recording.read_info(trial.path).topics["/lidar/color"] > 50


# -- the lab path is the same code ---------------------------------------------------------------
def test_the_lab_device_set_over_simulator_places_records_what_sim_records(interrupted, tmp_path: Path) -> None:
    """The lab device set, from a rig profile read from TOML, over places that hold the simulators
    (a librealsense context with the software device, a port list with the emulator's pty, a bleak
    backend on the bumble air) runs the speed protocol end to end: the same files, the same catalog
    rows and the same scores as ``--sim`` (whose session the ``interrupted`` fixture recorded)."""
    import contextlib
    import dataclasses

    from rig.device_set import LabDeviceSet
    from rig.profile import load_profile, render_profile
    from rig.sim_device_set import SimulatedWorld, default_conditions

    sim_root, sim_session, _ = interrupted
    profile_path = tmp_path / "rig.toml"
    profile_path.write_text(render_profile(dataclasses.replace(builtin_profile("sim"), name="lab-under-test")))
    profile = load_profile(profile_path)

    @contextlib.asynccontextmanager
    async def simulator_places():
        async with SimulatedWorld.running(profile, default_conditions(2.0, "P07"), seed=1) as world:
            yield world.places()

    root = tmp_path / "archive"
    result = run_protocol("speed", "P07", device_set=LabDeviceSet(profile, places=simulator_places),
                          overrides={**FAST, "speeds_m_s": "0"}, root=root, quiet=True)
    lab_archive, sim_archive = Archive(root), Archive(sim_root)
    (lab,) = lab_archive.trials(result.session_id)
    sim = sim_archive.trial(f"{sim_session}/speed_0")
    assert lab.name == sim.name == "speed_0" and lab.status in RECORDED and sim.status in RECORDED
    assert {k: v for k, v in lab.conditions.items() if k != "session"} == \
        {k: v for k, v in sim.conditions.items() if k != "session"}
    assert lab.devices == sim.devices
    lab_info = recording.read_info(lab_archive.trial_path(lab))
    sim_info = recording.read_info(sim_archive.trial_path(sim))
    # Only a simulator knows the truth: its true capture times and breathing are the sole extra topics.
    assert set(lab_info.topics) == set(sim_info.topics) - {topics.SIM_CAPTURE, topics.TRUTH}
    assert set(lab_info.metadata) == set(sim_info.metadata) - {"scene"}  # only a simulator knows the scene
    assert (lab_info.metadata["trial"]["source"], sim_info.metadata["trial"]["source"]) == ("lab", "simulator")
    for device in ("l515", "x4m05", "robot_base"):
        assert set(lab_info.metadata["devices"][device]) == set(sim_info.metadata["devices"][device])
    assert lab_info.metadata["devices"]["robot_base"]["transport"] == sim_info.metadata["devices"]["robot_base"]["transport"]
    assert lab_info.metadata["rig"]["name"] == "lab-under-test" and sim_info.metadata["rig"]["name"] == "sim"
    assert lab_info.metadata["rig"]["geometry"] == sim_info.metadata["rig"]["geometry"]
    # The same scene (seed 1, the trial's people) behind both: the same reference, and the LiDAR agrees with it.
    _assert_scored_sensibly(lab.scores, _scene_rate_bpm(sim_archive.trial_path(sim)))
    lab_pair, sim_pair = lab.scores["pairs"][0], sim.scores["pairs"][0]
    assert abs(lab_pair["uwb_rate_bpm"] - sim_pair["uwb_rate_bpm"]) < 0.3, (lab_pair, sim_pair)
    assert abs(lab_pair["lidar_rate_bpm"] - sim_pair["lidar_rate_bpm"]) < 1.0, (lab_pair, sim_pair)
    assert lab_archive.verify(result.session_id) == []


def test_a_device_lost_mid_trial_aborts_it_base_stopped_file_readable_reason_catalogued(tmp_path: Path) -> None:
    """The L515 unplugged 3 s into a moving trial: the session ends with one line, the base is at rest,
    the file is closed and readable, and the catalog marks the trial aborted with the reason."""
    lost: dict[str, object] = {}

    def unplug(trial: LiveTrial, waited_s: float) -> None:
        if waited_s >= 3.0 and "world" not in lost:
            lost["world"] = trial.recording.device_set.world
            lost["world"].l515.unplug()

    with pytest.raises(RigError, match="speed_10: l515 lost") as err:
        run_protocol("speed", "P07", sim=True, overrides={**FAST, "speeds_m_s": "0.1"}, root=tmp_path, quiet=True,
                     hooks=RunHooks(on_tick=unplug))
    assert "\n" not in str(err.value)
    (trial,) = Archive(tmp_path).trials()
    assert trial.status == "aborted" and "l515 lost" in trial.reason, trial
    info = recording.read_info(Archive(tmp_path).trial_path(trial))
    assert info.metadata["outcome"]["status"] == "aborted" and "l515 lost" in info.metadata["outcome"]["reason"]
    firmware = lost["world"].robot_base.firmware
    assert firmware.physics.at_rest and firmware.state == BaseState.IDLE
    assert any(e.startswith("trial aborted: trial speed_10: l515 lost") for e in _events(Archive(tmp_path).trial_path(trial)))


def test_kill_9_mid_trial_shows_interrupted_and_resume_recovers_it_then_retries(tmp_path: Path) -> None:
    """kill -9 of ``rig run`` mid-trial: the catalog says the trial is interrupted (not complete, not
    missing), verify fails on it, and --resume rebuilds the file (the killed one is kept) and records
    the trial again."""
    from rig.record.recover import scan

    argv = [sys.executable, "-m", "rig.cli", "run", "speed", "--participant", "P07", "--sim", "--yes",
            "--root", str(tmp_path), *[f"--set={k}={v}" for k, v in {**FAST, "speeds_m_s": "0"}.items()]]
    proc = subprocess.Popen(argv, cwd=Path(__file__).parents[1], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 120  # an upper bound only: we wait for frames on disk, not for a time
        frames = 0
        while frames < 20:
            assert proc.poll() is None and time.monotonic() < deadline, "no depth frames on disk"
            files = list(tmp_path.rglob("speed_0.mcap"))
            frames = scan(files[0]).topics.get("/lidar/depth").count if files and scan(files[0]).topics.get("/lidar/depth") else 0
            time.sleep(0.2)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    archive = Archive(tmp_path)
    (session,) = archive.sessions()
    (trial,) = archive.trials(session.id)
    assert trial.status == "recording"  # its writer is gone: verify calls it interrupted
    assert [p.kind for p in archive.verify(session.id)] == ["interrupted"]
    killed = archive.trial_path(trial).read_bytes()
    result = run_protocol("speed", "P07", sim=True, overrides={}, root=tmp_path, resume=session.id, quiet=True)
    trials = {t.name: t for t in Archive(tmp_path).trials(session.id)}
    assert set(trials) == {"speed_0", "speed_0-2"}
    recovered = trials["speed_0"]
    assert recovered.status == "recovered" and recovered.original.endswith("speed_0.mcap")
    assert recovered.path.endswith("speed_0.recovered.mcap") and "interrupted" in recovered.reason
    assert (tmp_path / recovered.original).read_bytes() == killed  # nothing recorded is lost or rewritten
    assert recording.read_info(tmp_path / recovered.path).topics["/lidar/depth"] >= 20
    assert trials["speed_0-2"].status in RECORDED and [t.status for t in result.trials] in (["complete"], ["degraded"])
    assert Archive(tmp_path).verify(session.id) == []

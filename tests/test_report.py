"""`rig report`: simulated sessions (a speed session with UWB, one trial without, one aborted; a distance
session) → one self-contained HTML page, its PNGs, CSVs and a strict JSON."""

import base64
import contextlib
import csv
import dataclasses
import io
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.analyze import PipelineConfig
from rig import recording
from rig.archive import Archive, Trial
from rig.cli import build_parser, main
from rig.report import series as report_series
from rig.report import trials as report_trials
from rig.report.references import read_odometry, read_truth
from rig.score import ScoreConfig, add_simulated_uwb, score_recording
from rig.score.metrics import block_rates
from rig.simulate import SimulatedTrial, simulate_to_mcap

START_NS = 1_700_000_000_000_000_000
WINDOW = ["--window", "10", "--hop", "2"]
"""22 s trials: 10 s rate windows give several windowed pairs per trial, two non-overlapping ones for Bland–Altman."""
PER_TRIAL = ("respiration", "translations")


def _trial(folder: Path, name: str, speed: float, distance: float, rate_bpm: float, seed: int) -> Path:
    """22 s at 4 Hz (the L515 runs at 30; the pipeline does not need more here)."""
    trial = SimulatedTrial(speed_m_s=speed, distance_m=distance, duration_s=22.0, rate_hz=4.0, seed=seed,
                           rate_bpm=rate_bpm)
    return simulate_to_mcap(trial, folder / f"{name}_lidar.mcap", start_ns=START_NS, show_progress=False)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A speed session at 2 m (speed_10 scored, speed_5 not, lidar_only without UWB, aborted) and a distance
    session at 10 cm/s (2 m and 2.5 m)."""
    folder = tmp_path_factory.mktemp("report")
    ten_lidar = _trial(folder, "ten", 0.1, 2.0, 15.0, 3)
    five = add_simulated_uwb(_trial(folder, "five", 0.05, 2.0, 18.0, 4), folder / "five.mcap")
    ten = add_simulated_uwb(ten_lidar, folder / "ten.mcap")
    far = add_simulated_uwb(_trial(folder, "far", 0.1, 2.5, 13.0, 5), folder / "far.mcap")
    root = folder / "rec"
    with Archive(root) as arch:
        s = arch.create_session("P05", "speed", devices=["l515", "x4m05", "robot_base"], date="2025-05-06",
                                conditions={"participants": ["P05"], "params": {"trial_s": 22.0, "span_m": 0.5}})
        scored = arch.add_trial(s.id, ten, name="speed_10")
        arch.add_trial(s.id, five, name="speed_5")
        arch.add_trial(s.id, ten_lidar, name="lidar_only")
        arch.add_trial(s.id, five, name="aborted", status="aborted")
        scored_path = arch.trial_path(scored)
        d = arch.create_session("P05", "distance", devices=["l515", "x4m05", "robot_base"], date="2025-05-07")
        arch.add_trial(d.id, ten, name="distance_2")
        arch.add_trial(d.id, far, name="distance_2.5")
    assert main(["score", str(scored_path), "--json", "--truth-masks", "--root", str(root), *WINDOW]) == 0
    return root, s.id, d.id


def _report(root: Path, session_id: str, out: Path, *extra: str) -> str:
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["report", session_id, "--root", str(root), "-o", str(out), "--truth-masks", *WINDOW, *extra]) == 0
    return printed.getvalue()


@pytest.fixture(scope="module")
def built(session):
    root, session_id, _ = session
    out = root.parent / "out"
    return root, session_id, out, _report(root, session_id, out)


def _strict(text: str):
    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")

    return json.loads(text, parse_constant=refuse)


def _pngs(out: Path) -> set[str]:
    return {p.name for p in out.glob("*.png")}


def test_a_speed_session_gets_error_vs_speed_and_no_distance_or_participant_figure(built):
    _, session_id, out, printed = built
    page = out / "index.html"
    assert printed.strip().splitlines()[-1] == str(page)  # the path comes last
    expected = {f"{kind}_{trial}.png" for kind in PER_TRIAL for trial in ("speed_5", "speed_10", "lidar_only")}
    assert _pngs(out) == expected | {"error_vs_speed.png", "bland_altman.png"}
    assert {"index.html", "plotted.csv", "trials.csv", "report.json"} <= {p.name for p in out.iterdir()}
    for name in _pngs(out):
        with Image.open(out / name) as image:
            assert image.format == "PNG"
            width, height = image.size
            image.verify()
        assert 600 <= width <= 2000 and 300 <= height <= 3000, (name, image.size)
    text = page.read_text()
    assert "P05" in text and "2025-05-06" in text and session_id in text and "robot_base" in text
    assert "Table I" not in text  # no trial has segmentation scores yet
    data = _strict((out / "report.json").read_text())
    assert data["pooled"]["varied_conditions"] == {"speed_m_s": [0.05, 0.1]}
    assert data["pooled"]["people"] == []  # one participant: no per-participant axis


def test_a_distance_session_gets_error_vs_distance_and_no_speed_figure(session):
    root, _, distance_id = session
    out = root.parent / "out-distance"
    _report(root, distance_id, out)
    figures = _pngs(out)
    assert "error_vs_distance.png" in figures and "error_vs_speed.png" not in figures
    data = _strict((out / "report.json").read_text())
    xs = {x for s in data["plotted"] if s["figure"] == "error_vs_distance" for x in s["x"]}
    assert xs == {2.0, 2.5}


def test_the_page_is_self_contained(built):
    """Mailed alone, the page must show everything: every image inline, no link to another file."""
    _, _, out, _ = built
    text = (out / "index.html").read_text()
    sources = re.findall(r'\bsrc="([^"]*)"', text)
    links = re.findall(r'\bhref="([^"]*)"', text)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    assert all(h.startswith("#") for h in links), links
    assert "<link" not in text and "url(" not in text and "<script" not in text
    embedded = [base64.b64decode(s.split(",", 1)[1]) for s in sources]
    assert sorted(embedded) == sorted((out / name).read_bytes() for name in _pngs(out))


def test_trials_are_in_natural_order(built):
    root, session_id, out, _ = built
    with Archive(root) as arch:
        catalogued = [t.name for t in arch.trials(session_id)]
    assert catalogued.index("speed_5") < catalogued.index("speed_10")  # the catalog lists them naturally too
    table = (out / "index.html").read_text().split('id="trials"')[1].split("</table>")[0]
    names = re.findall(r'<tr class="[^"]*"><td class="text">([^<]+)</td>', table)
    assert names == ["aborted", "lidar_only", "speed_5", "speed_10"]
    assert sorted(["speed_10", "speed_5", "s2", "s10", "s1"], key=report_trials.natural_key) == [
        "s1", "s2", "s10", "speed_5", "speed_10"]


def test_conditions_are_a_table_and_every_metric_is_defined(built):
    _, _, out, _ = built
    text = (out / "index.html").read_text()
    assert '{"participants"' not in text and "'params'" not in text  # no raw JSON or Python reprs
    assert "params: trial (s)" in text and "params: span (m)" in text
    definitions = text.split('id="definitions"')[1]
    for term in ("Rate error (bpm)", "Relative error (%)", "Waveform r, lag (s)", "Bland–Altman", "ICP only",
                 "Direct RoI depth", "Status"):
        assert term in definitions, term
    assert "sliding 10 s windows with a 2 s hop" in definitions  # the windows actually used
    assert "non-overlapping 10 s windows" in definitions


def test_lidar_only_and_aborted_trials_are_listed_with_why(built):
    _, _, out, _ = built
    table = (out / "index.html").read_text().split('id="trials"')[1].split("</table>")[0]
    rows = {re.search(r'<td class="text">([^<]+)</td>', r).group(1): r for r in re.findall(r"<tr class.*?</tr>", table)}
    assert "left out of the plots" in rows["aborted"] and ">aborted<" in rows["aborted"]
    assert "no UWB frames" in rows["lidar_only"] and ">complete<" in rows["lidar_only"]


def test_json_is_strict_and_the_csvs_hold_the_same_numbers(built):
    _, _, out, _ = built
    data = _strict((out / "report.json").read_text())
    assert set(data["files"]) == {p.name for p in out.iterdir() if p.is_file()}
    with open(out / "plotted.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    points = [(s["figure"], s["panel"], s["series"], k, x, y) for s in data["plotted"]
              for k, (x, y) in enumerate(zip(s["x"], s["y"]))]
    assert len(rows) == len(points) > 100
    for row, (figure, panel, series, k, x, y) in zip(rows, points):
        assert (row["figure"], row["panel"], row["series"], int(row["index"])) == (figure, panel, series, k)
        assert (float(row["y"]) if row["y"] else None) == y
        assert (row["x"] if isinstance(x, str) else float(row["x"]) if row["x"] else None) == x
    assert {s["figure"] for s in data["plotted"]} == {Path(n).stem for n in _pngs(out)}
    with open(out / "trials.csv", newline="") as f:
        trial_rows = list(csv.DictReader(f))
    assert len(trial_rows) == len(data["rates"])
    for row, rate in zip(trial_rows, data["rates"]):
        assert row["trial"] == rate["trial"] and row["method"] == (rate["method"] or "")
        for key in ("rate_bpm", "rate_error_bpm", "lag_s"):
            assert (float(row[key]) if row[key] else None) == rate[key], key


def test_micp_beats_the_baselines_and_is_drawn_in_mm_with_the_truth(built):
    """The paper's point, on a moving simulated trial: MICP follows UWB, ICP alone does not."""
    _, _, out, _ = built
    data = _strict((out / "report.json").read_text())
    rates = {(r["trial"], r["method"]): r for r in data["rates"] if r["method"]}
    for trial in ("speed_5", "speed_10"):
        micp, icp = rates[(trial, "micp")], rates[(trial, "icp_only")]
        assert micp["rate_error_bpm"] < 1.5 < icp["rate_error_bpm"], trial
        assert abs(micp["truth_rate_bpm"] - micp["uwb_rate_bpm"]) < 1.5
        # the LiDAR–UWB lag splits into each sensor's lag against the true chest motion
        assert micp["lag_s"] == pytest.approx(micp["lidar_lag_vs_truth_s"] - micp["uwb_lag_vs_truth_s"], abs=0.05)
    series = {s["series"]: s for s in data["plotted"]
              if s["figure"] == "respiration_speed_10" and s["panel"] == "target 0: MICP"}
    assert {"MICP", "UWB chest displacement"} <= set(series)
    assert any(name.startswith("simulator truth") for name in series)
    assert all(s["y_unit"] == "mm" for s in series.values())
    micp = np.array(series["MICP"]["y"], float)
    uwb = np.array(series["UWB chest displacement"]["y"], float)
    assert 0.05 < np.ptp(micp) < 20 and 0.5 < np.ptp(uwb) < 30  # millimetres, not z-scores


def test_translations_come_with_the_odometry_and_the_difference_on_its_own_panel(built):
    _, _, out, _ = built
    data = _strict((out / "report.json").read_text())
    figure = [s for s in data["plotted"] if s["figure"] == "translations_speed_10"]
    top = {s["series"]: s for s in figure if s["panel"].endswith("translations along the optical axis")}
    odometry = next(s for name, s in top.items() if name.startswith("base odometry"))
    assert np.ptp(odometry["y"]) > 300  # 50 cm of travel, in mm
    icp = np.interp(odometry["x"], top["ICP oo'·z"]["x"], top["ICP oo'·z"]["y"])
    assert np.corrcoef(icp, odometry["y"])[0, 1] > 0.95  # same sign convention as the registration
    difference = next(s for s in figure if s["panel"] == "target 0: ICP − MICP" and s["series"] == "band-passed y(t)")
    assert np.ptp(difference["y"]) < 0.1 * np.ptp(odometry["y"])  # its own, much smaller scale
    trial = next(t for t in data["trials"] if t["trial"] == "speed_10")
    assert abs(trial["odometry_later_than_depth_s"]) < 0.01  # the simulator stamps pose and depth alike


def _degrade(trial: Trial) -> Trial:
    """The trial as the quality gates catalogue one whose depth stream came in at half rate."""
    from rig.quality import StreamQuality, TrialQuality

    reason = "depth 14.2 Hz of 30 Hz nominal (47 %)"
    depth = StreamQuality("depth", "/lidar/depth", 30.0, delivered=356, window_s=25.0, drops={"driver queue": 317})
    quality = {**TrialQuality(streams=[depth]).to_json(), "status": "degraded", "reasons": [reason]}
    return dataclasses.replace(trial, status="degraded", reason=reason, quality=quality)


def test_a_degraded_trial_is_marked_and_left_out_of_pooled_numbers_unless_asked(built, monkeypatch):
    root, session_id, out, _ = built
    listed = Archive.trials

    def trials(self, *args, **kwargs):
        return [_degrade(t) if t.name == "speed_5" else t for t in listed(self, *args, **kwargs)]

    monkeypatch.setattr(Archive, "trials", trials)
    results = {}
    for flag in ((), ("--include-degraded",)):
        folder = root.parent / f"out-degraded{len(flag)}"
        shutil.copytree(out / "cache", folder / "cache")  # the same recordings: reuse the series
        _report(root, session_id, folder, *flag)
        results[bool(flag)] = (folder, _strict((folder / "report.json").read_text()))
    folder, excluded = results[False]
    _, included = results[True]
    assert excluded["pooled"]["counted"] == ["speed_10"] and "speed_5" in excluded["pooled"]["left_out"]
    assert included["pooled"]["counted"] == ["speed_5", "speed_10"]
    assert excluded["pooled"]["methods"]["micp"]["pairs"] == 1 and included["pooled"]["methods"]["micp"]["pairs"] == 2
    assert excluded["pooled"]["bland_altman"]["trials"] == ["speed_10"]
    assert included["pooled"]["bland_altman"]["windows"] > excluded["pooled"]["bland_altman"]["windows"]
    ba = [s for s in excluded["plotted"] if s["figure"] == "bland_altman" and s["series"] == "speed_5"]
    assert ba == []  # not drawn in the pooled figure either
    assert "error_vs_speed" not in {s["figure"] for s in excluded["plotted"]}  # one speed left: no speed axis
    assert "respiration_speed_5" in {s["figure"] for s in excluded["plotted"]}  # its own figures stay
    text = (folder / "index.html").read_text()
    row = re.search(r'<tr class="degraded"><td class="text">speed_5</td>.*?</tr>', text).group(0)
    assert "DEGRADED" in row and "depth 14.2 Hz of 30 Hz nominal" in row and "depth 14.2/30 Hz (317 dropped)" in row
    trial = next(t for t in excluded["trials"] if t["trial"] == "speed_5")
    assert trial["status"] == "degraded" and not trial["pooled"]
    assert trial["quality"]["streams"][0]["drops"] == {"driver queue": 317}


def test_computed_scores_agree_with_rig_score(built):
    """speed_5 was never scored: the report's own chain must give what `rig score` gives."""
    root, session_id, out, _ = built
    with Archive(root) as arch:
        five = next(t for t in arch.trials(session_id) if t.name == "speed_5")
        path = arch.trial_path(five)
    config = ScoreConfig(pipeline=PipelineConfig(truth_masks=True), window_s=10.0, hop_s=2.0)
    expected = score_recording(path, config).to_json()["pairs"][0]
    cached = report_series.load_series(out / "cache" / "speed_5.npz", report_series.cache_key(five.sha256, config))
    assert cached is not None and len(cached.pairs) == 1
    got = cached.pairs[0].metrics
    for key in ("lidar_rate_bpm", "uwb_rate_bpm", "rate_error_bpm", "waveform_r", "lag_s", "windows"):
        assert got[key] == pytest.approx(expected[key], abs=1e-3), key
    blocks = cached.pairs[0].blocks
    assert len(blocks["lidar_bpm"]) == 2 and blocks["end_s"][0] <= blocks["start_s"][1] + 1e-9  # 2 × 10 s, apart


def test_block_rates_use_whole_non_overlapping_windows():
    fs = 10.0
    t = np.arange(0, 65, 1 / fs)
    lidar, uwb = np.sin(2 * np.pi * 0.2 * t), np.sin(2 * np.pi * 0.25 * t)
    blocks = block_rates(t, lidar, uwb, fs, 20.0)
    assert len(blocks["start_s"]) == 3  # 65 s: three whole 20 s windows, the 5 s remainder dropped
    assert np.allclose(np.diff(blocks["start_s"]), 20.0)
    assert all(end <= start + 1e-9 for end, start in zip(blocks["end_s"][:-1], blocks["start_s"][1:]))
    assert np.allclose(blocks["lidar_bpm"], 12.0, atol=0.5) and np.allclose(blocks["uwb_bpm"], 15.0, atol=0.5)


def test_odometry_and_truth_readers_handle_absence(tmp_path):
    path = tmp_path / "pose_only.mcap"
    pose = np.eye(4)
    with recording.RecordingWriter(path) as writer:
        for k in range(5):
            pose[2, 3] = -0.01 * k
            writer.write_pose(pose, START_NS + k * 100_000_000)
    assert read_truth(path, START_NS) is None
    odometry = read_odometry(path, START_NS, np.eye(4))
    assert odometry.source == "/tf" and np.allclose(odometry.z_m, -0.01 * np.arange(5))
    assert np.allclose(odometry.t_s, 0.1 * np.arange(5))


SEGMENTATION = {
    "speed_10": {"distance_m": 2, "raw": {"details_lost_pct": 7.684, "environment_pct": 8.53, "rel_err_below_5pct": True},
                 "clahe": {"details_lost_pct": 13.739, "environment_pct": 5.281, "rel_err_below_5pct": True}},
    "speed_5": {"distance_m": 3, "raw": {"details_lost_pct": 18.878, "environment_pct": 19.296, "rel_err_below_5pct": False},
                "clahe": {"details_lost_pct": 11.548, "environment_pct": 7.94, "rel_err_below_5pct": True}},
}


def _set_segmentation(root, session_id, values):
    with Archive(root) as arch:
        for trial in arch.trials(session_id):
            if trial.name in values:
                arch.set_scores(trial.id, {**(trial.scores or {}), "segmentation": values[trial.name]})


def _clear_segmentation(root, session_id):
    with Archive(root) as arch:
        for trial in arch.trials(session_id):
            if trial.scores and "segmentation" in trial.scores:
                arch.set_scores(trial.id, {k: v for k, v in trial.scores.items() if k != "segmentation"})


def test_table_i_appears_with_segmentation_scores_and_the_second_report_uses_the_cache(built, monkeypatch):
    root, session_id, out, _ = built
    _set_segmentation(root, session_id, SEGMENTATION)

    def must_not_run(*_args, **_kwargs):
        raise AssertionError("the cached series should have been reused")

    monkeypatch.setattr(report_series, "compute_series", must_not_run)
    try:
        _report(root, session_id, out)
        text = (out / "index.html").read_text()
        assert "Table I" in text and (out / "table1_segmentation.png").is_file()
        table = text[text.index("Table I"):]
        rows = re.findall(r"<tr><td>(.*?)</td></tr>", table)
        assert [r.split("</td><td>") for r in rows] == [
            ["2", "7.684", "13.739", "8.530", "5.281", "✓", "✓"],
            ["3", "18.878", "11.548", "19.296", "7.940", "✗", "✓"],
        ]
        with Image.open(out / "table1_segmentation.png") as image:
            assert image.size[0] >= 600 and image.size[1] >= 150
        # A report that no longer draws a figure removes its own old PNG, and nothing else.
        _clear_segmentation(root, session_id)
        (out / "notes.png").write_bytes(b"someone else's file")
        _report(root, session_id, out)
        assert not (out / "table1_segmentation.png").exists() and "Table I" not in (out / "index.html").read_text()
        assert (out / "notes.png").read_bytes() == b"someone else's file"
    finally:
        _clear_segmentation(root, session_id)
        (out / "notes.png").unlink(missing_ok=True)


def test_bad_segmentation_scores_are_named_in_one_line(built, capsys):
    root, session_id, out, _ = built
    bad = {"speed_10": {**SEGMENTATION["speed_10"],
                        "clahe": {**SEGMENTATION["speed_10"]["clahe"], "environment_pct": "lots"}}}
    _set_segmentation(root, session_id, bad)
    try:
        assert main(["report", session_id, "--root", str(root), "-o", str(out), "--truth-masks", *WINDOW]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "scores.segmentation.clahe.environment_pct is 'lots'" in err
        assert "speed_10" in err
    finally:
        _clear_segmentation(root, session_id)


def test_files_an_earlier_report_did_not_write_are_replaced_only_with_force(built, capsys):
    root, session_id, out, _ = built
    folder = root.parent / "out-foreign"
    shutil.copytree(out / "cache", folder / "cache")
    (folder / "plotted.csv").write_text("someone's own table\n")
    assert main(["report", session_id, "--root", str(root), "-o", str(folder), "--truth-masks", *WINDOW]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "plotted.csv: exists and is not from an earlier report" in err and "--force" in err
    assert (folder / "plotted.csv").read_text() == "someone's own table\n" and not (folder / "index.html").exists()
    assert not [p for p in folder.iterdir() if ".partial" in p.name]
    _report(root, session_id, folder, "--force")
    assert (folder / "plotted.csv").read_text().startswith("figure,")


def test_a_missing_session_or_archive_is_one_line(session, tmp_path, capsys):
    root, _, _ = session
    assert main(["report", "2025-01-01_P99_seated_1", "--root", str(root)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'2025-01-01_P99_seated_1' is not in the catalog" in err
    assert main(["report", "any", "--root", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no archive catalog" in err
    assert not (tmp_path / "nowhere").exists()  # a report does not create archives


def test_a_stale_or_damaged_cache_is_recomputed(tmp_path):
    series = report_series.TrialSeries([], [], "no UWB frames")
    path = tmp_path / "t.npz"
    report_series.save_series(path, "key-a", series)
    assert report_series.load_series(path, "key-a").uwb_problem == "no UWB frames"
    assert report_series.load_series(path, "key-b") is None
    path.write_bytes(b"not a zip")
    assert report_series.load_series(path, "key-a") is None


def test_help_promises_no_figure_a_session_may_lack():
    parser = build_parser(["report"])
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    text = sub.choices["report"].format_help()
    assert "Fig." not in text and "--include-degraded" in text and "--force" in text
    assert "only what its trials' conditions make meaningful" in " ".join(text.split())

"""`rig report`: a simulated session (two speeds with UWB, one without, one aborted) → HTML and PNGs."""

import contextlib
import io
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.analyze import PipelineConfig
from rig.report import figures as report_figures
from rig.report import series as report_series
from rig.report import trials as report_trials
from rig.archive import Archive
from rig.cli import main
from rig.score import ScoreConfig, add_simulated_uwb, score_recording
from rig.simulate import SimulatedTrial, simulate_to_mcap

START_NS = 1_700_000_000_000_000_000
WINDOW = ["--window", "10", "--hop", "2"]
"""22 s trials: 10 s rate windows give several windowed pairs per trial for Bland–Altman."""


def _trial(folder: Path, name: str, speed: float, distance: float, rate_bpm: float, seed: int) -> Path:
    """22 s at 4 Hz (the L515 runs at 30; the pipeline does not need more here)."""
    trial = SimulatedTrial(speed_m_s=speed, distance_m=distance, duration_s=22.0, rate_hz=4.0, seed=seed,
                           rate_bpm=rate_bpm)
    return simulate_to_mcap(trial, folder / f"{name}_lidar.mcap", start_ns=START_NS, show_progress=False)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Root, session id, and the trials: fast (scored), slow (not scored), lidar_only (no UWB), aborted."""
    folder = tmp_path_factory.mktemp("report")
    fast_lidar = _trial(folder, "fast", 0.2, 2.0, 15.0, 3)
    slow_lidar = _trial(folder, "slow", 0.1, 2.5, 18.0, 4)
    fast = add_simulated_uwb(fast_lidar, folder / "fast.mcap")
    slow = add_simulated_uwb(slow_lidar, folder / "slow.mcap")
    root = folder / "rec"
    with Archive(root) as arch:
        s = arch.create_session("P05", "seated", devices=["l515", "x4m05", "robot_base"], date="2025-05-06")
        scored = arch.add_trial(s.id, fast)
        arch.add_trial(s.id, slow)
        arch.add_trial(s.id, fast_lidar, name="lidar_only")
        arch.add_trial(s.id, slow, name="aborted", status="aborted")
        scored_path = arch.trial_path(scored)
    assert main(["score", str(scored_path), "--json", "--truth-masks", "--root", str(root), *WINDOW]) == 0
    return root, s.id


@pytest.fixture(scope="module")
def built(session):
    root, session_id = session
    out = root.parent / "out"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["report", session_id, "--root", str(root), "-o", str(out), "--truth-masks", *WINDOW]) == 0
    return root, session_id, out, printed.getvalue()


def _linked_pngs(page: Path) -> set[str]:
    return set(re.findall(r'href="([^"]+\.png)"', page.read_text()))


def test_report_writes_the_page_and_every_figure(built):
    _, session_id, out, printed = built
    page = out / "index.html"
    assert printed.strip().splitlines()[-1] == str(page)  # the path comes last
    written = {p.name for p in out.glob("*.png")}
    assert written == {"waveform_fast.png", "waveform_slow.png", "translations_fast.png", "translations_slow.png",
                       "translations_lidar_only.png", "fig10_error_by_participant.png",
                       "fig11_error_vs_distance_speed.png", "bland_altman.png"}
    assert _linked_pngs(page) == written
    text = page.read_text()
    assert "P05" in text and "seated" in text and "2025-05-06" in text and session_id in text
    assert "robot_base" in text and "lidar-rig" in text
    assert "Table I" not in text  # no trial has segmentation scores yet
    for name in written:
        with Image.open(out / name) as image:
            assert image.format == "PNG"
            width, height = image.size
            image.verify()
        assert 600 <= width <= 2000 and 300 <= height <= 2000, (name, image.size)


def test_summary_lists_every_trial_with_status_and_why_it_is_left_out(built):
    _, _, out, _ = built
    rows = {re.search(r'<td class="text">([^<]+)</td>', r).group(1): r
            for r in re.findall(r"<tr><td.*?</tr>", (out / "index.html").read_text())}
    assert set(rows) == {"fast", "slow", "lidar_only", "aborted"}
    assert ">aborted<" in rows["aborted"] and "left out of the plots" in rows["aborted"]
    assert "no UWB frames" in rows["lidar_only"] and ">complete<" in rows["lidar_only"]
    assert ">catalog<" in rows["fast"] and ">computed<" in rows["slow"]
    assert "20 cm/s, 2 m, l515" in rows["fast"] and "10 cm/s, 2.5 m, l515" in rows["slow"]


def test_computed_scores_agree_with_rig_score(built):
    """The slow trial was never scored: the report's own chain must give what `rig score` gives."""
    root, session_id, out, _ = built
    with Archive(root) as arch:
        slow = next(t for t in arch.trials(session_id) if t.name == "slow")
        path = arch.trial_path(slow)
    config = ScoreConfig(pipeline=PipelineConfig(truth_masks=True), window_s=10.0, hop_s=2.0)
    expected = score_recording(path, config).to_json()["pairs"][0]
    cached = report_series.load_series(out / "cache" / "slow.npz", report_series.cache_key(slow.sha256, config))
    assert cached is not None and len(cached.pairs) == 1
    got = cached.pairs[0].metrics
    for key in ("lidar_rate_bpm", "uwb_rate_bpm", "rate_error_bpm", "waveform_r", "lag_s", "windows"):
        assert got[key] == pytest.approx(expected[key], abs=1e-3), key
    assert got["rate_error_bpm"] < 1.5  # the simulated person's LiDAR and UWB rates agree
    # Fig. 11's inputs: the trials' speeds and distances from their recorded conditions
    entries = {e.trial.name: e for e in _entries(root, session_id, out, config)}
    assert (entries["fast"].speed_m_s, entries["fast"].distance_m) == (0.2, 2.0)
    assert (entries["slow"].speed_m_s, entries["slow"].distance_m) == (0.1, 2.5)
    points = report_figures.bland_altman_points(list(entries.values()))
    assert sorted(label for label, _, _ in points) == ["fast", "slow"]
    assert all(lidar.size >= 3 and np.all(np.abs(lidar - uwb) < 3) for _, lidar, uwb in points)


def _entries(root, session_id, out, config):
    with Archive(root) as arch:
        s = arch.session(session_id)
        return [report_trials.collect_trial(arch, s, t, config, out / "cache", False) for t in arch.trials(s.id)]


SEGMENTATION = {
    "fast": {"distance_m": 2, "raw": {"details_lost_pct": 7.684, "environment_pct": 8.53, "rel_err_below_5pct": True},
             "clahe": {"details_lost_pct": 13.739, "environment_pct": 5.281, "rel_err_below_5pct": True}},
    "slow": {"distance_m": 3, "raw": {"details_lost_pct": 18.878, "environment_pct": 19.296, "rel_err_below_5pct": False},
             "clahe": {"details_lost_pct": 11.548, "environment_pct": 7.94, "rel_err_below_5pct": True}},
}


def _set_segmentation(root, session_id, values):
    with Archive(root) as arch:
        for trial in arch.trials(session_id):
            if trial.name in values:
                arch.set_scores(trial.id, {**(trial.scores or {}), "segmentation": values[trial.name]})


def test_table_i_appears_with_segmentation_scores_and_the_second_report_uses_the_cache(built, monkeypatch, capsys):
    root, session_id, out, _ = built
    _set_segmentation(root, session_id, SEGMENTATION)

    def must_not_run(*_args, **_kwargs):
        raise AssertionError("the cached series should have been reused")

    monkeypatch.setattr(report_series, "compute_series", must_not_run)
    assert main(["report", session_id, "--root", str(root), "-o", str(out), "--truth-masks", *WINDOW]) == 0
    capsys.readouterr()
    text = (out / "index.html").read_text()
    assert "Table I" in text and "table1_segmentation.png" in _linked_pngs(out / "index.html")
    table = text[text.index("Table I"):]
    rows = re.findall(r"<tr><td>(.*?)</td></tr>", table)
    assert [r.split("</td><td>") for r in rows] == [
        ["2", "7.684", "13.739", "8.530", "5.281", "✓", "✓"],
        ["3", "18.878", "11.548", "19.296", "7.940", "✗", "✓"],
    ]
    with Image.open(out / "table1_segmentation.png") as image:
        assert image.size[0] >= 600 and image.size[1] >= 150


def test_bad_segmentation_scores_are_named_in_one_line(built, capsys):
    root, session_id, out, _ = built
    bad = {"fast": {**SEGMENTATION["fast"], "clahe": {**SEGMENTATION["fast"]["clahe"], "environment_pct": "lots"}}}
    _set_segmentation(root, session_id, bad)
    try:
        assert main(["report", session_id, "--root", str(root), "-o", str(out), "--truth-masks", *WINDOW]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "scores.segmentation.clahe.environment_pct is 'lots'" in err
        assert "fast" in err
    finally:
        _set_segmentation(root, session_id, SEGMENTATION)


def test_a_missing_session_or_archive_is_one_line(session, tmp_path, capsys):
    root, _ = session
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


def test_figures_a_new_report_no_longer_draws_are_removed(built):
    root, session_id, out, _ = built
    command = ["report", session_id, "--root", str(root), "-o", str(out), "--truth-masks", *WINDOW]
    _set_segmentation(root, session_id, SEGMENTATION)
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(command) == 0
        assert (out / "table1_segmentation.png").exists()
        with Archive(root) as arch:
            for trial in arch.trials(session_id):
                if trial.scores and "segmentation" in trial.scores:
                    arch.set_scores(trial.id, {k: v for k, v in trial.scores.items() if k != "segmentation"})
        (out / "notes.png").write_bytes(b"someone else's file")
        assert main(command) == 0
    assert not (out / "table1_segmentation.png").exists() and "Table I" not in (out / "index.html").read_text()
    assert (out / "notes.png").exists()  # only the report's own figures are removed

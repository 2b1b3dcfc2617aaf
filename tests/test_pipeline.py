"""The whole pipeline on simulated recordings: MICP removes the base's motion, the baselines do not."""

import json
import subprocess
import sys

import numpy as np
import pytest

from drivers.sim.scene import scene_for_trial
from drivers.sim.sensors import L515
from pipeline.analyze import PipelineConfig, analyze_frames
from pipeline.roi import RoiSpec
from pipeline.segmentation import SegmentationConfig, person_mask, segment_probability, split_instances
from rig import recording
from rig.errors import RigError
from rig.simulate import SimulatedTrial, iter_simulated_frames, simulate_to_mcap


@pytest.fixture(scope="module")
def segmenter():
    from pipeline.segmentation_model import PersonSegmenter

    return PersonSegmenter()


def _rel(est, truth):
    return abs(est - truth) / truth * 100


def test_micp_recovers_the_rate_while_the_base_moves(segmenter):
    scene = scene_for_trial(distance_m=2.0, speed_m_s=0.2, people=1, rate_bpm=16.0, seed=11)
    result = analyze_frames(iter_simulated_frames(scene, L515, 10.0, 30.0), PipelineConfig(), segmenter=segmenter)
    truth = scene.people[0].breathing.mean_rate_bpm(0, 29.9)
    assert len(result.targets) == 1
    target = result.targets[0]
    assert _rel(target.micp.rate_bpm, truth) < 5.0
    # the baselines see the base's back-and-forth (≈ 10 bpm at 20 cm/s over 50 cm), not the breathing
    assert _rel(target.icp_only.rate_bpm, truth) > 15.0
    # ICP follows the base: its z translation spans the 50 cm travel
    assert np.ptp(target.icp_translation[:, 2]) > 0.4
    # the respiration signal correlates with the true chest motion
    chest = scene.people[0].breathing.chest(target.micp.t_s)
    assert np.corrcoef(target.micp.signal_m, chest - chest.mean())[0, 1] > 0.6


def test_icp_alone_works_when_the_base_stands_still(segmenter):
    scene = scene_for_trial(distance_m=1.5, speed_m_s=0.0, people=1, rate_bpm=12.0, seed=5)
    result = analyze_frames(iter_simulated_frames(scene, L515, 10.0, 30.0), PipelineConfig(truth_masks=True))
    truth = scene.people[0].breathing.mean_rate_bpm(0, 29.9)
    target = result.targets[0]
    assert _rel(target.icp_only.rate_bpm, truth) < 5.0 and _rel(target.micp.rate_bpm, truth) < 5.0


def test_two_people_are_tracked_left_to_right(segmenter):
    scene = scene_for_trial(distance_m=2.5, speed_m_s=0.1, people=2, seed=3)
    result = analyze_frames(iter_simulated_frames(scene, L515, 10.0, 30.0), PipelineConfig(truth_masks=True))
    assert len(result.targets) == 2
    assert result.targets[0].bbox_px[0] < result.targets[1].bbox_px[0]
    facing = result.targets[1]  # the person facing the device, on the right
    truth = scene.people[1].breathing.mean_rate_bpm(0, 29.9)
    assert _rel(facing.micp.rate_bpm, truth) < 5.0


def test_segmentation_finds_the_person_at_two_metres(segmenter):
    frame = scene_for_trial(2.0, 0.0, 1, 15, seed=1).render(L515, 0.0)
    cfg = SegmentationConfig()
    probability = segment_probability(frame.depth_m, segmenter, cfg)
    parts = split_instances(person_mask(probability, frame.depth_m, cfg), frame.depth_m, cfg, probability,
                            L515.intrinsics)
    truth = frame.instances == 1
    best = max(parts, key=lambda p: (p & truth).sum())
    assert (truth & ~best).sum() / truth.sum() < 0.25  # details lost
    assert (best & ~truth).sum() / truth.sum() < 0.35  # environment (the chair counts here)


def test_frames_without_a_person_are_skipped_and_counted(segmenter):
    from drivers.sim.room import RoomConfig
    from drivers.sim.scene import Scene, SceneConfig

    # A bare room: with furniture the selfie model sometimes takes a bush on a planter for a person.
    empty = Scene(SceneConfig(people=[], seed=1, radar_position=np.zeros(3), room=RoomConfig(furniture=False)))
    result = analyze_frames(iter_simulated_frames(empty, L515, 10.0, 1.0), PipelineConfig(), segmenter=segmenter)
    assert result.frames == 10 and result.frames_without_person == 10 and result.targets == []
    assert any("no person" in w for w in result.warnings)


def test_rectangle_roi_and_bad_roi():
    assert RoiSpec.parse("10,20,30,40").rect == (10, 20, 30, 40)
    with pytest.raises(RigError, match="--roi"):
        RoiSpec.parse("10,20,5,40")
    with pytest.raises(RigError, match="no such mask"):
        RoiSpec.parse("nope.png")


def test_rig_analyze_json_on_a_recording_and_bad_input(tmp_path):
    path = tmp_path / "trial.mcap"
    simulate_to_mcap(SimulatedTrial(duration_s=12.0, rate_hz=10, seed=4, rate_bpm=18.0), path, show_progress=False)
    run = subprocess.run([sys.executable, "-m", "rig.cli", "analyze", str(path), "--json"], capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["frames"] == 120 and 11.5 < out["duration_s"] < 12.0
    (target,) = out["targets"]
    assert set(target) >= {"id", "bbox_px", "respiration_rate_bpm", "rate_series"}
    assert len(target["bbox_px"]) == 4 and target["id"] == 0
    nodepth = tmp_path / "nodepth.mcap"
    with recording.RecordingWriter(nodepth) as w:
        w.write_json("/x", {}, 1)
    bad = subprocess.run([sys.executable, "-m", "rig.cli", "analyze", str(nodepth)], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "no depth frames" in bad.stderr
    assert "Traceback" not in bad.stderr

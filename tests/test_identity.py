"""One person, one target: identity through sway, posture, arms, leaving and coming back, and look-alikes.

The scenes are the harder grid's (:mod:`drivers.sim.scenarios`), run through the real segmentation model;
the unit tests pin the tracker's 3-D re-association, the fragment merge and the head-and-shoulders check.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim.body_motion import Absence, ArmMovement, BodyMotion, PostureShift, Sway
from drivers.sim.motion import BackAndForth, Wander
from drivers.sim.people import PersonConfig
from drivers.sim.props import Prop
from drivers.sim.room import RoomConfig
from drivers.sim.scenarios import HardTrial, hard_scene
from drivers.sim.scene import Scene, SceneConfig
from drivers.sim.sensors import L515
from pipeline.analyze import PipelineConfig, analyze_frames
from pipeline.person_shape import judge
from pipeline.segmentation import SegmentationConfig, merge_fragments
from pipeline.tracking import InstanceTracker
from rig.bench.hard_grid import match_targets
from rig.simulate import iter_simulated_frames

RATE_HZ = 10.0


@pytest.fixture(scope="module")
def segmenter():
    from pipeline.segmentation_model import PersonSegmenter

    return PersonSegmenter()


def _analyse(scene: Scene, duration_s: float, segmenter):
    return analyze_frames(iter_simulated_frames(scene, L515, RATE_HZ, duration_s), PipelineConfig(), segmenter)


def _person_boxes(scene: Scene) -> list:
    return [item["bbox_px"] for item in scene.truth(0.0, scene.render(L515, 0.0, ideal=True).instances)]


# -- whole pipeline, real model -------------------------------------------------------------------------
def test_a_swaying_shifting_person_on_a_drifting_base_stays_one_target(segmenter):
    motion = BodyMotion(sway=Sway(lateral_m=0.03, fore_aft_m=0.03, frequency_hz=0.08),
                        posture=(PostureShift(at_s=5.0, dx_m=0.03, dz_m=0.04, lean_deg=5.0),),
                        arms=(ArmMovement(at_s=9.0, duration_s=4.0, side=1, angle_deg=50.0),))
    scene = Scene(SceneConfig(people=[PersonConfig(distance_m=3.0, motion=motion)], seed=4,
                              motion=BackAndForth(0.2, wander=Wander(lateral_m_s=0.02, lateral_span_m=0.3,
                                                                     yaw_deg=2.0))))
    result = _analyse(scene, 15.0, segmenter)
    assert len(result.targets) == 1, [t.summary() for t in result.targets]
    assert match_targets([list(result.targets[0].bbox_px)], _person_boxes(scene)) == {0: 0}
    assert result.targets[0].tracked_share >= 0.9


def test_a_person_who_leaves_and_comes_back_is_the_same_target(segmenter):
    motion = BodyMotion(absences=(Absence(leave_s=5.0, back_s=9.0),))
    scene = Scene(SceneConfig(people=[PersonConfig(distance_m=2.5, motion=motion)], seed=6,
                              motion=BackAndForth(0.1)))
    result = _analyse(scene, 15.0, segmenter)
    assert len(result.targets) == 1, [t.summary() for t in result.targets]
    target = result.targets[0]
    # Away 4 of 15 s: tracked before and after, not through the absence (the model's averaged probability
    # lingers a frame or two on the empty chair, so the gap in the track is a little under 4 s).
    assert 0.6 <= target.tracked_share <= 0.8
    assert target.t_s[0] < 1.0 and target.t_s[-1] > 14.0
    assert 3.0 <= np.diff(target.t_s).max() <= 4.5


def test_a_coat_on_a_chair_and_a_plant_are_not_reported(segmenter):
    scene = hard_scene(HardTrial(people=1, speed_m_s=0.2, distance_m=4.0, seed=0, duration_s=20.0, body_motion=False,
                                 sideways=False, reentry=False))
    assert {p.kind for p in scene.config.props} == {"coat", "plant"}
    result = _analyse(scene, 15.0, segmenter)
    assert len(result.targets) == 1, [t.summary() for t in result.targets]
    assert match_targets([list(result.targets[0].bbox_px)], _person_boxes(scene)) == {0: 0}
    # The model did take a prop for a person: the shape check is what kept it out, and it says so.
    assert result.rejected and all("not a person" in w for w in result.warnings if "candidate" in w)


# -- the parts ------------------------------------------------------------------------------------------
K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])


def _blob(u0: int, v0: int, u1: int, v1: int) -> np.ndarray:
    mask = np.zeros((240, 320), bool)
    mask[v0:v1 + 1, u0:u1 + 1] = True
    return mask


def test_the_tracker_gives_a_returning_person_their_id_by_position():
    tracker = InstanceTracker(max_missing=3)
    depth = np.full((240, 320), 2.0, np.float32)
    person, other = _blob(100, 60, 150, 200), _blob(230, 60, 280, 200)
    for _ in range(6):
        ids = [i.track_id for i in tracker.update([person, other], depth, K)]
    assert ids == [0, 1]
    for _ in range(40):  # the first person is away far longer than mask overlap is trusted
        assert [i.track_id for i in tracker.update([other], depth, K)] == [1]
    # Back 8 px to the side and a little further away (the base moved): the same person.
    back = _blob(108, 62, 158, 198)
    nearer = depth.copy()
    nearer[:, :200] = 2.3
    assert sorted(i.track_id for i in tracker.update([other, back], nearer, K)) == [0, 1]
    # Someone new at the far left is not them.
    stranger = _blob(5, 60, 50, 200)
    assert {i.track_id for i in tracker.update([stranger, other, back], nearer, K)} == {0, 1, 2}


def test_a_fluke_is_forgotten_but_a_person_is_remembered():
    tracker = InstanceTracker(max_missing=2, confirm_frames=5)
    depth = np.full((240, 320), 2.0, np.float32)
    fluke = _blob(10, 10, 40, 60)
    tracker.update([fluke], depth, K)
    for _ in range(4):
        tracker.update([], depth, K)
    assert [i.track_id for i in tracker.update([fluke], depth, K)] == [1]


def test_fragments_merge_into_their_person_and_neighbours_do_not():
    cfg = SegmentationConfig()
    torso, arm = _blob(100, 60, 160, 200), _blob(120, 150, 140, 210)
    neighbour = _blob(200, 60, 260, 200)
    merged = merge_fragments([torso, neighbour, arm], [2.0, 2.0, 2.1], cfg)
    assert len(merged) == 2
    assert merged[0].sum() == (torso | arm).sum() and (merged[1] == neighbour).all()
    # A person seated behind, whose box centre falls in the columns of the one in front, stays apart.
    behind = _blob(130, 40, 190, 150)
    assert len(merge_fragments([torso, behind], [2.0, 3.0], cfg)) == 2


def _cloud(rows: list[tuple[float, float]], rng: np.random.Generator) -> np.ndarray:
    """Points in bands (y from the top down, width across), like a person cloud at 2 m (camera frame, y down)."""
    pts = []
    for k, (y, width) in enumerate(rows):
        x = rng.uniform(-width / 2, width / 2, 200)
        pts.append(np.column_stack([x, np.full(200, y) + rng.normal(0, 0.005, 200), np.full(200, 2.0)]))
    return np.vstack(pts)


def test_a_head_on_shoulders_is_a_person_and_a_round_top_is_not():
    rng = np.random.default_rng(0)
    person = _cloud([(-0.40 + 0.02 * i, 0.14) for i in range(6)] + [(-0.25 + 0.02 * i, 0.42) for i in range(30)], rng)
    bush = _cloud([(-0.40 + 0.02 * i, 0.30 + 0.02 * i) for i in range(30)], rng)
    assert judge(person, top_visible=True).person
    verdict = judge(bush, top_visible=True)
    assert not verdict.person and "no head" in verdict.reason
    # Close to the device the head is above the image: not judged, not rejected.
    assert judge(bush, top_visible=False).person


def test_people_who_leave_are_not_rendered_and_props_are():
    person = PersonConfig(distance_m=2.0, motion=BodyMotion(absences=(Absence(1.0, 2.0),)))
    scene = Scene(SceneConfig(people=[person], props=[Prop("coat", 0.9, 2.0)], room=RoomConfig(desk_from_people_m=0.7)))
    assert (scene.render(L515, 0.5, ideal=True).instances == 1).sum() > 1000
    assert (scene.render(L515, 1.5, ideal=True).instances == 1).sum() == 0
    assert (scene.render(L515, 2.5, ideal=True).instances == 1).sum() > 1000
    with pytest.raises(ValueError, match="prop 'sofa'"):
        Prop("sofa", 0.0, 2.0)


def test_sway_and_posture_move_the_chest_by_centimetres_and_breathing_stays_the_truth():
    still = Scene(SceneConfig(people=[PersonConfig(distance_m=2.0, sway_mm=0.0)])).people[0]
    moving = Scene(SceneConfig(people=[PersonConfig(
        distance_m=2.0, sway_mm=0.0, motion=BodyMotion(sway=Sway(lateral_m=0.03, fore_aft_m=0.02, frequency_hz=0.1),
                                                       posture=(PostureShift(at_s=5.0, dz_m=0.04),)))])).people[0]
    offsets = np.array([moving.chest_point(t) - still.chest_point(t) for t in np.arange(0, 10, 0.1)])
    assert 0.02 < np.ptp(offsets[:, 0]) < 0.07  # sideways (world x): ±3 cm
    assert offsets[-1, 2] > 0.03  # slid back on the seat: further from the device
    assert moving.truth(3.0) == still.truth(3.0)


def test_the_base_drifts_sideways_and_yaws():
    wander = Wander(lateral_m_s=0.02, lateral_span_m=0.3, yaw_deg=2.0, yaw_period_s=20.0)
    xs = [wander.offset(t)[0] for t in np.arange(0, 40, 0.5)]
    assert min(xs) == 0.0 and abs(max(xs) - 0.3) < 0.011
    assert abs(np.rad2deg(wander.offset(5.0)[1]) - 2.0) < 1e-9
    pose = BackAndForth(0.1, wander=wander).pose(10.0)
    assert abs(pose[0, 3] - 0.2) < 0.01

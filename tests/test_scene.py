"""The scene simulator: breathing, motion, clocks and what the depth sensors see."""

import numpy as np
import pytest

from drivers.sim.breathing import BreathingConfig, BreathingPattern
from drivers.sim.clock import DeviceClock, TransportDelay
from drivers.sim.motion import BackAndForth, CommandedBase
from drivers.sim.people import PersonConfig
from drivers.sim.scene import Scene, SceneConfig, scene_for_trial
from drivers.sim.sensors import IPHONE_13_PRO_MAX, L515


def test_breathing_is_irregular_but_keeps_its_mean_rate():
    b = BreathingPattern(BreathingConfig(rate_bpm=15, chest_pp_mm=6), seed=3)
    t = np.arange(0, 300, 0.05)
    chest = b.chest(t)
    assert 0.0 <= chest.min() < 0.0005 and 0.004 < chest.max() < 0.012
    assert abs(b.mean_rate_bpm(0, 300) - 15) < 1.0
    periods = 60.0 / b.rate_bpm(t)
    assert periods.std() / periods.mean() > 0.03  # breath-to-breath variability
    # the abdomen follows the chest with a lag
    lag = np.argmax(np.correlate(b.abdomen(t) - b.abdomen(t).mean(), chest - chest.mean(), "full")) - (len(t) - 1)
    assert 0.1 < lag * 0.05 < 0.5


def test_back_and_forth_stays_within_span_and_speed():
    m = BackAndForth(0.2, span_m=0.5, accel_m_s2=0.5)
    t = np.arange(0, 20, 0.01)
    z = np.array([m.position(x)[0] for x in t])
    assert z.max() <= 1e-9 and z.min() >= -0.5 - 1e-9 and z.min() < -0.49
    assert np.abs(np.diff(z) / 0.01).max() <= 0.2 + 1e-6
    assert np.allclose(BackAndForth(0.0).pose(3.0)[:3, 3], 0, atol=1e-3)


def test_commanded_base_interpolates_and_rejects_time_going_back():
    base = CommandedBase()
    base.set_position(0.0, 0.0)
    base.set_position(1.0, -0.1)
    assert base.position(0.5)[0] == pytest.approx(-0.05)
    assert base.pose(2.0)[2, 3] == pytest.approx(-0.1, abs=1e-3)
    with pytest.raises(ValueError):
        base.set_position(0.5, 0.0)


def test_device_clock_drift_offset_and_reset():
    c = DeviceClock(offset_s=10.0, drift_ppm=100.0, resets=[50.0])
    assert c.device_time(20.0) == pytest.approx(10.0 + 20.0 * 1.0001)
    assert c.device_time(60.0) == pytest.approx(10.0 * 1.0001)
    assert c.true_time(c.device_time(33.0)) == pytest.approx(33.0)
    d = TransportDelay(0.002, 0.001, seed=1).samples(5000)
    assert d.min() > 0 and abs(d.mean() - 0.002) < 0.0003


def _wall_scene(distance: float) -> Scene:
    from drivers.sim.room import RoomConfig

    return Scene(SceneConfig(people=[], room=RoomConfig(furniture=False, behind_people_m=0.0), seed=1,
                             radar_position=np.zeros(3)))


def test_ideal_render_measures_the_back_wall_and_noise_grows_with_distance():
    sigmas = []
    for d in (2.0, 5.0):
        scene = Scene(SceneConfig(people=[PersonConfig(distance_m=d)], seed=1))
        ideal = scene.render(L515, 0.0, ideal=True)
        noisy = scene.render(L515, 0.0)
        wall = (ideal.instances == 0) & (noisy.depth_m > 0) & (ideal.depth_m > d + 1.0)
        sigmas.append(np.median(np.abs(noisy.depth_m[wall] - ideal.depth_m[wall])))
        person = ideal.instances == 1
        assert person.sum() > 300
        # the chest is in front of the backrest
        assert d - 0.4 < np.median(ideal.depth_m[person]) < d
    assert sigmas[1] > 2 * sigmas[0]


def test_render_is_deterministic_and_quantised():
    a = scene_for_trial(2.0, 0.2, 1, 15, seed=4).render(L515, 1.5)
    b = scene_for_trial(2.0, 0.2, 1, 15, seed=4).render(L515, 1.5)
    assert np.array_equal(a.depth_m, b.depth_m)
    units = a.depth_m[a.depth_m > 0] / L515.depth_unit_m
    assert np.allclose(units, np.round(units), atol=1e-2)
    phone = scene_for_trial(2.0, 0.0, 1, 15, seed=4).render(IPHONE_13_PRO_MAX, 0.0)
    assert phone.depth_m.shape == (192, 256)


def test_breathing_moves_the_chest_toward_the_camera():
    scene = Scene(SceneConfig(people=[PersonConfig(distance_m=2.0, breathing=BreathingConfig(rate_bpm=12, chest_pp_mm=10), sway_mm=0.0)], seed=2))
    person = scene.people[0]
    t = np.linspace(0, 10, 200)
    t_in, t_out = t[np.argmax(person.breathing.chest(t))], t[np.argmin(person.breathing.chest(t))]
    z_in, z_out = person.chest_point(t_in)[2], person.chest_point(t_out)[2]
    assert z_out - z_in == pytest.approx(person.breathing.chest(t_in) - person.breathing.chest(t_out), rel=1e-6)
    d_in = scene.render(L515, t_in, ideal=True)
    d_out = scene.render(L515, t_out, ideal=True)
    x, y, z = person.chest_point(t_in)
    u, v = int(round(x / z * L515.fx + L515.cx)), int(round(y / z * L515.fy + L515.cy))
    assert d_in.instances[v, u] == 1
    assert d_out.depth_m[v, u] - d_in.depth_m[v, u] > 0.006


def test_sideways_person_faces_across_the_optical_axis():
    scene = scene_for_trial(2.5, 0.2, people=2, rate_bpm=14, seed=1)
    assert abs(scene.people[0].forward[2]) < 0.6  # turned
    assert scene.people[1].forward[2] < -0.99  # facing the device
    frame = scene.render(L515, 0.0)
    assert {1, 2} <= set(np.unique(frame.instances))

"""UWB respiration pipeline on baseband synthesised from the scene's people."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drivers.sim.breathing import BreathingConfig
from drivers.sim.people import Person, PersonConfig
from drivers.x4m05 import messages as msg
from drivers.x4m05.emulator import RadarSynthesisConfig, person_targets, synthesize_frames
from pipeline import uwb
from rig.errors import RigError

REGULAR = dict(period_cv=0.0, depth_cv=0.0)


def _record(people: list[Person], radar: np.ndarray, seconds: float = 60.0, fps: int = 17, seed: int = 0):
    """(times, baseband, range_m) of a static radar watching ``people``."""
    rate = msg.actual_frame_rate(fps)
    times = np.arange(int(seconds * rate)) / rate
    start, _, bins = msg.quantise_frame_area(0.3, 5.6)
    range_m = start + msg.BIN_LENGTH_M * np.arange(bins)
    synthesis = RadarSynthesisConfig(seed=seed)
    targets = [person_targets(people, t, radar, synthesis) for t in times]
    ranges = np.array([[x.range_m for x in row] for row in targets])
    amplitudes = np.array([[x.amplitude for x in row] for row in targets])
    return times, synthesize_frames(range_m, ranges, amplitudes, synthesis, np.random.default_rng(seed)), range_m


def _person(rate_bpm: float, seed: int, lateral_m: float = 0.0, distance_m: float = 2.0, **breathing) -> Person:
    return Person(
        PersonConfig(lateral_m=lateral_m, distance_m=distance_m, breathing=BreathingConfig(rate_bpm=rate_bpm, **breathing)),
        floor_y=0.85,
        seed=seed,
    )


@pytest.mark.parametrize("distance_m", [1.0, 2.0, 3.0])
@pytest.mark.parametrize("rate_bpm", [9.0, 17.0, 26.0])
def test_spectral_rate_within_half_a_bpm_on_regular_breathing(distance_m: float, rate_bpm: float) -> None:
    person = _person(rate_bpm, seed=int(distance_m * 10 + rate_bpm), **REGULAR)
    radar = person.chest_point(0.0) + person.forward * distance_m
    times, baseband, range_m = _record([person], radar)
    (result,) = uwb.respiration_from_baseband(times, baseband, range_m, msg.CARRIER_HZ)
    truth = person.breathing.mean_rate_bpm(times[0], times[-1])
    assert abs(result.rate_bpm - truth) < 0.5
    assert abs(result.breath_count_bpm - truth) < 0.5
    assert abs(result.selected_range_m - distance_m) < 0.1


@pytest.mark.parametrize("distance_m", [1.0, 3.0])
def test_irregular_breathing_rate_and_displacement(distance_m: float) -> None:
    person = _person(14.0, seed=7)  # default 8 % breath-to-breath variability
    radar = person.chest_point(0.0) + person.forward * distance_m
    times, baseband, range_m = _record([person], radar, seed=1)
    (result,) = uwb.respiration_from_baseband(times, baseband, range_m, msg.CARRIER_HZ)
    truth = person.breathing.mean_rate_bpm(times[0], times[-1])
    assert abs(result.breath_count_bpm - truth) < 0.5
    assert abs(result.rate_bpm - truth) < 1.0  # the spectral peak of irregular breaths is looser
    # Displacement in metres, toward the radar: it correlates with the true chest motion.
    true_chest = uwb.bandpass(person.breathing.displacement(times), result.frame_rate_hz, (0.1, 0.7))
    assert np.corrcoef(result.displacement_m, true_chest)[0, 1] > 0.9
    assert np.std(result.displacement_m) == pytest.approx(np.std(true_chest), rel=0.25)
    # Sliding 30 s windows every 5 s over 60 s.
    assert result.rate_series_bpm.size == 7
    assert np.all(np.abs(result.rate_series_bpm - truth) < 2.0)


def test_two_people_are_separated_by_range() -> None:
    near, far = _person(10.0, seed=1, lateral_m=-0.5, **REGULAR), _person(21.0, seed=2, lateral_m=0.6, distance_m=3.0, **REGULAR)
    radar = near.chest_point(0.0) + near.forward * 1.2
    times, baseband, range_m = _record([near, far], radar, seed=2)
    results = uwb.respiration_from_baseband(times, baseband, range_m, msg.CARRIER_HZ, uwb.UwbConfig(people=2))
    assert [round(r.rate_bpm) for r in results] == [10, 21]
    true_ranges = [np.linalg.norm(p.chest_point(0.0) - radar) for p in (near, far)]
    np.testing.assert_allclose([r.selected_range_m for r in results], true_ranges, atol=0.1)


def test_dropped_frames_are_interpolated() -> None:
    person = _person(15.0, seed=4, **REGULAR)
    radar = person.chest_point(0.0) + person.forward * 1.5
    times, baseband, range_m = _record([person], radar)
    keep = np.ones(times.size, bool)
    keep[np.random.default_rng(0).choice(times.size, 60, replace=False)] = False
    keep[[0, -1]] = True
    (result,) = uwb.respiration_from_baseband(times[keep], baseband[keep], range_m, msg.CARRIER_HZ)
    assert result.times_s.size == times.size
    assert abs(result.rate_bpm - person.breathing.mean_rate_bpm(times[0], times[-1])) < 0.5


def test_circle_fit_finds_the_arc_centre_that_the_mean_misses() -> None:
    phase = np.linspace(-0.8, 0.8, 400)
    center = 0.3 - 0.2j
    iq = center + 0.05 * np.exp(1j * phase)
    assert abs(uwb.fit_circle_center(iq) - center) < 1e-6
    assert abs(iq.mean() - center) > 0.01


def test_bad_input_is_a_rig_error() -> None:
    with pytest.raises(RigError, match="increase strictly"):
        uwb.respiration_from_baseband(np.array([0.0, 0.0, 1.0]), np.zeros((3, 4), np.complex64), np.arange(4.0), 7.29e9)
    with pytest.raises(RigError, match="at least 20 s"):
        uwb.respiration_from_baseband(np.arange(100) / 17, np.zeros((100, 4), np.complex64), np.arange(4.0), 7.29e9)
    times = np.arange(600) / 17.0
    with pytest.raises(RigError, match="holds no bin"):
        uwb.respiration_from_baseband(times, np.zeros((600, 4), np.complex64), 8.0 + np.arange(4.0) * 0.05, 7.29e9)


def test_bench_uwb_prints_one_json_object(capsys: pytest.CaptureFixture[str]) -> None:
    from rig import cli

    assert cli.main(["bench", "uwb", "--distances", "1", "4", "--rates", "12", "--seeds", "1", "--duration", "40",
                     "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [row["distance_m"] for row in report["rows"]] == [1.0, 4.0]
    assert all(row["trials"] == 1 for row in report["rows"])
    assert all(t["error_bpm"] == pytest.approx(t["rate_bpm"] - t["true_rate_bpm"]) for t in report["trials"])

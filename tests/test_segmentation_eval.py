"""Table I evaluation (paper III.E): metric definitions, reference selection, aggregation, bad input."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from pipeline.segmentation_eval import (STAGES, DepthMask, MaskEvalConfig, details_lost_pct, environment_pct,
                                        evaluate_masks, format_table_one, mask_scores, rate_with_masks, score_variants,
                                        stage_rows, stage_tables, table_one)
from rig.errors import RigError


@pytest.fixture(scope="module")
def segmenter():
    from pipeline.segmentation_model import PersonSegmenter

    return PersonSegmenter()


class GreenChannelSegmenter:
    """An ideal RGB 'model' for the simulator's colour encoding: person where green is bright.

    Exact reference pixels need a model whose output is known; the real model is used below on rendered frames.
    """

    def predict(self, rgb: np.ndarray) -> np.ndarray:
        return rgb[..., 1].astype(np.float32)


def _box(shape, v0, v1, u0, u1) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[v0:v1, u0:u1] = True
    return m


# ---------------------------------------------------------------- metrics ---


def test_metrics_on_hand_made_masks():
    reference = _box((20, 20), 0, 10, 0, 10)  # 100 px
    depth_mask = _box((20, 20), 0, 10, 0, 8) | _box((20, 20), 12, 15, 0, 10)  # misses 20, adds 30
    assert details_lost_pct(depth_mask, reference) == pytest.approx(20.0)
    assert environment_pct(depth_mask, reference) == pytest.approx(30.0)
    assert details_lost_pct(reference, reference) == 0.0 and environment_pct(reference, reference) == 0.0
    # Environment is relative to the reference, so a big leak exceeds 100 %.
    assert environment_pct(np.ones((20, 20), bool), reference) == pytest.approx(300.0)


def test_leak_onto_furniture_is_environment_but_a_separate_detection_is_not():
    shape = (40, 40)
    person = _box(shape, 5, 25, 10, 20)  # 200 px
    chair = _box(shape, 25, 30, 5, 25)  # 100 px, touching the person
    elsewhere = _box(shape, 0, 20, 30, 40)  # a larger false detection away from the person
    masks = {"raw": DepthMask(person | chair | elsewhere, [elsewhere, person | chair]),
             "clahe": DepthMask(person, [person & ~_box(shape, 5, 10, 10, 20)])}
    scores = score_variants(masks, person, np.ones(shape, bool))
    assert scores["raw"]["environment_pct"] == pytest.approx(50.0)
    assert scores["raw"]["details_lost_pct"] == 0.0
    assert scores["raw"]["model"]["environment_pct"] == pytest.approx(150.0)  # before the instance split
    assert scores["raw"]["model"]["details_lost_pct"] == 0.0 and scores["raw"]["model"]["pixels"] == 500
    assert scores["clahe"]["details_lost_pct"] == pytest.approx(25.0)
    assert scores["clahe"]["environment_pct"] == 0.0


def test_no_overlapping_instance_loses_everything():
    shape = (30, 30)
    person = _box(shape, 0, 10, 0, 10)
    away = _box(shape, 20, 30, 20, 30)
    scores = score_variants({"raw": DepthMask(away, [away]), "clahe": DepthMask(away, [])}, person, np.ones(shape, bool))
    assert scores["raw"]["details_lost_pct"] == 100.0 and scores["raw"]["environment_pct"] == 0.0
    assert scores["clahe"]["pixels"] == 0


# ------------------------------------------------------ reference choice ---


def _hand_made_scene():
    """A wall at 3 m, a person (truth) at 1.5 m, and a colour image whose green shows two blobs:
    one over the person (smaller), one elsewhere (larger)."""
    shape = (60, 80)
    depth = np.full(shape, 3.0, np.float32)
    truth = _box(shape, 10, 50, 10, 30)  # 800 px
    depth[truth] = 1.5
    depth[12, 12] = 0.0  # a no-return pixel inside the person
    color = np.zeros(shape + (3,), np.uint8)
    color[_box(shape, 15, 45, 12, 28), 1] = 255  # 30 × 16 = 480 px over the person
    color[_box(shape, 5, 55, 45, 75), 1] = 255  # 50 × 30 = 1500 px elsewhere
    return depth, truth, color


def test_reference_is_the_colour_mask_person_overlapping_truth():
    depth, truth, color = _hand_made_scene()
    result = evaluate_masks(depth, color, GreenChannelSegmenter(), truth.astype(np.uint8))
    assert result["reference"] == "color"
    assert result["reference_pixels"] == 480


def test_reference_without_truth_is_the_largest_colour_person():
    depth, _, color = _hand_made_scene()
    assert evaluate_masks(depth, color, GreenChannelSegmenter())["reference_pixels"] == 1500


def test_reference_is_truth_without_colour_and_skips_no_return_pixels():
    depth, truth, _ = _hand_made_scene()
    labels = truth.astype(np.uint8) * 2
    labels[0:3, 0:3] = 1  # a smaller second person: the largest label is chosen
    result = evaluate_masks(depth, None, GreenChannelSegmenter(), labels)
    assert result["reference"] == "truth"
    assert result["reference_pixels"] == 799
    counted = evaluate_masks(depth, None, GreenChannelSegmenter(), labels, MaskEvalConfig(valid_depth_only=False))
    assert counted["reference_pixels"] == 800


# ---------------------------------------------------- rendered L515 frame ---


@pytest.fixture(scope="module")
def frame_2m():
    from drivers.l515.simulator import color_image
    from drivers.sim.scene import scene_for_trial
    from drivers.sim.sensors import L515

    scene = scene_for_trial(2.0, 0.2, 1, seed=3)
    rendered = scene.render(L515, 1.0)
    ideal = scene.render(L515, 1.0, ideal=True)
    return rendered.depth_m, rendered.instances, color_image(ideal.depth_m, ideal.instances), L515.intrinsics


def test_rendered_2m_frame_gives_plausible_metrics(segmenter, frame_2m):
    depth, labels, _, intrinsics = frame_2m
    result = evaluate_masks(depth, None, segmenter, labels, intrinsics=intrinsics)
    assert result["reference"] == "truth"
    assert result["reference_pixels"] == np.count_nonzero((labels > 0) & (depth > 0))
    assert result["clahe"]["details_lost_pct"] < 30.0
    assert result["clahe"]["environment_pct"] < 100.0
    assert 0.3 * result["reference_pixels"] < result["clahe"]["pixels"] < 2.0 * result["reference_pixels"]
    for variant in ("raw", "clahe"):
        assert 0.0 <= result[variant]["details_lost_pct"] <= 100.0 and result[variant]["environment_pct"] >= 0.0


def test_rendered_2m_frame_with_colour_uses_the_colour_reference(segmenter, frame_2m):
    depth, labels, color, intrinsics = frame_2m
    result = evaluate_masks(depth, color, segmenter, labels, intrinsics=intrinsics)
    assert result["reference"] == "color"
    assert 0 < result["reference_pixels"] != np.count_nonzero((labels > 0) & (depth > 0))


@pytest.fixture(scope="module")
def frame_4m():
    from drivers.sim.scene import scene_for_trial
    from drivers.sim.sensors import L515

    rendered = scene_for_trial(4.0, 0.2, 1, seed=40).render(L515, 0.0)
    return rendered.depth_m, rendered.instances, L515.intrinsics


def test_model_stage_is_the_thresholded_probability_without_split(segmenter, frame_4m):
    """The paper's Table I scores the network's own mask: person_mask of the probability, nothing after it."""
    from pipeline.segmentation import SegmentationConfig, person_mask, segment_probability

    depth, labels, intrinsics = frame_4m
    result = evaluate_masks(depth, None, segmenter, labels, intrinsics=intrinsics)
    valid = depth > 0
    reference = (labels > 0) & valid
    for variant, use_clahe in (("raw", False), ("clahe", True)):
        cfg = replace(SegmentationConfig(), use_clahe=use_clahe)
        model = person_mask(segment_probability(depth, segmenter, cfg), depth, cfg) & valid
        expected = mask_scores(model, reference)
        got = result[variant]["model"]
        assert got["pixels"] == np.count_nonzero(model)
        assert got["details_lost_pct"] == pytest.approx(expected["details_lost_pct"])
        assert got["environment_pct"] == pytest.approx(expected["environment_pct"])
    # On this far frame the split and completion change the raw mask: the stages are not the same numbers.
    assert result["raw"]["model"]["pixels"] != result["raw"]["pixels"]


# ---------------------------------------------------------------- Table I ---


def _row(d, lost_raw, env_raw, lost_clahe, env_clahe, **extra):
    return {"distance_m": d, "raw": {"details_lost_pct": lost_raw, "environment_pct": env_raw},
            "clahe": {"details_lost_pct": lost_clahe, "environment_pct": env_clahe}, **extra}


def test_table_one_medians_per_distance_nearest_first():
    rows = [_row(2, 10, 20, 5, 6, rel_err_pct={"raw": 3.0, "clahe": 1.0}),
            _row(1, 1, 2, 3, 4, rel_err_below_5pct={"raw": True, "clahe": True}),
            _row(1, 5, 9, 1, 0, rel_err_below_5pct={"raw": False, "clahe": True}),
            _row(1, 3, 4, 2, 8, rel_err_below_5pct={"raw": False, "clahe": True}),
            _row(2, 30, 40, 7, 8, rel_err_pct={"raw": 9.0, "clahe": 2.0})]
    table = table_one(rows)
    assert [r["distance_m"] for r in table] == [1.0, 2.0]
    one, two = table
    assert one["n"] == 3
    assert one["raw"] == {"details_lost_pct": 3.0, "environment_pct": 4.0}
    assert one["clahe"] == {"details_lost_pct": 2.0, "environment_pct": 4.0}
    assert one["rel_err_below_5pct"] == {"raw": False, "clahe": True}  # 1 of 3 pass: fails
    assert one["rel_err_pct"] == {"raw": None, "clahe": None}
    assert two["raw"] == {"details_lost_pct": 20.0, "environment_pct": 30.0}
    assert two["rel_err_pct"] == {"raw": 6.0, "clahe": 1.5}
    assert two["rel_err_below_5pct"] == {"raw": False, "clahe": True}  # a 1–1 tie fails


def test_table_one_without_rates_and_its_text_form():
    table = table_one([_row(4, 21.653, 90.315, 13.071, 5.682)])
    assert table[0]["rel_err_below_5pct"] == {"raw": None, "clahe": None}
    text = format_table_one(table_one([_row(3, 18.878, 19.296, 11.548, 7.94,
                                            rel_err_below_5pct={"raw": False, "clahe": True})]))
    lines = text.splitlines()
    assert "Details Lost (%)" in lines[0] and "Origin" in lines[1] and "Enhanced" in lines[1]
    assert lines[2].split() == ["3", "18.878", "11.548", "19.296", "7.940", "✗", "✓"]


def test_table_one_rejects_incomplete_rows():
    with pytest.raises(RigError, match=r"rows\[1\]: missing or non-numeric 'clahe.environment_pct'"):
        table_one([_row(1, 1, 1, 1, 1), {"distance_m": 1, "raw": {"details_lost_pct": 1, "environment_pct": 1},
                                         "clahe": {"details_lost_pct": 1}}])
    with pytest.raises(RigError, match=r"rows\[0\]: missing 'distance_m'"):
        table_one([{"raw": {}}])


def test_stage_rows_pick_each_stage_and_reject_rows_without_it():
    row = {"distance_m": 4, "raw": {"details_lost_pct": 50.0, "environment_pct": 0.0,
                                    "model": {"details_lost_pct": 20.0, "environment_pct": 60.0}},
           "clahe": {"details_lost_pct": 40.0, "environment_pct": 1.0,
                     "model": {"details_lost_pct": 10.0, "environment_pct": 30.0}}}
    tables = stage_tables([row])
    assert set(tables) == set(STAGES) == {"model", "final"}
    assert tables["model"][0]["raw"] == {"details_lost_pct": 20.0, "environment_pct": 60.0}
    assert tables["final"][0]["raw"] == {"details_lost_pct": 50.0, "environment_pct": 0.0}
    with pytest.raises(RigError, match=r"rows\[0\]: no model-stage scores"):
        stage_rows([_row(1, 1, 1, 1, 1)], "model")
    with pytest.raises(RigError, match="stage: expected one of model, final"):
        stage_rows([row], "instances")


def _no_constants(name: str):
    raise AssertionError(f"non-strict JSON constant {name}")


def test_bench_json_has_model_and_final_tables_per_reference(capsys):
    from rig.cli import main

    assert main(["bench", "segtable", "--json", "--distances", "4", "--seeds", "1", "--frames", "1",
                 "--rate-trial-s", "0", "--jobs", "1"]) == 0
    report = json.loads(capsys.readouterr().out, parse_constant=_no_constants)
    assert set(report["stages"]) == {"model", "final"} and report["stages"]["model"] != report["stages"]["final"]
    for reference in ("reference_truth", "reference_color"):
        assert set(report[reference]["tables"]) == {"model", "final"}
    truth = report["reference_truth"]["tables"]
    for stage in ("model", "final"):
        assert [(r["distance_m"], r["n"]) for r in truth[stage]] == [(4.0, 1)]
        assert truth[stage][0]["rel_err_below_5pct"] == {"raw": None, "clahe": None}  # no rate trial asked for
    assert truth["model"] != truth["final"]


# -------------------------------------------------------------- bad input ---


def _one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_shape_mismatch_is_a_one_line_error_naming_the_field():
    depth, truth, color = _hand_made_scene()
    seg = GreenChannelSegmenter()
    with pytest.raises(RigError) as exc:
        evaluate_masks(depth, color[:-1], seg, truth)
    assert _one_line(exc).startswith("color_rgb: shape (59, 80, 3)")
    with pytest.raises(RigError) as exc:
        evaluate_masks(depth, None, seg, truth[:, :-1])
    assert _one_line(exc).startswith("truth_mask: shape (60, 79)")
    with pytest.raises(RigError) as exc:
        details_lost_pct(truth[:-2], truth)
    assert "depth mask" in _one_line(exc)


def test_other_bad_input_is_a_one_line_error():
    depth, truth, color = _hand_made_scene()
    seg = GreenChannelSegmenter()
    cases = [
        (lambda: evaluate_masks(depth, None, seg), "no reference"),
        (lambda: evaluate_masks(depth[None], None, seg, truth), "depth_m: expected a 2-D float array"),
        (lambda: evaluate_masks(depth, color[..., :2], seg), "color_rgb: expected an H×W×3"),
        (lambda: evaluate_masks(depth, None, seg, np.zeros(depth.shape, bool)), "truth reference: no person pixels"),
        (lambda: evaluate_masks(depth, None, seg, truth.astype(np.float32)), "truth_mask: expected bool or integer"),
    ]
    for call, message in cases:
        with pytest.raises(RigError) as exc:
            call()
        assert message in _one_line(exc)


def test_bench_rejects_bad_options_as_one_line(capsys):
    from rig.cli import main

    assert main(["bench", "segtable", "--seeds", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rig: error: --seeds") and "\n" not in err


# --------------------------------------------------------- rate (slow) ---


@pytest.mark.slow
def test_rate_with_clahe_masks_is_within_5pct_at_1m(segmenter):
    from drivers.sim.scene import scene_for_trial
    from drivers.sim.sensors import L515
    from rig.simulate import iter_simulated_frames

    scene = scene_for_trial(1.0, 0.2, 1, 15.0, seed=5)
    truth = scene.people[0].breathing.mean_rate_bpm(0.0, 20.0)
    bpm = rate_with_masks(iter_simulated_frames(scene, L515, 10.0, 20.0), use_clahe=True, segmenter=segmenter)
    assert math.isfinite(bpm)
    assert abs(bpm - truth) / truth * 100 < 5.0

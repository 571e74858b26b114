"""PartNet metrics on tiny arrays whose values are worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.metrics import CategoryMetrics, average_precision, evaluate_shape, overall, partnet_ap
from pipeline.segmentation import Segmentation


def seg(sem, ins, part, score, parts=("a", "b", "c")) -> Segmentation:
    return Segmentation(
        sem=np.array(sem, np.int32),
        ins=np.array(ins, np.int32),
        instance_part=np.array(part, np.int32),
        instance_score=np.array(score, np.float32),
        parts=parts,
    )


def test_iou_counts_other_as_false_positive():
    gt_sem = np.array([0, 0, 0, -1, -1, 1])
    gt_ins = np.array([0, 0, 0, -1, -1, 1])
    pred = seg([0, 0, 0, 0, -1, -1], [0, 0, 0, 0, -1, -1], [0], [1.0])
    r = evaluate_shape(gt_sem, gt_ins, pred, 3)
    assert r.intersection.tolist() == [3, 0, 0]
    assert r.union.tolist() == [4, 1, 0]  # the point predicted as "a" on "other" is in a's union


def test_pooled_category_iou_is_accumulated_over_shapes_and_absent_parts_are_left_out():
    cat = CategoryMetrics(parts=("a", "b", "c"), protocol="pooled")
    # shape 1: a is 1/2; shape 2: a is 3/3. Accumulated: 4/5 = 80, not the mean of 50 and 100.
    cat.add(evaluate_shape(np.array([0, 0, 1]), np.array([0, 0, 1]), seg([0, -1, 1], [0, -1, 1], [0, 1], [1, 1]), 3))
    cat.add(evaluate_shape(np.array([0, 0, 0, 1]), np.array([0, 0, 0, 1]), seg([0, 0, 0, -1], [0, 0, 0, -1], [0], [1]), 3))
    s = cat.summary()
    assert s["parts"]["a"]["iou"] == pytest.approx(80.0)
    assert s["parts"]["b"]["iou"] == pytest.approx(50.0)  # 1 of 2 b points found, no false b
    assert "c" not in s["parts"]  # never in ground truth nor predicted
    assert s["miou"] == pytest.approx(65.0)
    assert s["shapes"] == 2


def test_pooled_predicted_but_absent_part_scores_zero():
    cat = CategoryMetrics(parts=("a", "b"), protocol="pooled")
    cat.add(evaluate_shape(np.array([0, 0]), np.array([0, 0]), seg([0, 1], [0, 1], [0, 1], [0.9, 0.8], ("a", "b")), 2))
    s = cat.summary()
    assert s["parts"]["b"] == {"iou": 0.0, "ap50": 0.0}
    assert s["parts"]["a"]["iou"] == pytest.approx(50.0)


def test_average_precision_all_point_interpolation():
    # ranked hits: T F T, 2 of 3 positives found. precision envelope: 1 at r=1/3, 2/3 at r=2/3.
    ap = average_precision(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 3)
    assert ap == pytest.approx(1 / 3 * 1 + 1 / 3 * 2 / 3)
    assert average_precision(np.array([0.5]), np.array([True]), 1) == pytest.approx(1.0)
    assert average_precision(np.zeros(0), np.zeros(0, bool), 2) == 0.0
    # ranking matters: the false positive first halves the precision at the first hit.
    assert average_precision(np.array([0.9, 0.8]), np.array([False, True]), 1) == pytest.approx(0.5)


def test_instance_needs_iou_above_half_and_scores_rank_it():
    gt_sem = np.array([0] * 8)
    gt_ins = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    # pred 0 (score .6) = gt 0 exactly; preds 1 (score .9) and 2 (.5) are halves of gt 1: IoU 0.5, not > 0.5.
    pred = seg([0] * 8, [0, 0, 0, 0, 1, 1, 2, 2], [0, 0, 0], [0.6, 0.9, 0.5])
    r = evaluate_shape(gt_sem, gt_ins, pred, 1)
    assert r.pred_tp.tolist() == [True, False, False]
    assert r.gt_count.tolist() == [2]
    cat = CategoryMetrics(parts=("a",), protocol="pooled")
    cat.add(r)
    # ranked: F (0.9), T (0.6), F (0.5); one of two positives found at precision 1/2.
    assert cat.summary()["parts"]["a"]["ap50"] == pytest.approx(100 * 0.5 * 0.5)
    # PartNet's 101 points: precision 1 at recall 0, 1/2 at recall 0.01..0.5, 0 above.
    official = CategoryMetrics(parts=("a",))
    official.add(r)
    assert official.summary()["parts"]["a"]["ap50"] == pytest.approx(100 * (1 + 50 * 0.5) / 101)


def test_instance_of_other_part_never_matches():
    gt_sem, gt_ins = np.array([0, 0, 1, 1]), np.array([0, 0, 1, 1])
    pred = seg([1, 1, -1, -1], [0, 0, -1, -1], [1], [1.0])
    r = evaluate_shape(gt_sem, gt_ins, pred, 2)
    assert r.pred_tp.tolist() == [False]


def test_overall_is_mean_over_categories():
    summaries = {"A": {"miou": 80.0, "map50": 40.0, "parts": {"x": {}}}, "B": {"miou": 20.0, "map50": 10.0, "parts": {"y": {}}}}
    assert overall(summaries) == {"miou": 50.0, "map50": 25.0}
    assert overall({}) == {"miou": 0.0, "map50": 0.0}


def test_official_iou_is_the_mean_over_shapes_that_have_the_part():
    # PartSLIP++ eval/semantic_eval.py and PartSTAD compute_iou: per shape, only where the ground
    # truth has the part, then the mean over those shapes.
    cat = CategoryMetrics(parts=("a", "b", "c"))
    # shape 1: a is 1/2, b is 1/1; shape 2: a is 3/3, b is predicted on a shape without b.
    cat.add(evaluate_shape(np.array([0, 0, 1]), np.array([0, 0, 1]), seg([0, -1, 1], [0, -1, 1], [0, 1], [1, 1]), 3))
    cat.add(evaluate_shape(np.array([0, 0, 0, -1]), np.array([0, 0, 0, -1]), seg([0, 0, 0, 1], [0, 0, 0, 1], [0, 1], [1, 1]), 3))
    s = cat.summary()
    assert s["parts"]["a"]["iou"] == pytest.approx(75.0)  # mean of 50 and 100; pooled: 4/5
    assert s["parts"]["b"]["iou"] == pytest.approx(100.0)  # shape 2 has no b: its false b costs nothing
    assert "c" not in s["parts"]
    assert s["miou"] == pytest.approx(87.5)
    assert s["miou_pooled"] == pytest.approx((80.0 + 50.0) / 2)  # b pooled: 1 / (1 + 1)


def test_official_leaves_out_a_part_no_ground_truth_has_even_when_predicted():
    cat = CategoryMetrics(parts=("a", "b"))
    cat.add(evaluate_shape(np.array([0, 0]), np.array([0, 0]), seg([0, 1], [0, 1], [0, 1], [0.9, 0.8], ("a", "b")), 2))
    s = cat.summary()
    assert set(s["parts"]) == {"a"}
    assert s["parts"]["a"]["iou"] == pytest.approx(50.0)
    assert s["miou"] == pytest.approx(50.0)
    assert s["miou_pooled"] == pytest.approx(25.0)  # b scores 0 there


def test_partnet_ap_101_points():
    assert partnet_ap(np.array([0.5]), np.array([True]), 1) == pytest.approx(1.0)
    assert partnet_ap(np.zeros(0), np.zeros(0, bool), 2) == 0.0  # a part with ground truth and no prediction
    # T F T over 3 positives: precision 1 up to recall 1/3, 2/3 up to 2/3, nothing above.
    ap = partnet_ap(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 3)
    assert ap == pytest.approx((34 * 1.0 + 33 * 2 / 3) / 101)
    # a false positive ranked first: precision 1 only at recall 0 (the inserted point), then 1/2.
    assert partnet_ap(np.array([0.9, 0.8]), np.array([False, True]), 1) == pytest.approx((1 + 100 * 0.5) / 101)

"""TAP-Vid metrics on hand-computed cases."""

import numpy as np
import pytest
from visaflow_track import tapvid_metrics


def test_perfect_prediction_scores_one():
    gt = np.random.default_rng(0).uniform(0, 100, (5, 7, 2))
    vis = np.ones((5, 7), bool)
    vis[2, 3] = False
    m = tapvid_metrics(gt, vis, gt, vis)
    assert m["delta_avg"] == 1.0 and m["occlusion_accuracy"] == 1.0 and m["average_jaccard"] == 1.0


def test_hand_computed_values():
    # 1 point, 3 frames; frame 0 is the query frame and is not scored
    gt = np.zeros((3, 1, 2))
    pred = gt.copy()
    pred[1, 0] = [3.0, 0.0]  # 3 px off: within 4, 8, 16 only
    pred[2, 0] = [0.5, 0.0]  # within every threshold
    gt_vis = np.ones((3, 1), bool)
    pred_vis = np.array([[True], [True], [False]])  # frame 2 wrongly predicted occluded
    m = tapvid_metrics(gt, gt_vis, pred, pred_vis)
    assert m["occlusion_accuracy"] == pytest.approx(0.5)
    assert m["pts_within_1"] == pytest.approx(0.5) and m["pts_within_4"] == pytest.approx(1.0)
    assert m["delta_avg"] == pytest.approx((0.5 + 0.5 + 1 + 1 + 1) / 5)
    # jaccard at 1 px: tp 0, fn 2 (frame 1 too far, frame 2 predicted occluded) -> 0; at 4+ px: tp 1, fn 1 -> 0.5
    assert m["jaccard_1"] == 0.0 and m["jaccard_4"] == pytest.approx(0.5)
    assert m["average_jaccard"] == pytest.approx((0 + 0 + 0.5 + 0.5 + 0.5) / 5)


def test_query_frames_and_rescaling():
    gt = np.zeros((4, 2, 2))
    pred = gt + np.array([2.0, 0.0])  # 2 px off in a 512-wide frame = 1 px at 256
    vis = np.ones((4, 2), bool)
    m = tapvid_metrics(gt, vis, pred, vis, query_frames=np.array([0, 2]), image_size=(512, 512))
    assert m["pts_within_1"] == 0.0 and m["pts_within_2"] == 1.0
    with pytest.raises(ValueError, match="nothing to evaluate"):
        tapvid_metrics(gt, vis, pred, vis, query_frames=np.array([3, 3]))


def test_shape_mismatch_is_rejected():
    with pytest.raises(ValueError, match="pred_points"):
        tapvid_metrics(np.zeros((3, 2, 2)), np.ones((3, 2), bool), np.zeros((3, 3, 2)), np.ones((3, 2), bool))

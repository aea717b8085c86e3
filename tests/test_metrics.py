"""Known-answer tests of the benchmark metrics: hand-built masks, boundaries and keypoints."""

from __future__ import annotations

import numpy as np
import pytest

from rsp_zoo.eval.metrics import (
    DAVIS_MEASURES,
    boundary_f_measure,
    boundary_map,
    boundary_tolerance,
    confusion_matrix,
    davis_sequence_scores,
    db_statistics,
    dilate_disk,
    mean_iou,
    pck,
    region_similarity,
    summarize_davis,
)


def _square(size: int, top: int, left: int, side: int) -> np.ndarray:
    mask = np.zeros((size, size), dtype=bool)
    mask[top : top + side, left : left + side] = True
    return mask


def test_region_similarity_exact_iou_and_empty_cases():
    gt = _square(6, 1, 1, 2)  # 4 pixels
    pred = np.zeros((6, 6), dtype=bool)
    pred[1:3, 1:4] = True  # 6 pixels, 4 shared
    assert region_similarity(gt, pred) == pytest.approx(4 / 6)
    empty = np.zeros((6, 6), dtype=bool)
    assert region_similarity(empty, empty) == 1.0  # both empty: 1, not 0/0
    assert region_similarity(gt, empty) == 0.0
    frames = region_similarity(np.stack([gt, empty]), np.stack([gt, empty]))
    np.testing.assert_array_equal(frames, [1.0, 1.0])


def test_boundary_map_matches_the_davis_definition_by_hand():
    mask = _square(5, 1, 1, 2)
    expected = np.array(
        [
            [1, 1, 1, 0, 0],
            [1, 0, 1, 0, 0],
            [1, 1, 1, 0, 0],
            [0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0],
        ],
        dtype=bool,
    )
    np.testing.assert_array_equal(boundary_map(mask), expected)


def test_boundary_map_image_border_is_not_a_boundary():
    assert not boundary_map(np.ones((4, 5), dtype=bool)).any()
    right = np.zeros((5, 5), dtype=bool)
    right[:, 4] = True  # touches the right border: only the column left of it differs from its east
    expected = np.zeros((5, 5), dtype=bool)
    expected[:, 3] = True
    np.testing.assert_array_equal(boundary_map(right), expected)


@pytest.mark.parametrize("side", [2, 3, 5])
def test_square_boundary_has_4_side_pixels(side):
    assert boundary_map(_square(12, 3, 4, side)).sum() == 4 * side


def test_tolerance_is_ceil_of_0008_diagonal():
    assert boundary_tolerance((480, 854)) == 8
    assert boundary_tolerance((480, 880)) == 9
    assert boundary_tolerance((480, 880), bound_th=3) == 3


def test_dilate_disk_is_the_skimage_disk():
    point = np.zeros((15, 15), dtype=bool)
    point[7, 7] = True
    yy, xx = np.mgrid[-7:8, -7:8]
    for radius in (1, 3, 5):
        np.testing.assert_array_equal(dilate_disk(point, radius), xx**2 + yy**2 <= radius**2)
    corner = np.zeros((6, 6), dtype=bool)
    corner[0, 0] = True  # out-of-image neighbours are ignored, not wrapped
    grown = dilate_disk(corner, 2)
    assert grown.sum() == 6 and grown[2, 0] and grown[0, 2] and grown[1, 1] and not grown[2, 2]


def test_f_measure_exact_values():
    gt = _square(40, 5, 5, 4)  # 16 boundary pixels
    assert boundary_f_measure(gt, gt) == 1.0
    extra = gt | _square(40, 30, 30, 2)  # + 8 boundary pixels far from gt: P = 16/24, R = 1
    assert boundary_f_measure(gt, extra, bound_th=2) == pytest.approx(2 * (2 / 3) / (2 / 3 + 1))
    assert boundary_f_measure(extra, gt, bound_th=2) == pytest.approx(0.8)  # symmetric roles
    shifted = np.roll(gt, 3, axis=1)
    assert boundary_f_measure(gt, shifted, bound_th=3) == 1.0
    assert boundary_f_measure(gt, shifted, bound_th=2) < 1.0


def test_f_measure_empty_and_no_boundary_cases():
    empty = np.zeros((10, 10), dtype=bool)
    full = np.ones((10, 10), dtype=bool)
    obj = _square(10, 2, 2, 3)
    assert boundary_f_measure(empty, empty) == 1.0  # neither has a boundary: P = R = 1
    assert boundary_f_measure(full, full) == 1.0  # a full mask has no boundary either
    assert boundary_f_measure(obj, empty) == 0.0  # no predicted boundary: P = 1, R = 0
    assert boundary_f_measure(empty, obj) == 0.0  # no true boundary: P = 0, R = 1


def test_db_statistics_mean_recall_decay():
    mean, recall, decay = db_statistics(np.array([1, 1, 1, 1, 0, 0, 0, 0], dtype=float))
    assert (mean, recall, decay) == (0.5, 0.5, 1.0)
    mean, recall, decay = db_statistics(np.array([0.2, 0.6, 0.9]))
    assert mean == pytest.approx(17 / 30) and recall == pytest.approx(2 / 3)


def test_davis_sequence_scores_excludes_first_and_last_and_voids():
    gt = np.zeros((4, 8, 8), dtype=np.uint8)
    gt[:, 1:4, 1:4] = 1
    gt[:, 5:7, 5:7] = 2
    gt[:, 0, :] = 255  # void: background for the semi-supervised task
    pred = np.where(gt == 255, 0, gt)
    pred[0] = 0  # wrong first and last frames are not scored
    pred[3] = 0
    pred[1:3][pred[1:3] == 2] = 0  # object 2 missed in the scored frames
    scores = davis_sequence_scores("seq", gt, pred)
    assert [o.name for o in scores] == ["seq_1", "seq_2"]
    np.testing.assert_array_equal(scores[0].j, [1.0, 1.0])
    np.testing.assert_array_equal(scores[0].f, [1.0, 1.0])
    np.testing.assert_array_equal(scores[1].j, [0.0, 0.0])
    np.testing.assert_array_equal(scores[1].f, [0.0, 0.0])
    summary = summarize_davis(scores)
    assert list(summary) == list(DAVIS_MEASURES)
    assert summary["J-Mean"] == 0.5 and summary["F-Mean"] == 0.5 and summary["J&F-Mean"] == 0.5
    assert summary["J-Recall"] == 0.5 and summary["J-Decay"] == 0.0


def test_davis_sequence_scores_rejects_unknown_object_and_shape():
    gt = np.zeros((3, 4, 4), dtype=np.uint8)
    gt[:, 0, 0] = 1
    with pytest.raises(ValueError, match="object id 2"):
        davis_sequence_scores("s", gt, np.full_like(gt, 2))
    with pytest.raises(ValueError, match="shape"):
        davis_sequence_scores("s", gt, gt[:2])


def test_confusion_matrix_and_miou():
    gt = np.array([[0, 0, 1, 1, 255]])
    pred = np.array([[0, 1, 1, 1, 0]])
    conf = confusion_matrix(gt, pred, num_classes=3)
    np.testing.assert_array_equal(conf, [[1, 1, 0], [0, 2, 0], [0, 0, 0]])  # 255 ignored
    miou, per_class = mean_iou(conf)
    assert miou == pytest.approx((1 / 2 + 2 / 3) / 2)  # class 2 absent from both: not averaged
    assert np.isnan(per_class[2])
    with pytest.raises(ValueError, match="predicted ids"):
        confusion_matrix(gt, np.full_like(gt, 3), num_classes=3)


def test_pck_exact():
    # Frame 0: joints span a 30 x 40 box (diagonal 50): thresholds 0.1 * 0.6 * 50 = 3 px, 0.2 -> 6 px.
    gt = np.array([[[0, 0], [30, 40], [10, 10]], [[0, 0], [30, 40], [-1, -1]]], dtype=float)
    pred = gt.copy()
    pred[0, 0] += [2, 0]  # 2 px: correct at both
    pred[0, 1] += [3, 4]  # 5 px: correct at 0.2 only
    pred[0, 2] += [0, 7]  # 7 px: wrong at both
    pred[1, 1] += [0, 3]  # 3 px: correct at both (<= threshold)
    pred[1, 2] = [500, 500]  # invisible joint: not counted
    result = pck(pred, gt)
    assert result == {"PCK@0.1": pytest.approx(3 / 5), "PCK@0.2": pytest.approx(4 / 5)}
    with pytest.raises(ValueError, match="N, J, 2"):
        pck(pred[:, :, :1], gt[:, :, :1])


def _reference_f(gt: np.ndarray, pred: np.ndarray, radius: int) -> float:
    """The official formula written plainly: per-pixel seg2bmap loops and scipy's binary dilation."""
    from scipy.ndimage import binary_dilation

    def bmap(seg):
        h, w = seg.shape
        b = np.zeros_like(seg)
        for y in range(h):
            for x in range(w):
                for dy, dx in ((0, 1), (1, 0), (1, 1)):
                    if y + dy < h and x + dx < w and seg[y, x] != seg[y + dy, x + dx]:
                        b[y, x] = True
        return b

    yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    disk = xx**2 + yy**2 <= radius**2
    gb, pb = bmap(gt), bmap(pred)
    n_p, n_g = pb.sum(), gb.sum()
    if n_p == 0 and n_g == 0:
        return 1.0
    if n_p == 0 or n_g == 0:
        return 0.0
    precision = (pb & binary_dilation(gb, disk)).sum() / n_p
    recall = (gb & binary_dilation(pb, disk)).sum() / n_g
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


@pytest.mark.parametrize("seed", range(4))
def test_f_measure_matches_a_plain_reference_on_random_masks(seed):
    rng = np.random.default_rng(seed)
    # Blobby random masks: thresholded smoothed noise.
    noise = rng.normal(size=(2, 30, 37))
    smooth = sum(np.roll(noise, (dy, dx), axis=(1, 2)) for dy in range(-2, 3) for dx in range(-2, 3))
    gt, pred = smooth[0] > 0.5, smooth[1] > 0.5
    for radius in (1, 2, 4):
        assert boundary_f_measure(gt, pred, bound_th=radius) == pytest.approx(_reference_f(gt, pred, radius))

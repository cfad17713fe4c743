"""sample_points: counts, per-entity quotas, points inside masks, grid vs random vs raster, clear errors."""

import numpy as np
import pytest
from visaflow_core.sampling import sample_points


def _masks():
    masks = np.zeros((2, 60, 80), bool)
    masks[0, 5:55, 5:75] = True  # large entity, 3500 px
    masks[1, 20:24, 30:33] = True  # tiny entity, 12 px
    return masks


def _inside(masks, queries, labels):
    x, y = queries[:, 1].astype(int), queries[:, 2].astype(int)
    return masks[labels, y, x].all()


@pytest.mark.parametrize("strategy", ["grid", "random", "raster"])
def test_count_is_exact_with_equal_quota(strategy):
    masks = _masks()
    queries, labels = sample_points(masks, 100, strategy=strategy, return_labels=True)
    assert queries.dtype == np.float32 and queries.shape == (100, 3)
    assert (queries[:, 0] == 0).all()
    # the tiny entity cannot hold 50 points: it gets all 12 pixels, the rest go to the large one
    assert np.bincount(labels).tolist() == [88, 12]
    assert _inside(masks, queries, labels)
    assert len(np.unique(queries[:, 1:], axis=0)) == 100


def test_small_object_not_starved():
    masks = _masks()
    _, labels = sample_points(masks, 10, return_labels=True)
    assert np.bincount(labels).tolist() == [5, 5]


def test_grid_is_regular_and_random_is_seeded():
    mask = np.zeros((1, 40, 40), bool)
    mask[0, 10:30, 10:30] = True
    grid = sample_points(mask, stride=5)
    xs, ys = np.unique(grid[:, 1]), np.unique(grid[:, 2])
    assert len(grid) == 16 and np.allclose(np.diff(xs), 5) and np.allclose(np.diff(ys), 5)
    a = sample_points(mask, 30, strategy="random", seed=3)
    b = sample_points(mask, 30, strategy="random", seed=3)
    c = sample_points(mask, 30, strategy="random", seed=4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_raster_keeps_the_flow_pipelines_points():
    """Golden points of the pipeline's former `grid_points(mask, n)` (visaflow-encode), which "raster" replaced:
    a pixel-aligned lattice (y % s == x % s == s // 2) thinned evenly in raster order."""
    square = np.zeros((20, 24), bool)
    square[3:15, 5:17] = True
    assert sample_points(square, 9, strategy="raster")[:, 1:].tolist() == [
        [6, 6], [10, 6], [14, 6], [6, 10], [10, 10], [14, 10], [6, 14], [10, 14], [14, 14]]
    yy, xx = np.mgrid[:20, :24]
    disk = (yy - 9.5) ** 2 + (xx - 11) ** 2 < 30
    assert sample_points(disk, 6, strategy="raster")[:, 1:].tolist() == [
        [7, 7], [13, 7], [10, 10], [13, 10], [7, 13], [13, 13]]
    line = np.zeros((20, 24), bool)
    line[4, 2:9] = True
    assert sample_points(line, 5, strategy="raster")[:, 1:].tolist() == [[2, 4], [4, 4], [5, 4], [6, 4], [8, 4]]
    assert len(sample_points(line, 50, strategy="raster")) == 7  # a small mask gives all its pixels
    with pytest.raises(ValueError, match="raster"):
        sample_points(line, stride=4, strategy="raster")


def test_stride_keeps_thin_masks():
    masks = _masks()
    queries, labels = sample_points(masks, stride=10, return_labels=True)
    assert (labels == 1).sum() >= 1 and _inside(masks, queries, labels)


def test_empty_masks_are_skipped_and_all_empty_rejected():
    masks = np.zeros((3, 20, 20), bool)
    masks[1, 5:10, 5:10] = True
    _, labels = sample_points(masks, 8, return_labels=True)
    assert set(labels.tolist()) == {1}
    with pytest.raises(ValueError, match="every mask is empty"):
        sample_points(np.zeros((2, 20, 20), bool), 8)


def test_bad_arguments():
    masks = _masks()
    with pytest.raises(TypeError, match="bool"):
        sample_points(masks.astype(np.uint8), 10)
    with pytest.raises(ValueError, match="exactly one"):
        sample_points(masks, 10, stride=4)
    with pytest.raises(ValueError, match="smaller than"):
        sample_points(masks, 1)
    with pytest.raises(ValueError, match="strategy"):
        sample_points(masks, 10, strategy="poisson")

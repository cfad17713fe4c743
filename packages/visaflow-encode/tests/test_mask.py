"""Eq. 1 / Eq. 2: fast paths equal the naive definitions bit for bit; edge cases and saturation."""

import numpy as np
import pytest
from visaflow_encode import amplification_mask, modulate
from visaflow_encode.mask import amplification_mask_naive, benchmark, modulate_naive


@pytest.mark.parametrize("seed,radius", [(0, 0.0), (1, 1.0), (2, 2.5), (3, 4.0), (4, 7.3)])
def test_fast_mask_equals_naive_on_random_tracks(seed, radius):
    rng = np.random.default_rng(seed)
    t, n, h, w = 3, 40, 23, 31
    points = (rng.random((t, n, 2)) * np.array([w + 10, h + 10]) - 5).astype(np.float32)  # some off the image
    points[0, :10] = rng.integers(0, 20, (10, 2))  # integer positions: disk boundaries land on pixel centres
    visible = rng.random((t, n)) < 0.8
    fast = amplification_mask(points, visible, (h, w), radius)
    naive = amplification_mask_naive(points, visible, (h, w), radius)
    assert fast.dtype == np.float32 and fast.shape == (t, h, w)
    assert np.array_equal(fast, naive)
    assert set(np.unique(fast)) <= {0.0, 1.0}
    as_bool = amplification_mask(points, visible, (h, w), radius, bool)
    assert as_bool.dtype == bool and np.array_equal(as_bool, fast == 1)


def test_mask_matches_the_definition_by_hand():
    points = np.array([[[5.0, 4.0], [0.5, 0.5]]], np.float32)
    m = amplification_mask(points, np.array([[True, False]]), (9, 11), 2.0)[0]
    # ||(x, y) - (5, 4)|| <= 2 with integer pixel centres: 13 pixels, including (7, 4) and (5, 6) on the circle
    assert m.sum() == 13 and m[4, 7] == 1 and m[6, 5] == 1 and m[6, 6] == 0
    assert m[0, 0] == 0  # the invisible point lights nothing


def test_mask_radius_zero_lights_only_exact_pixel_centres():
    m = amplification_mask(np.array([[[3.0, 2.0], [4.5, 1.0]]], np.float32), np.ones((1, 2), bool), (5, 6), 0.0)[0]
    assert m.sum() == 1 and m[2, 3] == 1


def test_mask_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\(T, N, 2\)"):
        amplification_mask(np.zeros((4, 2)), np.ones((4,), bool), (8, 8), 2)
    with pytest.raises(ValueError, match="visible"):
        amplification_mask(np.zeros((1, 4, 2)), np.ones((1, 3), bool), (8, 8), 2)
    with pytest.raises(ValueError, match="radius"):
        amplification_mask(np.zeros((1, 4, 2)), np.ones((1, 4), bool), (8, 8), -1)
    with pytest.raises(ValueError, match="NaN"):
        amplification_mask(np.full((1, 1, 2), np.nan), np.ones((1, 1), bool), (8, 8), 1)
    # a NaN point marked invisible is fine (lost track)
    assert amplification_mask(np.full((1, 1, 2), np.nan), np.zeros((1, 1), bool), (8, 8), 1).sum() == 0


@pytest.mark.parametrize("alpha", [0.0, 0.37, 1.0, 2.5])
def test_fast_modulation_equals_naive(alpha):
    rng = np.random.default_rng(7)
    frames = rng.integers(0, 256, (2, 13, 17, 3), dtype=np.uint8)
    mask = (rng.random((2, 13, 17)) < 0.4).astype(np.float32)
    fast, naive = modulate(frames, mask, alpha), modulate_naive(frames, mask, alpha)
    assert fast.dtype == np.float32 and fast.shape == frames.shape
    assert np.array_equal(fast, naive)
    assert np.array_equal(modulate(frames, mask.astype(bool), alpha), fast)
    out = np.full(frames.shape, -1.0, np.float32)  # written in place, every value
    assert modulate(frames, mask.astype(bool), alpha, out=out) is out and np.array_equal(out, naive)


def test_modulation_saturates_at_255_and_keeps_context():
    frames = np.array([[[[200, 100, 0], [50, 255, 128]]]], np.uint8)  # (1, 1, 2, 3)
    mask = np.array([[[1.0, 0.0]]], np.float32)
    out = modulate(frames, mask, 1.0)
    assert out[0, 0, 0].tolist() == [255.0, 200.0, 0.0]  # 400 clips to 255
    assert out[0, 0, 1].tolist() == [50.0, 255.0, 128.0]  # outside the mask: unchanged
    assert modulate(frames, mask, 0.0).tolist() == frames.astype(np.float32).tolist()


def test_modulation_rejects_bad_input():
    frames = np.zeros((1, 4, 4, 3), np.uint8)
    with pytest.raises(ValueError, match="uint8"):
        modulate(frames.astype(np.float32), np.zeros((1, 4, 4)), 1.0)
    with pytest.raises(ValueError, match="mask must be"):
        modulate(frames, np.zeros((1, 4, 5)), 1.0)
    with pytest.raises(ValueError, match="binary"):
        modulate(frames, np.full((1, 4, 4), 0.5), 1.0)
    with pytest.raises(ValueError, match="alpha"):
        modulate(frames, np.zeros((1, 4, 4)), -0.5)
    with pytest.raises(ValueError, match="out must be"):
        modulate(frames, np.zeros((1, 4, 4)), 1.0, out=np.zeros((1, 4, 4, 3), np.float64))


def test_benchmark_reports_identical_outputs():
    result = benchmark(size=(32, 32), num_points=64, num_frames=2, repeats=1)
    assert result["identical"] is True
    assert result["mask_fast_s"] > 0 and result["mask_naive_s"] > 0 and result["mask_speedup"] > 0

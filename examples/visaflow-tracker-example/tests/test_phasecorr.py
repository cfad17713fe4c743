"""The example tracker follows a known global translation, through the plugin registry."""

import numpy as np
from visaflow_core import registry


def _shifted_video(shift=(3.0, -2.0), frames=6, size=96, seed=0):
    rng = np.random.default_rng(seed)
    import cv2

    noise = cv2.GaussianBlur(rng.standard_normal((size * 2, size * 2, 3)).astype(np.float32), (0, 0), 1)
    base = np.clip(128 + 60 * noise / noise.std(), 0, 255).astype(np.uint8)
    video = []
    for t in range(frames):
        m = np.array([[1, 0, shift[0] * t - size / 2], [0, 1, shift[1] * t - size / 2]], np.float32)
        video.append(cv2.warpAffine(base, m, (size, size)))
    return np.stack(video)


def test_phasecorr_follows_translation():
    video = _shifted_video()
    queries = np.array([[0, 40.0, 40.0], [0, 50.0, 60.0]], np.float32)
    tracks = registry.create("tracker", "phasecorr").track(video, queries)
    expected = queries[None, :, 1:] + np.arange(len(video))[:, None, None] * np.array([3.0, -2.0])
    assert tracks.points.shape == (len(video), 2, 2)
    assert np.abs(tracks.points - expected).max() < 0.5
    assert tracks.visible.all()

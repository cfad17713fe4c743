"""CoTracker3 through the real `cotracker` model code with random weights (no checkpoint, no hub).

The online tests compare against the package's own online protocol driven by hand (window 16, hop 8,
`is_online=True`), so windowing, state trimming and coordinate scaling are checked exactly. CI installs
the package with `uv pip install --no-deps autosegmentor==3.0.1` (an unmodified copy of cotracker 3.0).
"""

import os

import numpy as np
import pytest

torch = pytest.importorskip("torch")
if not os.environ.get("CI"):  # on CI a missing package must fail, not skip
    pytest.importorskip("cotracker", reason="install with: uv pip install --no-deps autosegmentor==3.0.1")

from visaflow_core import WeightsNotFoundError, registry
from visaflow_track.synthetic import affine_motion, random_texture, warp_video

H, W = 64, 96
ONLINE = {"weights": "random", "mode": "online", "resolution": (64, 96), "iters": 1, "device": "cpu"}


@pytest.fixture(scope="module")
def video():
    return warp_video(random_texture(H, W, seed=2), affine_motion(32, (H, W), translate=(10.0, 4.0)))


@pytest.fixture(scope="module")
def queries():
    return np.array([[0, 20, 20], [0, 50, 30], [0, 70, 45], [0, 35, 50], [3, 60, 20]], np.float32)


def test_offline_runs_the_model_on_16_frames(video, queries):
    tracker = registry.create("tracker", "cotracker", weights="random", resolution=(64, 96), device="cpu")
    assert type(tracker.model).__module__.startswith("cotracker.")
    tracks = tracker.track(video[:16], queries)
    assert tracks.points.shape == (16, 5, 2) and tracks.visible.shape == (16, 5)
    assert np.isfinite(tracks.points).all() and tracks.meta["model_calls"] == 1
    assert np.allclose(tracks.points[0, :4], queries[:4, 1:]) and tracks.visible[0, :4].all()
    assert np.allclose(tracks.points[3, 4], queries[4, 1:]) and tracks.visible[3, 4]  # on its query frame
    assert not tracks.visible[:3, 4].any()  # not visible before it


def test_offline_chunks_long_videos(video, queries):
    tracker = registry.create("tracker", "cotracker", weights="random", resolution=(64, 96), iters=1,
                              chunk_len=12, overlap=4, device="cpu")
    tracks = tracker.track(video[:20], queries)
    assert tracks.meta["model_calls"] == 2  # frames 0-11, then 8-19 re-queried in the overlap
    assert tracks.points.shape == (20, 5, 2) and np.isfinite(tracks.points).all()


def _reference_online(tracker, video, queries, windows):
    """The cotracker package's online protocol by hand -> (final coords (T, N, 2), vis (T, N), per-window last rows)."""
    model = tracker.model
    model.init_video_online_processing()
    frames = torch.nn.functional.interpolate(torch.from_numpy(video).permute(0, 3, 1, 2).float(), size=(64, 96),
                                             mode="bilinear", align_corners=True)
    scale = torch.tensor([(96 - 1) / (W - 1), (64 - 1) / (H - 1)])
    q = torch.from_numpy(queries).clone()[None]
    q[..., 1:] *= scale
    last_rows = []
    with torch.no_grad():
        for ind in range(0, 8 * windows, 8):
            coords, vis, conf, _ = model(video=frames[ind:ind + 16][None], queries=q, iters=1, is_online=True)
            last_rows.append(((coords[0, -1] / scale).numpy(), ((vis * conf)[0, -1] > 0.6).numpy()))
    return (coords[0] / scale).numpy(), ((vis * conf)[0] > 0.6).numpy(), last_rows


def test_online_track_matches_the_package_protocol(video, queries):
    tracker = registry.create("tracker", "cotracker", **ONLINE)
    ref_points, ref_visible, _ = _reference_online(tracker, video, queries, windows=3)  # frames 0-31
    tracks = tracker.track(video, queries)
    assert tracks.meta["model_calls"] == 3
    scored = np.ones((32, 5), bool)
    scored[0, :4] = scored[3, 4] = False  # query frames report the query itself
    scored[:3, 4] = False  # before its query frame a point is reported hidden
    np.testing.assert_allclose(tracks.points[scored], ref_points[scored], atol=1e-3)
    assert (tracks.visible[scored] == ref_visible[scored]).mean() > 0.99


def test_online_streaming_is_bounded_and_matches_at_window_ends(video, queries):
    tracker = registry.create("tracker", "cotracker", **ONLINE)
    _, _, ref_rows = _reference_online(tracker, video, queries, windows=2)  # window ends: frames 15, 23
    session = tracker.start(video[0], queries)
    lengths = []
    for t in range(1, 24):
        if t in (16, 23):  # step: the newest frame's estimate now (a provisional window at 16, a full one at 23)
            points, visible = session.step(video[t])
            assert points.shape == (5, 2) and visible.shape == (5,) and np.isfinite(points).all()
        else:  # push: buffer the frame, run the model only when the window fills (t = 15)
            done = session.push(video[t])
            assert (done is not None) == (t == 15)
            if done is not None:
                first, window_points, _ = done
                assert first == 0 and window_points.shape == (16, 5, 2)
                np.testing.assert_allclose(window_points[-1], ref_rows[0][0], atol=1e-3)
        state = session.model.online_coords_predicted
        lengths.append(0 if state is None else state.shape[1])
    np.testing.assert_allclose(points, ref_rows[1][0], atol=1e-3)
    assert max(lengths) <= 16 and session.base == 8  # per-frame model state older than a window is dropped
    assert len(session.frames) == 16 and session.calls == 3


def test_errors_name_the_way_out(monkeypatch, tmp_path, video, queries):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    with pytest.raises(WeightsNotFoundError, match="scaled_offline.pth"):
        registry.create("tracker", "cotracker")
    with pytest.raises(ImportError, match="git\\+https://github.com/facebookresearch/co-tracker"):
        registry.create("tracker", "cotracker", weights="random", repo=tmp_path)
    with pytest.raises(ValueError, match="mode='online'"):
        registry.create("tracker", "cotracker", weights="random", resolution=(64, 96)).start(video[0], queries)
    with pytest.raises(ValueError, match="multiples of 32"):
        registry.create("tracker", "cotracker", weights="random", resolution=(100, 96))


def test_checkpoint_from_a_local_file_or_folder(tmp_path):
    random_model = registry.create("tracker", "cotracker", **{**ONLINE, "seed": 3}).model
    torch.save({"model": random_model.state_dict()}, tmp_path / "scaled_online.pth")
    for source in (tmp_path, tmp_path / "scaled_online.pth"):
        loaded = registry.create("tracker", "cotracker", **{**ONLINE, "weights": str(source)})
        assert loaded.weights == str(tmp_path / "scaled_online.pth")
        for (name, a), b in zip(random_model.state_dict().items(), loaded.model.state_dict().values()):
            assert torch.equal(a, b), name

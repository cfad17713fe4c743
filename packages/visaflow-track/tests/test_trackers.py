"""lk and static trackers on textured frames with known motion and ground truth; streaming == offline;
queries with t > 0; bad input."""

import numpy as np
import pytest
from visaflow_core import Tracker, registry
from visaflow_track import sample_points, tapvid_metrics
from visaflow_track.synthetic import affine_motion, moving_occluder, random_texture, warp_points, warp_video

H, W, T = 128, 160, 16


@pytest.fixture(scope="module")
def texture():
    return random_texture(H, W, seed=0)


@pytest.fixture(scope="module")
def queries():
    mask = np.zeros((1, H, W), bool)
    mask[0, 28:100, 36:124] = True
    return sample_points(mask, 200)


def _motion(texture, queries, **kw):
    m = affine_motion(T, (H, W), **kw)
    return warp_video(texture, m), warp_points(queries[:, 1:], m)


@pytest.mark.parametrize("motion", [{"translate": (14.0, -9.0)}, {"rotate_deg": 15.0}, {"scale": 1.25},
                                    {"translate": (6.0, 4.0), "rotate_deg": -8.0, "scale": 0.9}],
                         ids=["translation", "rotation", "scaling", "affine"])
def test_lk_follows_known_motion(texture, queries, motion):
    video, gt = _motion(texture, queries, **motion)
    tracks = registry.create("tracker", "lk").track(video, queries)
    assert tracks.points.shape == (T, len(queries), 2) and tracks.points.dtype == np.float32
    m = tapvid_metrics(gt, np.ones(gt.shape[:2], bool), tracks.points, tracks.visible)
    assert m["delta_avg"] > 0.95, m
    assert m["pts_within_1"] > 0.9, m
    assert m["occlusion_accuracy"] > 0.97, m


def test_lk_occlusion_by_moving_patch(texture, queries):
    video, gt = _motion(texture, queries, translate=(6.0, 0.0))
    video, gt_vis = moving_occluder(video, gt, box=(40, 40), start=(-40.0, 44.0), velocity=(9.0, 0.0))
    assert (~gt_vis).sum() > 200  # the patch really hides points
    tracks = registry.create("tracker", "lk").track(video, queries)
    m = tapvid_metrics(gt, gt_vis, tracks.points, tracks.visible)
    hidden = ~gt_vis
    # occluded points are reported occluded, and found again once the patch has passed
    assert (~tracks.visible[hidden]).mean() > 0.85
    assert m["occlusion_accuracy"] > 0.9 and m["delta_avg"] > 0.9, m
    static = registry.create("tracker", "static").track(video, queries)
    assert tapvid_metrics(gt, gt_vis, static.points, static.visible)["average_jaccard"] < m["average_jaccard"]


def test_lk_backward_check_every_k_frames_still_follows_motion_and_occlusion(texture, queries):
    video, gt = _motion(texture, queries, translate=(6.0, 0.0))
    video, gt_vis = moving_occluder(video, gt, box=(40, 40), start=(-40.0, 44.0), velocity=(9.0, 0.0))
    sparse = registry.create("tracker", "lk", fb_every=3).track(video, queries)
    m = tapvid_metrics(gt, gt_vis, sparse.points, sparse.visible)
    assert (~sparse.visible[~gt_vis]).mean() > 0.85  # the NCC check alone still catches the occluder
    assert m["occlusion_accuracy"] > 0.9 and m["delta_avg"] > 0.9, m
    with pytest.raises(ValueError, match="fb_every"):
        registry.create("tracker", "lk", fb_every=0)


def _step_motion(speed: float, still: int = 6) -> np.ndarray:
    """Affine matrices (T, 2, 3): still for `still` frames, then `speed` px per frame (0.8, -0.6) x speed."""
    m = np.tile(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), (T, 1, 1))
    moved = np.maximum(np.arange(T) - still, 0) * speed
    m[:, 0, 2], m[:, 1, 2] = 0.8 * moved, -0.6 * moved
    return m


def test_lk_slow_points_first_changes_nothing_for_fast_points_and_follows_a_sudden_start(texture, queries):
    plain = registry.create("tracker", "lk", slow_max_level=3)  # the option off: every point gets the full pyramid
    fast_video, fast_gt = _motion(texture, queries, translate=(-3.0 * (T - 1), 1.5 * (T - 1)))  # 3.4 px a frame
    default, off = registry.create("tracker", "lk").track(fast_video, queries), plain.track(fast_video, queries)
    # every point moves more than slow_speed (2 px) in every step: the full pyramid, bit for bit the plain result
    assert np.array_equal(default.points, off.points) and np.array_equal(default.visible, off.visible)
    assert tapvid_metrics(fast_gt, np.ones(fast_gt.shape[:2], bool), default.points, default.visible)["delta_avg"] > 0.95
    # still, then 10 px a frame: the slow points' shallow pass fails at the start and the full pyramid takes them
    m = _step_motion(10.0, still=11)
    video, gt = warp_video(texture, m), warp_points(queries[:, 1:], m)
    everything = np.ones(gt.shape[:2], bool)
    for tracker in (registry.create("tracker", "lk"), plain):
        tracks = tracker.track(video, queries)
        metrics = tapvid_metrics(gt, everything, tracks.points, tracks.visible)
        assert metrics["delta_avg"] > 0.95 and metrics["pts_within_1"] > 0.9, metrics
    with pytest.raises(ValueError, match="slow_speed"):
        registry.create("tracker", "lk", slow_speed=-1.0)
    with pytest.raises(ValueError, match="slow_max_level"):
        registry.create("tracker", "lk", slow_max_level=-1)


def test_lk_skips_still_points_and_failed_searches_with_the_same_result(texture, queries):
    """A static textured scene, a region moving 1 px a frame and a box sliding over the scene: the still points and
    the re-searches of hidden points in unchanged regions are skipped, and the tracks equal tracking everything."""
    video = np.stack([texture] * T)
    for t in range(T):  # a slow strip: its points stay slow (<= 2 px) but their neighbourhood changes
        video[t, 30:42, 40:120] = np.roll(texture[30:42, 40:120], t, axis=1)
    gt = np.repeat(queries[None, :, 1:], T, axis=0)
    video, _ = moving_occluder(video, gt, box=(20, 20), start=(20.0, 75.0), velocity=(6.0, 0.0))
    video[T // 2:, 100:110, 20:30] = 0  # a square that appears and stays: lost points whose region then stops changing
    for options in ({}, {"fb_every": 2}, {"reseed": True}):
        fast, plain = (registry.create("tracker", "lk", skip_still=skip, **options).track(video, queries)
                       for skip in (True, False))
        assert np.array_equal(fast.points, plain.points) and np.array_equal(fast.visible, plain.visible), options
        assert fast.meta["still_steps"] > 0 and plain.meta["still_steps"] == 0
        if not options:  # the defaults: most point-steps skipped, and re-searches too
            assert fast.meta["still_steps"] > 0.3 * len(queries) * (T - 1)
            assert fast.meta["searches_skipped"] > 0 and (~fast.visible).any()


def test_lk_object_moving_over_static_background(texture):
    obj = random_texture(40, 40, seed=7)
    video = np.stack([texture] * T)
    for t in range(T):
        video[t, 44:84, 30 + 4 * t:70 + 4 * t] = obj
    masks = np.zeros((2, H, W), bool)
    masks[0, 44:84, 30:70] = True
    masks[1, 30:100, 10:150] = ~masks[0, 30:100, 10:150]
    queries, labels = sample_points(masks, 300, return_labels=True)
    gt = np.repeat(queries[None, :, 1:], T, axis=0)
    gt[:, labels == 0, 0] += 4.0 * np.arange(T)[:, None]
    x0 = 30 + 4 * np.arange(T)[:, None]
    under = (gt[..., 0] > x0 - 0.5) & (gt[..., 0] < x0 + 39.5) & (gt[..., 1] > 43.5) & (gt[..., 1] < 83.5)
    gt_vis = ~(under & (labels == 1)[None])
    tracks = registry.create("tracker", "lk").track(video, queries)
    on_object = tapvid_metrics(gt[:, labels == 0], gt_vis[:, labels == 0], tracks.points[:, labels == 0],
                               tracks.visible[:, labels == 0])
    background = tapvid_metrics(gt[:, labels == 1], gt_vis[:, labels == 1], tracks.points[:, labels == 1],
                                tracks.visible[:, labels == 1])
    # points near the object's edge mix two motions (measured 0.88 / 0.89 delta_avg, see README)
    assert on_object["delta_avg"] > 0.8 and background["delta_avg"] > 0.8, (on_object, background)
    inner = (labels == 0) & (np.abs(queries[:, 1] - 50) < 8) & (np.abs(queries[:, 2] - 64) < 8)
    assert np.abs(tracks.points[:, inner] - gt[:, inner]).max() < 0.25


def test_lk_reseeding_keeps_points_on_the_region(texture, queries):
    video, gt = _motion(texture, queries, translate=(6.0, 0.0))
    video, _ = moving_occluder(video, gt, box=(40, 40), start=(-40.0, 44.0), velocity=(9.0, 0.0))
    plain = registry.create("tracker", "lk").track(video, queries)
    reseeded = registry.create("tracker", "lk", reseed=True, reseed_after=2).track(video, queries)
    assert reseeded.meta["reseeded"] > 0 and plain.meta["reseeded"] == 0
    assert reseeded.visible.sum() > plain.visible.sum()
    region = queries[:, 1:].min(0) - 2, queries[:, 1:].max(0) + 8  # the textured region, moved 6 px right
    pts = reseeded.points[reseeded.visible]  # a few may land on the occluder, which is inside the region too
    assert ((pts >= region[0]) & (pts <= region[1])).all(1).mean() > 0.97


@pytest.mark.parametrize("name,options", [("lk", {}), ("lk", {"reseed": True}), ("static", {})])
def test_streaming_equals_offline(texture, queries, name, options):
    video, _ = _motion(texture, queries, translate=(10.0, 5.0), rotate_deg=5.0)
    tracker = registry.create("tracker", name, **options)
    assert isinstance(tracker, Tracker)
    offline = tracker.track(video, queries)
    session = tracker.start(video[0], queries)
    assert np.array_equal(session.points, offline.points[0]) and np.array_equal(session.visible, offline.visible[0])
    for t in range(1, T):
        points, visible = session.step(video[t])
        assert np.array_equal(points, offline.points[t]) and np.array_equal(visible, offline.visible[t])


def test_session_state_does_not_grow(texture, queries):
    session = registry.create("tracker", "lk").start(texture, queries)
    sizes = []
    for t in range(40):
        session.step(np.roll(texture, t % 5, axis=1))
        sizes.append(sum(v.nbytes for v in vars(session).values() if isinstance(v, np.ndarray)))
    assert len(set(sizes)) == 1


@pytest.mark.parametrize("name", ["lk", "static"])
def test_late_queries_start_at_their_frame(texture, name):
    video, _ = _motion(texture, np.zeros((1, 3), np.float32), translate=(8.0, 0.0))
    queries = np.array([[0, 60, 60], [5, 70.0, 50.0]], np.float32)
    tracks = registry.create("tracker", name).track(video, queries)
    assert not tracks.visible[:5, 1].any() and tracks.visible[5:, 1].all()
    assert np.allclose(tracks.points[:6, 1], [70.0, 50.0])
    if name == "lk":  # after its start it moves with the content, 8/15 px per frame
        assert abs(tracks.points[-1, 1, 0] - (70.0 + 8.0 * 10 / 15)) < 0.5


def test_bad_input_gives_clear_errors(texture, queries):
    lk = registry.create("tracker", "lk")
    video = np.stack([texture, texture])
    with pytest.raises(TypeError, match="uint8"):
        lk.track(video.astype(np.float32), queries)
    with pytest.raises(ValueError, match="at least 2 frames"):
        lk.track(video[:1], queries)
    with pytest.raises(ValueError, match="outside the 160x128 frame"):
        lk.track(video, np.array([[0, 170.0, 10.0]], np.float32))
    with pytest.raises(ValueError, match="queries are empty"):
        lk.track(video, np.zeros((0, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        lk.track(video, np.zeros((4, 2), np.float32))
    with pytest.raises(ValueError, match="frame indices"):
        lk.track(video, np.array([[2, 10.0, 10.0]], np.float32))
    session = lk.start(texture, queries)
    with pytest.raises(ValueError, match="session started at 128x160"):
        session.step(texture[:64])
    with pytest.raises(ValueError, match="odd"):
        registry.create("tracker", "lk", win_size=20)

"""`visaflow_encode.probe`: target assembly, the episode split and probes on synthetic CALVIN data."""

from __future__ import annotations

import numpy as np
import pytest
from visaflow_encode import probe as P


def write_square_calvin(root, episodes: int = 8, t: int = 16, size: int = 32, seed: int = 0):
    """CALVIN-layout root/training whose frames show a red square at the red block's (x, y) in scene_obs
    (x, y uniform in [-0.5, 0.5], moving within an episode) and robot_obs[0] = the square's brightness."""
    rng = np.random.default_rng(seed)
    split = root / "training"
    split.mkdir(parents=True)
    ranges, frame = [], 0
    for _ in range(episodes):
        xy = rng.uniform(-0.5, 0.5, 2)
        for _ in range(t):
            xy = np.clip(xy + rng.normal(0, 0.05, 2), -0.5, 0.5)
            img = np.full((size, size, 3), 90, np.uint8)
            col, row = ((xy + 0.5) * (size - 8)).astype(int)
            bright = rng.uniform(150, 255)
            img[row:row + 8, col:col + 8] = (bright, 20, 20)
            robot = np.zeros(15, np.float32)
            robot[0] = bright
            scene = np.zeros(24, np.float32)
            scene[6:8] = xy
            np.savez(split / f"episode_{frame:07d}.npz", rgb_static=img, robot_obs=robot, scene_obs=scene)
            frame += 1
        ranges.append((frame - t, frame - 1))
    np.save(split / "ep_start_end_ids.npy", np.array(ranges))
    return root


class PixelEncoder:
    """A stand-in encoder: 8x8 grid of 4x4 raw-pixel patches (no CLS), tokens (T, 64, 48)."""

    def encode(self, frames):
        return P.pixel_tokens(frames, size=32, patch=4)


def test_target_assembly_shapes_and_order():
    robot = np.arange(15, dtype=np.float32)[None].repeat(2, 0)
    robot[:, 3:6] = [0.0, np.pi / 2, np.pi]
    r = P.robot_targets(robot)
    assert r.shape == (2, 18) == (2, len(P.ROBOT_NAMES))
    np.testing.assert_allclose(r[0, 3:9], [0, 1, 1, 0, 0, -1], atol=1e-7)  # sin, cos per angle
    np.testing.assert_array_equal(r[0, [0, 1, 2, 9, 17]], [0, 1, 2, 6, 14])
    scene = np.arange(24, dtype=np.float64)[None]
    s = P.scene_targets(scene)
    assert s.shape == (1, 33) == (1, len(P.SCENE_NAMES))
    np.testing.assert_array_equal(s[0, list(P.BLOCK_XYZ_COLUMNS)], P.blocks_xyz(scene)[0])
    np.testing.assert_array_equal(P.blocks_xyz(scene)[0], [6, 7, 8, 12, 13, 14, 18, 19, 20])
    with pytest.raises(ValueError, match=r"\(N, 15\)"):
        P.robot_targets(np.zeros((2, 14)))


def test_split_is_by_episode_and_seeded():
    episode = np.repeat(np.arange(10), 5)
    train, val, test = P.split_episodes(episode, 0.2, 0.2, seed=3)
    assert not (train & val).any() and not (train & test).any() and not (val & test).any()
    assert (train | val | test).all()
    sets = [set(episode[m]) for m in (train, val, test)]
    assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])
    assert len(sets[2]) == 2 and len(sets[1]) == 2
    again = P.split_episodes(episode, 0.2, 0.2, seed=3)
    assert all((a == b).all() for a, b in zip((train, val, test), again))
    with pytest.raises(ValueError, match="at least 3 episodes"):
        P.split_episodes(np.zeros(4, int))


def test_pixel_tokens_and_coordinates():
    frames = np.zeros((1, 64, 64, 3), np.uint8)
    frames[0, :8, 56:] = 255  # top-right corner
    tok = P.pixel_tokens(frames, size=32, patch=4)
    assert tok.shape == (1, 64, 48) and tok.dtype == np.float32
    assert tok[0, 7].min() == 1.0 and tok[0, :7].max() == 0.0  # raster order: token 7 = row 0, last column
    coords = P.token_coordinates(65)
    assert coords.shape == (65, 2) and (coords[0] == 0).all() and coords[1, 0] < 0 and coords[8, 0] > 0


def test_load_accepts_dir_or_training_and_explains_missing_data(tmp_path):
    root = write_square_calvin(tmp_path / "d", episodes=3, t=4)
    a = P.load_probe_data([root], stride=2)
    b = P.load_probe_data([root / "training"], stride=2)
    assert a.frames.shape == (6, 32, 32, 3) and (a.frames == b.frames).all() and a.episode.tolist() == [0, 0, 1, 1, 2, 2]
    assert len(P.load_probe_data([root], stride=1, max_frames=5).frames) == 5
    with pytest.raises(FileNotFoundError, match="visaflow data generate"):
        P.split_folder(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="ep_start_end_ids.npy"):
        P.split_folder(tmp_path)


@pytest.mark.parametrize("kind", P.PROBES)
def test_probe_report_and_the_attention_probe_reads_the_square(tmp_path, kind):
    import torch

    torch.set_num_threads(1)
    roots = [write_square_calvin(tmp_path / "a", episodes=6, seed=0), write_square_calvin(tmp_path / "b", episodes=4, seed=1)]
    report = P.probe_encoder(PixelEncoder(), roots, stride=1, seed=0, probe=kind, pixels=32, pixel_patch=4)
    assert set(report["r2"]) == set(report["baseline_r2"]) == set(P.GROUPS)
    assert report["n_train"] + report["n_val"] + report["n_test"] == 160 and report["n_test"] == 32
    eps = report["episodes"]
    assert len(eps["test"]) == 2 and not (set(eps["train"]) | set(eps["val"])) & set(eps["test"])
    assert report["probe"]["kind"] == kind and report["encoder"]["tokens"] == [64, 48]
    # only red_x, red_y vary in the scene and the square's brightness in the robot state
    scored = [k for k, v in report["baseline_r2_per_dim"].items() if v is not None]
    assert scored == ["tcp_x", "red_x", "red_y"]
    assert report["baseline_r2"]["blocks_xyz"] == report["baseline_r2"]["scene_obs"]
    if kind == "attention":  # a soft argmax over tokens finds the square; ridge on 96 frames does not (R^2 < 0)
        assert report["baseline_r2"]["blocks_xyz"] > 0.5, report["baseline_r2_per_dim"]
        assert report["r2"]["blocks_xyz"] > 0.5, report["r2_per_dim"]


def test_block_angles_are_folded_to_the_shared_symmetry():
    scene = np.zeros((3, 24))
    scene[:, 11] = [0.3, 0.3 + np.pi / 2, 0.3 - np.pi]  # red yaw: a cube looks the same in all three
    s = P.scene_targets(scene)
    yaw = [P.SCENE_NAMES.index("red_yaw_x4_sin"), P.SCENE_NAMES.index("red_yaw_x4_cos")]
    np.testing.assert_allclose(s[1:, yaw], s[[0, 0], :][:, yaw], atol=1e-9)
    np.testing.assert_allclose(s[0, yaw], [np.sin(1.2), np.cos(1.2)])
    floor = P.resolution(len(P.ROBOT_NAMES) + len(P.SCENE_NAMES))
    assert floor[len(P.ROBOT_NAMES) + yaw[0]] == pytest.approx(0.03 * P.BLOCK_ANGLE_FOLD)


def test_ridge_chooses_alpha_per_target():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 4, 10)).astype(np.float32)
    signal = x.reshape(300, -1) @ rng.normal(size=40)
    y = np.stack([signal, rng.normal(size=300)], axis=1)  # a clean linear target and pure noise
    y = (y - y.mean(0)) / y.std(0)
    tr, va, te = slice(0, 200), slice(200, 250), slice(250, 300)
    pred, info = P.fit_ridge(x[tr], y[tr], x[va], y[va], x[te], np.array([True, True]))
    lo, hi = info["alpha_range"]
    assert hi / lo > 100  # the noise target is shrunk hard, the clean one barely
    r2 = P.r2_per_dim(y[te], pred, np.array([True, True]))
    assert r2[0] > 0.95 and r2[1] < 0.1

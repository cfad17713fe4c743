import numpy as np
import pytest
from visaflow_core import Clip, Detection, EntitySegmentation, Tracks, WeightsNotFoundError, resolve_weights
from visaflow_core.contracts import check_queries, check_video
from visaflow_core.video import VideoError, VideoWriter, iter_frames, read_video, video_info, write_video


@pytest.fixture
def moving_square():
    video = np.zeros((12, 64, 80, 3), np.uint8)
    for t in range(12):
        video[t, 20:36, 4 * t : 4 * t + 16] = (200, 60, 30)
    return video


@pytest.mark.parametrize("suffix", [".mp4", ".webm"])
def test_video_roundtrip(tmp_path, moving_square, suffix):
    path = write_video(tmp_path / f"clip{suffix}", moving_square, fps=12)
    decoded = read_video(path)
    assert decoded.shape == moving_square.shape and decoded.dtype == np.uint8
    # lossy codecs: the square must still be where it was drawn
    assert np.abs(decoded.astype(int) - moving_square.astype(int)).mean() < 8
    assert video_info(path)["fps"] == pytest.approx(12)
    assert len(list(iter_frames(path, stride=3))) == 4
    assert read_video(path, max_frames=5).shape[0] == 5


def test_odd_sizes_are_padded(tmp_path):
    frames = np.full((3, 33, 35, 3), 128, np.uint8)
    assert read_video(write_video(tmp_path / "odd.mp4", frames)).shape == (3, 34, 36, 3)


def test_corrupt_and_missing_videos_raise_video_error(tmp_path):
    bad = tmp_path / "bad.webm"
    bad.write_bytes(b"\x1a\x45\xdf\xa3" + b"not a real stream" * 50)
    with pytest.raises(VideoError, match="bad.webm"):
        read_video(bad)
    with pytest.raises(VideoError, match="not found"):
        read_video(tmp_path / "missing.mp4")


def test_writer_failure_leaves_no_file(tmp_path):
    path = tmp_path / "torn.mp4"
    with pytest.raises(RuntimeError), VideoWriter(path) as writer:
        writer.write(np.zeros((16, 16, 3), np.uint8))
        raise RuntimeError("crash mid-write")
    assert not path.exists() and not list(tmp_path.iterdir())


def test_contracts_validate_shapes():
    tracks = Tracks(np.zeros((4, 3, 2)), np.ones((4, 3)))
    assert tracks.points.dtype == np.float32 and tracks.visible.dtype == bool
    with pytest.raises(ValueError, match=r"\(T, N\)"):
        Tracks(np.zeros((4, 3, 2)), np.ones((4, 2)))
    with pytest.raises(ValueError, match="xyxy"):
        Detection((10, 10, 5, 20), 0.9, "cup")
    with pytest.raises(TypeError, match="uint8"):
        check_video(np.zeros((2, 8, 8, 3), np.float32))
    with pytest.raises(ValueError, match=r"\[0, 4\)"):
        check_queries(np.array([[5, 1, 1]]), num_frames=4)
    seg = EntitySegmentation(np.array([[[0, 1], [2, 1]]]), {1: "gripper", 2: "red block"})
    assert seg.frame(0).mask("gripper").tolist() == [[False, True], [False, True]]
    with pytest.raises(ValueError, match="extras"):
        Clip("c", np.zeros((3, 4, 4, 3), np.uint8), "lift", extras={"actions": np.zeros((2, 7))})


def test_resolve_weights_local_and_missing(tmp_path, monkeypatch):
    folder = tmp_path / "mae"
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    assert resolve_weights(folder, what="MAE encoder", files=["config.json"]) == folder
    with pytest.raises(WeightsNotFoundError, match="model.safetensors"):
        resolve_weights(folder, what="MAE encoder", files=["config.json", "model.safetensors"])
    with pytest.raises(WeightsNotFoundError, match="--weights"):
        resolve_weights(None, what="MAE encoder")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(WeightsNotFoundError, match="hf download facebook/vit-mae-base"):
        resolve_weights("facebook/vit-mae-base", what="MAE encoder")
    with pytest.raises(WeightsNotFoundError, match="neither an existing local path"):
        resolve_weights("./no/such/dir", what="MAE encoder")


def test_euler_matrix_round_trip_in_pybullets_convention():
    p = pytest.importorskip("pybullet")
    from visaflow_core.rotations import euler_to_matrix, matrix_to_euler

    euler = np.random.default_rng(0).uniform([-3, -1.5, -3], [3, 1.5, 3], size=(50, 3))
    mats = euler_to_matrix(euler)
    assert mats.shape == (50, 3, 3) and np.allclose(matrix_to_euler(mats), euler)
    assert np.allclose(matrix_to_euler(mats.reshape(50, 9)), euler)  # MuJoCo's flat xmat
    reference = np.array(p.getMatrixFromQuaternion(p.getQuaternionFromEuler(euler[0].tolist()))).reshape(3, 3)
    assert np.allclose(mats[0], reference)

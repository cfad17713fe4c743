"""The flow pipeline offline and streaming, its ablation switches and fallbacks (registry plugins)."""

import dataclasses

import numpy as np
import pytest
from visaflow_core import Featurizer, registry
from visaflow_encode import (
    FlowPipeline,
    StreamingFlow,
    amplification_mask,
    modulate,
)


@pytest.fixture
def encoder(tiny_mae):
    return registry.create("encoder", "mae", weights=str(tiny_mae), bf16=False)


@pytest.fixture
def sim(plugin):
    return plugin("grounder", "sim"), plugin("segmenter", "sim")


def test_queries_sample_inside_the_grounded_entities(sim, plugin, encoder, make_clip):
    clip = make_clip()
    pipe = FlowPipeline(*sim, plugin("tracker", "static"), encoder, num_points=40)
    queries, info = pipe.queries(clip.frames[0], clip.instruction, "robot", clip.segmentation)
    assert queries.shape[1] == 3 and (queries[:, 0] == 0).all()
    assert info["entities"] == ["gripper", "red block"] and info["points_per_entity"] == [20, 20]
    ids = clip.segmentation.ids[0][queries[:, 2].astype(int), queries[:, 1].astype(int)]
    assert set(ids[:20]) == {1} and set(ids[20:]) == {3}

    no_hand = FlowPipeline(*sim, plugin("tracker", "static"), encoder, num_points=40, manipulator=False)
    _, info = no_hand.queries(clip.frames[0], clip.instruction, "robot", clip.segmentation)
    assert info["entities"] == ["red block"] and info["points_per_entity"] == [40]


def test_missing_entities_fall_back(sim, plugin, encoder, make_clip):
    clip = make_clip(instruction="push the pink block")  # no pink block in the scene
    pipe = FlowPipeline(*sim, plugin("tracker", "static"), encoder, num_points=30, entities=lambda i, d: ["gripper", "pink block"])
    _, info = pipe.queries(clip.frames[0], clip.instruction, "robot", clip.segmentation)
    assert info["entities"] == ["gripper"] and any("pink block" in w for w in info["warnings"])
    nothing = FlowPipeline(*sim, plugin("tracker", "static"), encoder, num_points=30, entities=lambda i, d: ["lamp"])
    queries, info = nothing.queries(clip.frames[0], clip.instruction, "robot", clip.segmentation)
    assert info["entities"] == ["<whole image>"] and len(queries) == 30
    assert queries[:, 1].max() - queries[:, 1].min() > 40  # spread over the whole 64x64 image


def test_offline_features_and_ablations(sim, plugin, encoder, make_clip):
    clip = make_clip()
    static = plugin("tracker", "static")
    pipe = FlowPipeline(*sim, static, encoder, radius=3, alpha=1.0, num_points=32)
    arrays, _ = pipe(clip)
    assert arrays["z"].shape == (6, 17, 32) and arrays["z"].dtype == np.float32
    assert arrays["points"].shape == (6, 32, 2) and arrays["visible"].shape == (6, 32)
    # w/o Trace: static tracking holds the frame-0 points, so the frame-0 mask is held
    assert np.array_equal(arrays["points"][0], arrays["points"][-1])
    # Eq. 2 by hand: z equals the encoder on the modulated frames, bit for bit, whether prepare runs the encoder's
    # preprocessing (FrozenEncoder) or hands the modulated frames to an encoder that only has encode()
    m = amplification_mask(arrays["points"], arrays["visible"], (64, 64), 3)
    assert np.array_equal(arrays["z"], encoder.encode(modulate(clip.frames, m, 1.0)))
    assert "encoder_input" in pipe.prepare(clip) and "modulated" not in pipe.prepare(clip)

    class EncodeOnly:  # a third-party encoder: just the Encoder contract
        n_tokens, dim = encoder.n_tokens, encoder.dim

        def encode(self, frames):
            return encoder.encode(frames)

    plain = FlowPipeline(*sim, static, EncodeOnly(), radius=3, alpha=1.0, num_points=32)
    assert "modulated" in plain.prepare(clip) and np.array_equal(plain(clip)[0]["z"], arrays["z"])
    # alpha = 0 encodes the raw frames
    raw = FlowPipeline(*sim, static, encoder, alpha=0.0)(clip)[0]["z"]
    assert np.allclose(raw, encoder.encode(clip.frames), atol=1e-6)
    assert not np.allclose(raw, arrays["z"], atol=1e-3)
    # w/o Seg: no grounder needed, points on a whole-image grid
    noseg = FlowPipeline(None, None, static, encoder, use_segmentation=False, num_points=32)
    arrays2, info2 = noseg(clip)
    assert info2["entities"] == ["<whole image>"] and arrays2["points"].shape[1] == 32
    assert info2["phrases"] == []


def test_lk_tracking_follows_the_gripper(sim, plugin, encoder, make_clip):
    clip = make_clip()
    pipe = FlowPipeline(*sim, plugin("tracker", "lk"), encoder, num_points=32)
    arrays, info = pipe(clip)
    pts, vis = arrays["points"], arrays["visible"]
    gripper = slice(0, info["points_per_entity"][0])
    moved = (pts[-1, gripper, 0] - pts[0, gripper, 0])[vis[-1, gripper]]
    assert len(moved) > 0 and np.median(moved) == pytest.approx(10, abs=2)  # the gripper moves 2 px a frame


def test_streaming_equals_offline_with_static_tracking(sim, plugin, encoder, make_clip):
    clip = make_clip()
    pipe = FlowPipeline(*sim, plugin("tracker", "static"), encoder, num_points=24)
    offline = pipe(clip)[0]["z"]
    flow = StreamingFlow(pipe)
    assert isinstance(flow, Featurizer)
    z = [flow.reset(clip.frames[0], clip.instruction, segmentation=clip.segmentation.frame(0))]
    z += [flow.step(f) for f in clip.frames[1:]]
    assert np.allclose(np.stack(z), offline, atol=1e-5)
    # a new instruction re-grounds on the current frame
    flow.step(clip.frames[2], instruction="push the blue block", segmentation=clip.segmentation.frame(2))
    assert flow.info["entities"] == ["gripper", "blue block"]


def test_gripper_stream_encodes_the_unmodulated_gripper_camera(sim, plugin, encoder, make_clip):
    rng = np.random.default_rng(0)
    gripper = rng.integers(0, 255, (6, 84, 84, 3), dtype=np.uint8)
    plain = make_clip()
    clip = dataclasses.replace(plain, extras={**plain.extras, "rgb_gripper": gripper})
    pipe = FlowPipeline(*sim, plugin("tracker", "static"), encoder, num_points=24, gripper=True)
    arrays, info = pipe(clip)
    assert arrays["z_gripper"].shape == arrays["z"].shape
    assert info["frame_size"] == list(clip.frames.shape[1:3]) and sum(info["points_per_entity"]) == 24
    assert np.allclose(arrays["z_gripper"], encoder.encode(gripper), atol=1e-5)  # phi(o^gripper), no Eq. 2
    assert pipe.config()["gripper"] is True
    assert np.allclose(StreamingFlow(pipe).encode_gripper(gripper[3]), arrays["z_gripper"][3], atol=1e-5)
    # off by default, and a clip without a gripper camera (a human video) simply has no z_gripper
    assert "z_gripper" not in FlowPipeline(*sim, plugin("tracker", "static"), encoder, num_points=24)(clip)[0]
    assert "z_gripper" not in pipe(plain)[0]


def test_streaming_errors(sim, plugin, encoder, make_clip):
    flow = StreamingFlow(FlowPipeline(*sim, plugin("tracker", "static"), encoder))
    clip = make_clip()
    with pytest.raises(RuntimeError, match="reset"):
        flow.step(clip.frames[0])
    flow.reset(clip.frames[0], clip.instruction, segmentation=clip.segmentation.frame(0))
    with pytest.raises(ValueError, match="differs"):
        flow.step(np.zeros((32, 32, 3), np.uint8))


def test_pipeline_rejects_bad_settings(encoder):
    with pytest.raises(ValueError, match="grounder"):
        FlowPipeline(None, None, None, encoder)
    with pytest.raises(ValueError, match="num_points"):
        FlowPipeline(None, None, None, encoder, use_segmentation=False, num_points=0)


def test_all_points_lost_is_a_warning_and_leaves_the_frame_unamplified(sim, plugin, encoder, make_clip):
    import numpy as np

    clip = make_clip(t=6)
    clip.frames[3:] = np.random.default_rng(0).integers(0, 255, clip.frames[3:].shape, dtype=np.uint8)  # scene gone
    pipe = FlowPipeline(*sim, plugin("tracker", "lk"), encoder, num_points=16)
    arrays, info = pipe(clip)
    lost = ~arrays["visible"].any(axis=1)
    assert lost[3:].any() and not lost[0]
    assert any(w.startswith(f"all points lost in {int(lost.sum())} of 6 frames") for w in info["warnings"]), info["warnings"]
    raw = FlowPipeline(*sim, plugin("tracker", "lk"), encoder, num_points=16, alpha=0.0)(clip)[0]["z"]
    first = int(np.flatnonzero(lost)[0])
    assert np.allclose(arrays["z"][first], raw[first], atol=1e-5)  # no mask there: z of the raw frame

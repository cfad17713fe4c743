"""The transformer g_psi: shapes, attention structure, persistence, EE-frame geometry."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from visaflow_policy import VisaFlowConfig, VisaFlowModel
from visaflow_policy.geometry import (
    FLOW_FEATURES,
    ee_to_world_action,
    euler_to_matrix,
    matrix_to_euler,
    world_to_ee_actions,
)
from visaflow_policy.modeling import pool_obs_targets


def _inputs(cfg, b=2, steps=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    steps = steps or cfg.history
    return {
        "z": torch.randn(b, steps, cfg.z_tokens, cfg.z_dim, generator=g),
        "lang": torch.randn(b, cfg.lang_dim, generator=g),
        "state": torch.randn(b, steps, cfg.state_dim, generator=g),
    }


def test_output_shapes_and_presets():
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16)
    model = VisaFlowModel(cfg).eval()
    out = model(**_inputs(cfg))
    h, k, n = cfg.history, cfg.chunk, cfg.fwd_n
    assert out["obs"].shape == (2, h, n, 1 + cfg.obs_grid**2, 32)
    assert out["arm"].shape == (2, h, k, 6) and out["gripper_logit"].shape == (2, h, k)
    assert out["progress"].shape == (2, h) and ((out["progress"] > 0) & (out["progress"] < 1)).all()
    gr1 = VisaFlowConfig.preset("gr1", z_tokens=197, z_dim=768, lang_dim=512)
    assert (gr1.hidden, gr1.layers, gr1.heads, gr1.history, gr1.resampler_latents) == (384, 12, 12, 10, 9)
    assert gr1.tokens_per_step == 17  # lang, state, CLS, 9 latents, [ACT], 3 x [OBS], [PROG]
    with pytest.raises(ValueError, match="divisible"):
        VisaFlowConfig(hidden=30, heads=4)
    with pytest.raises(ValueError, match=r"z must be \(B, h, 17, 32\)"):
        model(torch.zeros(1, 2, 5, 32), torch.zeros(1, 16))


def test_residual_obs_head_starts_at_the_copy_current_z_baseline():
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16)
    assert cfg.obs_residual and not VisaFlowConfig().obs_residual  # presets on; 0.1 checkpoints load as before
    inputs = _inputs(cfg)
    out = VisaFlowModel(cfg).eval()(**inputs)
    current = pool_obs_targets(inputs["z"], cfg)[:, :, None].expand_as(out["obs"])
    torch.testing.assert_close(out["obs"], current)  # z^_{t+j} = pooled z_t until the head has learned a change
    old = VisaFlowModel(cfg.replace(obs_residual=False)).eval()(**inputs)
    assert not torch.allclose(old["obs"], current)


def test_attention_is_causal_and_queries_are_not_attended():
    torch.manual_seed(0)
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16)
    model = VisaFlowModel(cfg).eval()
    x = _inputs(cfg, b=1)
    base = model(**x)
    # the future does not leak into the past
    later = {**x, "z": x["z"].clone()}
    later["z"][:, -1] = torch.randn_like(later["z"][:, -1])
    out = model(**later)
    assert torch.allclose(out["obs"][:, :-1], base["obs"][:, :-1], atol=1e-5)
    assert not torch.allclose(out["obs"][:, -1], base["obs"][:, -1], atol=1e-3)
    # changing the [ACT] query changes the action but no other token's output
    with torch.no_grad():
        model.act_query.add_(torch.randn_like(model.act_query))
    out = model(**x)
    assert torch.allclose(out["obs"], base["obs"], atol=1e-5)
    assert torch.allclose(out["progress"], base["progress"], atol=1e-5)
    assert not torch.allclose(out["arm"], base["arm"], atol=1e-3)


def test_act_reads_obs_lets_the_action_see_the_forecast_and_nothing_else_changes():
    torch.manual_seed(0)
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16, act_reads_obs=True)
    model = VisaFlowModel(cfg).eval()
    x = _inputs(cfg, b=1)
    base = model(**x)
    # the [OBS] queries now reach the action; the [PROG] query still does not
    with torch.no_grad():
        model.obs_queries.add_(torch.randn_like(model.obs_queries))
    moved = model(**x)
    assert not torch.allclose(moved["arm"], base["arm"], atol=1e-3)
    with torch.no_grad():
        model.prog_query.add_(torch.randn_like(model.prog_query))
    assert torch.allclose(model(**x)["arm"], moved["arm"], atol=1e-5)
    # [ACT] is still no key, and the window is still causal
    with torch.no_grad():
        model.act_query.add_(torch.randn_like(model.act_query))
    out = model(**x)
    assert torch.allclose(out["obs"], moved["obs"], atol=1e-5)
    later = {**x, "z": x["z"].clone()}
    later["z"][:, -1] = torch.randn_like(later["z"][:, -1])
    assert torch.allclose(model(**later)["arm"][:, :-1], out["arm"][:, :-1], atol=1e-5)
    # against the default (GR-1's mask) the flag only adds keys: [ACT] rows x [OBS] columns, same or earlier steps
    off = VisaFlowModel(VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16))
    valid, state_valid = torch.ones(1, cfg.history, dtype=torch.bool), torch.ones(1, dtype=torch.bool)
    on_mask, off_mask = model.attention_mask(valid, state_valid), off.attention_mask(valid, state_valid)
    assert not (off_mask & ~on_mask).any()
    extra = on_mask & ~off_mask
    n = cfg.tokens_per_step
    i_act = n - 2 - cfg.fwd_n
    rows, cols = torch.nonzero(extra[0, 0], as_tuple=True)
    assert len(rows) and (rows % n == i_act).all() and ((cols % n >= i_act + 1) & (cols % n <= i_act + cfg.fwd_n)).all()
    assert (cols // n <= rows // n).all()


def test_padding_and_missing_state_are_masked():
    torch.manual_seed(0)
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16)
    model = VisaFlowModel(cfg).eval()
    x = _inputs(cfg, b=1)
    valid = torch.tensor([[False, False, True, True]])
    a = model(**x, valid=valid)
    noisy = {**x, "z": x["z"].clone()}
    noisy["z"][:, :2] = 100.0  # padded steps carry garbage
    b = model(**noisy, valid=valid)
    assert torch.allclose(a["obs"][:, 2:], b["obs"][:, 2:], atol=1e-5)
    no_state = model(x["z"], x["lang"], state=None, with_actions=False)
    assert set(no_state) == {"obs", "progress"} and torch.isfinite(no_state["obs"]).all()


def test_gripper_stream_feeds_the_action_and_is_masked_when_absent():
    torch.manual_seed(0)
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16, gripper_stream=True)
    assert cfg.tokens_per_step == VisaFlowConfig.preset("tiny").tokens_per_step + 1 + cfg.resampler_latents
    model = VisaFlowModel(cfg).eval()
    x = _inputs(cfg, b=1)
    zg = torch.randn(1, cfg.history, 17, 32)
    a = model(**x, z_gripper=zg)
    b = model(**x, z_gripper=zg + torch.randn_like(zg))
    assert not torch.allclose(a["arm"], b["arm"], atol=1e-4)  # the gripper camera reaches [ACT]
    # human videos have no gripper camera: its tokens are masked out, whatever the placeholders hold
    no_cam = model(x["z"], x["lang"], state=None, with_actions=False)
    assert torch.isfinite(no_cam["obs"]).all()
    with pytest.raises(ValueError, match="z_gripper must be"):
        model(**x, z_gripper=zg[:, :, :5])
    with pytest.raises(ValueError, match="without gripper_stream"):
        VisaFlowModel(cfg.replace(gripper_stream=False))(**x, z_gripper=zg)


def test_flow_geometry_and_flow_tokens():
    from visaflow_policy.geometry import flow_geometry

    points = np.array([[[0, 0], [100, 0], [50, 100], [150, 150]]], np.float32)  # (T=1, N=4, 2) px, 200 x 100 frame
    visible = np.array([[True, True, True, False]])
    g = flow_geometry(points, visible, [2, 2], (100, 200), slots=3)
    assert g.shape == (1, 3, 6)
    np.testing.assert_allclose(g[0, 0], [1.0, -0.5, -1.0, 0.5, 0.0, 0.0], atol=1e-6)  # entity 0: both visible
    np.testing.assert_allclose(g[0, 1], [0.5, -0.5, 1.0, 0.0, 0.0, 0.0], atol=1e-6)  # entity 1: one of two visible
    assert not g[0, 2].any()  # no third entity
    # the correlation of x and y tells an entity's orientation: a bar along one diagonal is +1, the other -1
    bar = np.array([[[20, 10], [60, 30], [100, 50], [140, 70]]], np.float32)
    mirrored = bar.copy()
    mirrored[..., 1] = 80 - mirrored[..., 1]
    for tilted, sign in ((bar, 1.0), (mirrored, -1.0)):
        g = flow_geometry(tilted, np.ones((1, 4), bool), [4], (100, 200), slots=1)
        np.testing.assert_allclose(g[0, 0, 5], sign, atol=1e-6)
        # the principal axis at +-45 degrees in the scaled frame: (cos 2θ, sin 2θ) = (0, +-1)
        g8 = flow_geometry(tilted, np.ones((1, 4), bool), [4], (100, 200), slots=1, axis=True)
        assert g8.shape == (1, 1, FLOW_FEATURES)
        np.testing.assert_array_equal(g8[..., :6], g)
        np.testing.assert_allclose(g8[0, 0, 6:], [0.0, sign], atol=1e-6)
    # a horizontal row is (1, 0) whichever end comes first, a vertical one (-1, 0); a point alone has no axis
    row = np.array([[[10, 50], [90, 50], [170, 50], [50, 20], [50, 80]]], np.float32)
    g8 = flow_geometry(row, np.ones((1, 5), bool), [3, 2], (100, 200), slots=3, axis=True)
    np.testing.assert_allclose(g8[0, :2, 6:], [[1.0, 0.0], [-1.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(flow_geometry(row[:, ::-1], np.ones((1, 5), bool), [2, 3], (100, 200), slots=2,
                                             axis=True)[0, 1, 6:], [1.0, 0.0], atol=1e-6)
    lone = flow_geometry(row, np.array([[True, False, False, True, True]]), [3, 2], (100, 200), slots=2, axis=True)
    assert not lone[0, 0, 3:].any() and lone[0, 0, 0] == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="summing to N"):
        flow_geometry(points, visible, [3, 2], (100, 200), slots=3)

    torch.manual_seed(0)
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16, flow_tokens=True)
    model = VisaFlowModel(cfg).eval()
    x = _inputs(cfg, b=1)
    flow = torch.randn(1, cfg.history, cfg.flow_slots, 6)
    assert cfg.flow_features == 6  # the presets add the correlation
    a, b = model(**x, flow=flow), model(**x, flow=flow + 1.0)
    assert not torch.allclose(a["arm"], b["arm"], atol=1e-4)  # where the entities are reaches [ACT]
    assert torch.isfinite(model(**x)["arm"]).all()  # absent: masked out
    with pytest.raises(ValueError, match="without flow_tokens"):
        VisaFlowModel(cfg.replace(flow_tokens=False))(**x, flow=flow)
    old = cfg.replace(flow_correlation=False)  # a version-0.2 config (no key): the 5-feature token
    assert old.flow_features == 5 and VisaFlowConfig().flow_correlation is False
    assert torch.isfinite(VisaFlowModel(old).eval()(**x, flow=flow[..., :5])["arm"]).all()
    g5 = flow_geometry(points, visible, [2, 2], (100, 200), slots=3, correlation=False)
    np.testing.assert_array_equal(g5, flow_geometry(points, visible, [2, 2], (100, 200), slots=3)[..., :5])
    axis = cfg.replace(flow_axis=True)  # the principal axis: two more features per slot
    assert axis.flow_features == FLOW_FEATURES and VisaFlowConfig().flow_axis is False
    with pytest.raises(ValueError, match="flow must be"):
        VisaFlowModel(axis).eval()(**x, flow=flow)
    assert torch.isfinite(VisaFlowModel(axis).eval()(**x, flow=torch.randn(1, cfg.history, cfg.flow_slots, 8))["arm"]).all()
    # flow_mean / flow_std normalise the token's inputs: the same weights on (flow - mean) / std give the same actions
    n = cfg.flow_slots * cfg.flow_features
    mean, std = torch.linspace(-0.5, 0.5, n), torch.linspace(0.05, 2.0, n)
    normalised = VisaFlowModel(cfg.replace(flow_mean=mean.tolist(), flow_std=std.tolist())).eval()
    normalised.load_state_dict(model.state_dict())
    torch.testing.assert_close(normalised(**x, flow=flow)["arm"],
                               model(**x, flow=((flow.flatten(2) - mean) / std).view_as(flow))["arm"])
    with pytest.raises(ValueError, match="flow_slots x flow_features"):
        cfg.replace(flow_mean=[0.0] * 5)
    with pytest.raises(ValueError, match="flow_std must be positive"):
        cfg.replace(flow_std=[0.0] * n)


def test_z_dropout_blanks_image_features_of_whole_samples_in_training():
    torch.manual_seed(0)
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16, z_dropout=0.5, cvae=False)
    model = VisaFlowModel(cfg)
    x = _inputs(cfg, b=64)
    other = {**x, "z": _inputs(cfg, b=64, seed=1)["z"]}
    model.eval()
    assert not torch.allclose(model(**x)["arm"], model(**other)["arm"], atol=1e-4)  # evaluation always sees z
    model.train()
    torch.manual_seed(1)
    a = model(**x)["arm"]
    torch.manual_seed(1)
    b = model(**other)["arm"]
    blind = torch.isclose(a, b, atol=1e-6).flatten(1).all(1)  # the same draw blanks the same samples
    assert 10 < int(blind.sum()) < 54
    never = VisaFlowModel(cfg.replace(z_dropout=1.0)).eval()  # 1.0: z is blanked in evaluation too
    torch.testing.assert_close(never(**x)["arm"], never(**other)["arm"])
    with pytest.raises(ValueError, match="z_dropout"):
        cfg.replace(z_dropout=1.5)


def test_state_is_normalised_by_the_config_statistics():
    torch.manual_seed(0)
    n = VisaFlowConfig().state_dim - 1
    mean, std = torch.linspace(-1, 1, n), torch.linspace(0.05, 0.5, n)
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16, state_mean=mean.tolist(), state_std=std.tolist())
    normed, raw = VisaFlowModel(cfg).eval(), VisaFlowModel(cfg.replace(state_mean=None, state_std=None)).eval()
    raw.load_state_dict(normed.state_dict())  # the statistics are config, not weights
    state = torch.randn(2, 3, n + 1)
    shifted = state.clone()
    shifted[..., :-1] = state[..., :-1] * std + mean
    assert torch.allclose(normed.embed_state(shifted), raw.embed_state(state), atol=1e-5)
    with pytest.raises(ValueError, match="state_dim - 1"):
        VisaFlowConfig(state_mean=[0.0])


def test_obs_targets_pool_cls_and_grid():
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=8, obs_grid=2, obs_target_norm=False)
    z = torch.randn(3, 17, 8)
    target = pool_obs_targets(z, cfg)
    assert target.shape == (3, 5, 8)
    assert torch.allclose(target[:, 0], z[:, 0])
    grid = z[:, 1:].view(3, 4, 4, 8)
    assert torch.allclose(target[:, 1], grid[:, :2, :2].mean((1, 2)), atol=1e-6)


def test_save_load_roundtrip_and_load_matching(tmp_path):
    torch.manual_seed(0)
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16)
    model = VisaFlowModel(cfg).eval()
    model.save_pretrained(tmp_path / "m")
    assert (tmp_path / "m" / "model.safetensors").is_file() and (tmp_path / "m" / "config.json").is_file()
    loaded = VisaFlowModel.from_pretrained(tmp_path / "m").eval()
    x = _inputs(cfg)
    assert torch.equal(model(**x)["arm"], loaded(**x)["arm"])
    other = VisaFlowModel(cfg.replace(chunk=5))
    report = other.load_matching(model.state_dict())
    assert "action_head.dec_queries" in report["mismatched"] and "action_head.dec_queries" in report["new"]
    assert "blocks.0.qkv.weight" in report["loaded"]
    with pytest.raises(FileNotFoundError, match="not a VisaFlowModel checkpoint"):
        VisaFlowModel.from_pretrained(tmp_path)


def test_z_standardise_feeds_the_network_the_standardised_features():
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16)
    rng = np.random.default_rng(0)
    mean, std = rng.normal(size=(2, 32)), rng.uniform(0.5, 2.0, (2, 32))
    torch.manual_seed(0)
    raw = VisaFlowModel(cfg).eval()
    standardised = VisaFlowModel(cfg.replace(z_standardise=True, z_mean=mean.tolist(), z_std=std.tolist())).eval()
    standardised.load_state_dict(raw.state_dict())  # z_mean / z_std are config, not weights
    x = _inputs(cfg)
    shifted = {**x, "z": x["z"] * torch.tensor(std[[0] + [1] * 16], dtype=torch.float32)
               + torch.tensor(mean[[0] + [1] * 16], dtype=torch.float32)}
    assert torch.allclose(standardised(**shifted)["arm"], raw(**x)["arm"], atol=1e-5)
    with pytest.raises(ValueError, match="z_mean needs 2 rows of z_dim = 32 values"):
        cfg.replace(z_standardise=True, z_mean=[[0.0] * 32])
    with pytest.raises(ValueError, match="z_std must be positive"):
        cfg.replace(z_standardise=True, z_std=[[1.0] * 32, [0.0] * 32])


def _stage1_and_fresh():
    """A tiny config, a 'stage-1' state dict (seed 0), a fresh model (seed 1) and a copy of its initial tensors."""
    cfg = VisaFlowConfig.preset("tiny", z_tokens=17, z_dim=32, lang_dim=16)
    torch.manual_seed(0)
    stage1 = VisaFlowModel(cfg).state_dict()
    torch.manual_seed(1)
    fresh = VisaFlowModel(cfg)
    return cfg, stage1, fresh, {k: v.clone() for k, v in fresh.state_dict().items()}


def test_load_matching_blends_the_loaded_weights_with_the_fresh_ones():
    cfg, stage1, fresh, start = _stage1_and_fresh()
    fresh.load_matching(stage1, blend=0.25)
    name = "blocks.0.qkv.weight"
    assert not torch.equal(stage1[name], start[name])
    assert torch.allclose(fresh.state_dict()[name], 0.25 * stage1[name] + 0.75 * start[name])
    plain = VisaFlowModel(cfg)
    plain.load_matching(stage1)
    assert all(torch.equal(plain.state_dict()[k], v) for k, v in stage1.items())
    with pytest.raises(ValueError, match=r"blend must lie in \[0, 1\]"):
        plain.load_matching(stage1, blend=1.5)


def test_load_matching_can_load_only_some_modules():
    _, stage1, model, start = _stage1_and_fresh()
    image = ["z_norm", "cls_proj", "resampler", "latent_proj"]
    report = model.load_matching(stage1, only=image)
    now = model.state_dict()
    inside = [k for k in now if k.split(".")[0] in image]
    assert inside and all(torch.equal(now[k], stage1[k]) for k in inside)
    outside = [k for k in now if k.split(".")[0] not in image]
    assert all(torch.equal(now[k], start[k]) for k in outside)  # the fresh initialisation, untouched
    assert sorted(report["loaded"]) == sorted(inside) and set(report["new"]) == set(outside)
    assert not torch.equal(stage1["blocks.0.qkv.weight"], start["blocks.0.qkv.weight"])
    model.load_matching(stage1, only=["blocks.0"])  # a submodule by its dotted name; "blocks.1" stays
    assert torch.equal(model.state_dict()["blocks.0.qkv.weight"], stage1["blocks.0.qkv.weight"])
    assert torch.equal(model.state_dict()["blocks.1.qkv.weight"], start["blocks.1.qkv.weight"])
    with pytest.raises(ValueError, match="no module 'resampeler'.*its modules: .*resampler"):
        model.load_matching(stage1, only=["resampeler"])
    with pytest.raises(ValueError, match="no module named"):
        model.load_matching(stage1, only=[])
    with pytest.raises(ValueError, match="no module 3"):
        model.load_matching(stage1, only=[3])


def test_ee_frame_actions_roundtrip():
    rng = np.random.default_rng(0)
    euler = rng.uniform(-1, 1, (20, 3))
    assert np.allclose(matrix_to_euler(euler_to_matrix(euler)), euler, atol=1e-9)
    robot_obs = np.zeros((20, 15))
    robot_obs[:, :3] = rng.uniform(-0.3, 0.3, (20, 3))
    robot_obs[:, 3:6] = euler
    rel = rng.uniform(-0.5, 0.5, (20, 7))  # small enough that no EE-frame component is clipped
    rel[:, 6] = np.sign(rel[:, 6])
    absolute = np.concatenate([robot_obs[:, :3] + rel[:, :3] / 50, robot_obs[:, 3:6] + rel[:, 3:6] / 20, rel[:, 6:]], 1)
    ee = world_to_ee_actions(robot_obs, absolute)
    assert set(np.unique(ee[:, 6])) <= {0.0, 1.0}
    back = np.stack([ee_to_world_action(robot_obs[t], ee[t, :6], ee[t, 6] > 0.5) for t in range(20)])
    assert np.allclose(back[:, :3], rel[:, :3], atol=1e-4)  # position deltas are exact up to float32
    assert np.allclose(back[:, 3:6], rel[:, 3:6], atol=2e-2)  # euler deltas compose approximately
    assert np.array_equal(back[:, 6], rel[:, 6])


def test_the_old_network_name_still_imports_for_one_release_with_a_deprecation_warning():
    import visaflow_policy
    from visaflow_policy import VisaFlowModel

    with pytest.warns(DeprecationWarning, match="VisaFlowPolicy is now VisaFlowModel"):
        assert visaflow_policy.VisaFlowPolicy is VisaFlowModel
    assert "VisaFlowPolicy" not in visaflow_policy.__all__

"""Frozen encoders: tiny random-weight checkpoints of the real transformers / timm classes."""

import numpy as np
import pytest
from visaflow_core import WeightsNotFoundError, registry


def frames(t=5, h=40, w=50, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (t, h, w, 3), dtype=np.uint8)


def test_mae_tokens_are_cls_plus_patches_in_order(tiny_mae):
    import torch
    from transformers import ViTMAEModel

    enc = registry.create("encoder", "mae", weights=str(tiny_mae), bf16=False, batch_size=2)
    x = frames()
    z = enc.encode(x)
    assert z.shape == (5, 17, 32) and z.dtype == np.float32 and (enc.n_tokens, enc.dim) == (17, 32)
    assert np.array_equal(z, enc.encode(x.astype(np.float32)))  # uint8 and float [0, 255] agree
    assert not any(p.requires_grad for p in enc.model.parameters())
    # no patch is dropped or shuffled: the tokens equal a plain ViT forward without MAE masking
    model = ViTMAEModel.from_pretrained(str(tiny_mae), mask_ratio=0.0).eval()
    emb = model.embeddings
    with torch.no_grad():
        px = enc._preprocess(x[:1])
        patches = emb.patch_embeddings(px) + emb.position_embeddings[:, 1:]
        seq = torch.cat([emb.cls_token + emb.position_embeddings[:, :1], patches], dim=1)
        for layer in model.layers if hasattr(model, "layers") else model.encoder.layer:  # transformers 5 / 4
            out = layer(seq)
            seq = out[0] if isinstance(out, tuple) else out
        ref = model.layernorm(seq)
    assert np.allclose(z[0], ref[0].numpy(), atol=1e-5)


def test_mae_loads_a_pretraining_checkpoint_quietly_and_refuses_one_without_its_encoder(tiny_mae, tmp_path, recwarn):
    import shutil

    from safetensors.torch import load_file, save_file

    registry.create("encoder", "mae", weights=str(tiny_mae), bf16=False)  # the decoder's keys are expected
    assert not [w for w in recwarn if "unused" in str(w.message)]
    broken = tmp_path / "broken"
    shutil.copytree(tiny_mae, broken)
    state = load_file(str(broken / "model.safetensors"))
    save_file({k: v for k, v in state.items() if "layernorm" not in k}, str(broken / "model.safetensors"),
              metadata={"format": "pt"})
    with pytest.raises(ValueError, match="lacks .* weights of ViTMAEModel.*not a checkpoint of this model"):
        registry.create("encoder", "mae", weights=str(broken), bf16=False)


def test_bf16_weights_stored_once_give_the_tokens_of_autocast(tiny_mae):
    import torch

    x = frames(3)
    fast = registry.create("encoder", "mae", weights=str(tiny_mae), bf16=True, batch_size=2)
    plain = registry.create("encoder", "mae", weights=str(tiny_mae), bf16=False, batch_size=2)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        ref = np.concatenate([plain._tokens(plain._preprocess(x[i: i + 2])).float().numpy() for i in (0, 2)])
    assert np.array_equal(fast.encode(x), ref)  # bit-identical to casting the fp32 weights at every call
    linears = [m for m in fast.model.modules() if isinstance(m, torch.nn.Linear)]
    assert linears and all(m.weight.dtype == torch.bfloat16 for m in linears)
    assert all(p.dtype == torch.float32 for p in plain.model.parameters())


def test_mae_batching_and_bf16(tiny_mae):
    x = frames(7)
    a = registry.create("encoder", "mae", weights=str(tiny_mae), bf16=False, batch_size=7).encode(x)
    b = registry.create("encoder", "mae", weights=str(tiny_mae), bf16=False, batch_size=3).encode(x)
    assert np.allclose(a, b, atol=1e-5)
    c = registry.create("encoder", "mae", weights=str(tiny_mae), bf16=True).encode(x)
    assert c.dtype == np.float32 and np.allclose(a, c, atol=0.1)


def _tiny_timm(tmp_path):
    """A random-weight timm ViT of 17 tokens x 192 saved as safetensors -> (mae encoder options, the model)."""
    import timm
    from safetensors.torch import save_file

    kwargs = {"img_size": 32, "patch_size": 8, "depth": 1}
    model = timm.create_model("vit_tiny_patch16_224", pretrained=False, **kwargs)
    save_file(model.state_dict(), tmp_path / "vit.safetensors")
    return {"backend": "timm", "timm_model": "vit_tiny_patch16_224", "weights": str(tmp_path / "vit.safetensors"),
            "model_kwargs": kwargs}, model


def _tiny_dino(tmp_path):
    """A random-weight DINOv2 (28 px crop, 17 tokens x 32) saved with save_pretrained -> dino encoder options."""
    import torch
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    Dinov2Model(Dinov2Config(image_size=28, patch_size=7, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                             intermediate_size=64)).save_pretrained(tmp_path / "dino")
    return {"weights": str(tmp_path / "dino")}


def test_mae_timm_backend(tmp_path):
    options, model = _tiny_timm(tmp_path)
    enc = registry.create("encoder", "mae", **options, bf16=False)
    z = enc.encode(frames(3))
    assert z.shape == (3, 17, 192)
    import torch
    with torch.no_grad():
        ref = model.eval().forward_features(enc._preprocess(frames(3)))
    assert np.allclose(z, ref.numpy(), atol=1e-5)


def test_mae_timm_backend_without_timm_names_the_extra(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "timm", None)  # `import timm` fails as if it were not installed
    with pytest.raises(ImportError, match=r"pip install 'visaflow-encode\[timm\]'"):
        registry.create("encoder", "mae", backend="timm", weights=str(tmp_path / "vit.safetensors"))


def test_dino_encoder(tmp_path):
    enc = registry.create("encoder", "dino", **_tiny_dino(tmp_path), bf16=False)
    z = enc.encode(frames(2, 40, 60))
    assert z.shape == (2, 17, 32) and enc.crop_size == 28
    assert enc._preprocess(frames(1, 40, 60)).shape == (1, 3, 28, 28)  # shortest edge then centre crop


def test_missing_weights_say_how_to_fix(tmp_path):
    with pytest.raises(WeightsNotFoundError, match="config.json"):
        registry.create("encoder", "mae", weights=str(tmp_path))
    with pytest.raises(ValueError, match="backend"):
        registry.create("encoder", "mae", weights=str(tmp_path), backend="jax")


def test_encode_rejects_bad_frames(tiny_mae):
    enc = registry.create("encoder", "mae", weights=str(tiny_mae))
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\)"):
        enc.encode(np.zeros((4, 4, 3), np.uint8))


def test_default_mae_is_the_embedded_encoder_and_needs_no_flags():
    """`mae` with no options loads the MAE shipped in the package (no hub, no path)."""
    import json

    from visaflow_encode.encoders import embedded_mae_path

    enc = registry.create("encoder", "mae", bf16=False)
    assert (enc.n_tokens, enc.dim) == (65, 192)
    frames = np.random.default_rng(0).integers(0, 256, (2, 200, 200, 3), dtype=np.uint8)
    z = enc.encode(frames)
    assert z.shape == (2, 65, 192) and np.isfinite(z).all() and z.std() > 0
    log = json.loads((embedded_mae_path() / "training.json").read_text())
    assert log["eval_end"]["loss"] < log["eval_end"]["mean_image"]  # it learned: below the best constant image


@pytest.mark.parametrize("kind", ["mae", "mae-bf16", "timm", "dino"])
def test_traced_encoders_give_the_eager_tokens_bit_for_bit_at_every_batch_size(kind, tiny_mae, tmp_path):
    import pickle

    import torch

    name, options = {"mae": ("mae", {"weights": str(tiny_mae), "bf16": False}),
                     "mae-bf16": ("mae", {"weights": str(tiny_mae), "bf16": True}),
                     "timm": ("mae", {**_tiny_timm(tmp_path)[0], "bf16": False}),
                     "dino": ("dino", {**_tiny_dino(tmp_path), "bf16": False})}[kind]
    traced = registry.create("encoder", name, batch_size=4, **options)
    eager = registry.create("encoder", name, batch_size=4, trace=False, **options)
    assert isinstance(traced._forward, torch.jit.ScriptFunction) and not isinstance(eager._forward, torch.jit.ScriptFunction)
    x = frames(9, 40, 60)  # batches of 4, 4 and 1 (the trace was made on 2)
    assert np.array_equal(traced.encode(x), eager.encode(x))
    assert np.array_equal(traced.encode(x.astype(np.float32) * 0.7), eager.encode(x.astype(np.float32) * 0.7))
    copy = pickle.loads(pickle.dumps(traced))  # the traced function is made again on loading
    assert isinstance(copy._forward, torch.jit.ScriptFunction) and np.array_equal(copy.encode(x[:3]), eager.encode(x[:3]))


def test_an_encoder_that_cannot_be_traced_runs_eager_with_a_warning(tiny_mae, monkeypatch, caplog):
    import torch

    def refuse(*args, **kwargs):
        raise RuntimeError("not traceable")

    monkeypatch.setattr(torch.jit, "trace", refuse)
    with caplog.at_level("WARNING", logger="visaflow_encode.encoders"):
        enc = registry.create("encoder", "mae", weights=str(tiny_mae), bf16=False)
    assert "torch.jit.trace failed (not traceable); running eager" in caplog.text
    assert not isinstance(enc._forward, torch.jit.ScriptFunction) and enc.encode(frames(2)).shape[0] == 2

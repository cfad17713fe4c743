"""Language encoders: the real MiniLM weights (offline, from the PyPI package) and a tiny random CLIP text model."""

from __future__ import annotations

import json

import numpy as np
import pytest
from visaflow_core import WeightsNotFoundError, registry


def test_minilm_real_weights_embed_meaning():
    enc = registry.create("language", "minilm")
    emb = enc.encode(["pull the handle to open the drawer", "open the drawer", "turn on the yellow lightbulb"])
    assert emb.shape == (3, 384) and emb.dtype == np.float32
    assert np.allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    assert emb[0] @ emb[1] > emb[0] @ emb[2] + 0.2  # paraphrases are closer than different tasks
    assert np.array_equal(enc.encode(["open the drawer"])[0], emb[1])  # cached, deterministic
    fresh = registry.create("language", "minilm")  # another process or order: the same bits
    assert np.array_equal(fresh.encode(["turn on the yellow lightbulb", "open the drawer"]), emb[[2, 1]])
    with pytest.raises(TypeError, match="list of strings"):
        enc.encode("open the drawer")


def _tiny_clip(path):
    from transformers import CLIPTextConfig, CLIPTextModel

    words = ["open", "the", "drawer", "lift", "red", "block"]
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for ch in "abcdefghijklmnopqrstuvwxyz":
        vocab.setdefault(ch, len(vocab))
        vocab.setdefault(ch + "</w>", len(vocab))
    for w in words:
        vocab.setdefault(w + "</w>", len(vocab))
    path.mkdir()
    merges, seen = ["#version: 0.2"], set()
    for w in words:  # merge each word left to right: o p -> op, op e -> ope, ...
        parts = list(w[:-1]) + [w[-1] + "</w>"]
        while len(parts) > 1:
            pair = f"{parts[0]} {parts[1]}"
            if pair not in seen:
                seen.add(pair)
                merges.append(pair)
                vocab.setdefault(parts[0] + parts[1], len(vocab))
            parts = [parts[0] + parts[1]] + parts[2:]
    (path / "vocab.json").write_text(json.dumps(vocab))
    (path / "merges.txt").write_text("\n".join(merges) + "\n")
    config = CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                            num_attention_heads=2, max_position_embeddings=32, eos_token_id=1, bos_token_id=0,
                            pad_token_id=1)
    CLIPTextModel(config).save_pretrained(path)
    from transformers import CLIPTokenizer

    CLIPTokenizer(str(path / "vocab.json"), str(path / "merges.txt")).save_pretrained(path)
    return path


def test_clip_text_from_local_folder(tmp_path):
    path = _tiny_clip(tmp_path / "clip")
    enc = registry.create("language", "clip", weights=str(path))
    emb = enc.encode(["open the drawer", "lift the red block", "open the drawer"])
    assert emb.shape == (3, 32) and np.isfinite(emb).all()
    assert np.array_equal(emb[0], emb[2]) and not np.allclose(emb[0], emb[1])
    with pytest.raises(WeightsNotFoundError, match="config.json"):
        registry.create("language", "clip", weights=str(tmp_path))

"""Shared fixtures: tiny random-weight checkpoints of the real model classes and synthetic clips."""

from __future__ import annotations

import numpy as np
import pytest
from visaflow_core import Clip, EntitySegmentation

NAMES = {1: "gripper", 2: "robot arm", 3: "red block", 4: "blue block", 5: "table"}


@pytest.fixture(scope="session")
def tiny_mae(tmp_path_factory):
    """A save_pretrained folder of a tiny random ViTMAEForPreTraining (32 px, 8-px patches: 17 tokens of 32)."""
    import torch
    from transformers import ViTMAEConfig, ViTMAEForPreTraining

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("tiny_mae")
    config = ViTMAEConfig(image_size=32, patch_size=8, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                          intermediate_size=64, decoder_hidden_size=32, decoder_num_hidden_layers=1,
                          decoder_num_attention_heads=2, decoder_intermediate_size=64)
    ViTMAEForPreTraining(config).save_pretrained(path)
    return path


def scene(t: int = 6, size: int = 64, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A textured table, a gripper moving right over a red block, a blue block: frames (T,H,W,3), ids (T,H,W)."""
    rng = np.random.default_rng(seed)
    base = rng.integers(60, 120, (size, size, 3), dtype=np.uint8)
    ids = np.full((t, size, size), 5, np.int16)
    frames = np.repeat(base[None], t, axis=0)
    for i in range(t):
        gx = 10 + 2 * i
        frames[i, 8:20, gx:gx + 10] = rng.integers(150, 250, (12, 10, 3), dtype=np.uint8)
        ids[i, 8:20, gx:gx + 10] = 1
        frames[i, 0:8, gx + 3:gx + 7] = 90
        ids[i, 0:8, gx + 3:gx + 7] = 2
        frames[i, 30:42, 20 + i:32 + i] = np.array([200, 30, 30], np.uint8) + rng.integers(0, 20, (12, 12, 3), dtype=np.uint8)
        ids[i, 30:42, 20 + i:32 + i] = 3
        frames[i, 45:55, 45:55] = (30, 30, 200)
        ids[i, 45:55, 45:55] = 4
    return frames, ids


@pytest.fixture
def scene_fn():
    """scene(t, size, seed) -> frames uint8 (T, H, W, 3), ids int16 (T, H, W) with the NAMES layout."""
    return scene


@pytest.fixture
def make_clip():
    def _make(clip_id: str = "c0", t: int = 6, instruction: str = "lift the red block", seed: int = 0, **kw) -> Clip:
        frames, ids = scene(t, seed=seed)
        extras = {"actions": np.arange(t * 7, dtype=np.float32).reshape(t, 7),
                  "robot_obs": np.ones((t, 15), np.float32)}
        return Clip(clip_id, frames, instruction, domain="robot", task="lift_red_block_table",
                    segmentation=EntitySegmentation(ids, NAMES), extras=extras, **kw)
    return _make


@pytest.fixture
def plugin():
    """plugin(kind, name, **options): the registered implementation; skips when its package is not installed."""
    from visaflow_core import registry

    def _create(kind: str, name: str, **options):
        if name not in registry.names(kind):
            pytest.skip(f"{kind} {name!r} is not registered (install the visaflow package that provides it)")
        return registry.create(kind, name, **options)
    return _create


def write_calvin(root, episodes: int = 4, t: int = 8, size: int = 64):
    """A small CALVIN-format split: root/training/episode_%07d.npz (+ seg_static), ep_start_end_ids.npy,
    lang_annotations/auto_lang_ann.npy and the entities.json sidecar; one annotation per episode."""
    import json
    from pathlib import Path

    split = Path(root) / "training"
    (split / "lang_annotations").mkdir(parents=True, exist_ok=True)
    tasks = [("lift_red_block_table", "lift the red block"), ("push_blue_block_left", "push the blue block to the left")]
    ann, task, indx, ids_list = [], [], [], []
    frame = 0
    for e in range(episodes):
        frames, ids = scene(t, size, seed=e)
        for i in range(t):
            np.savez(split / f"episode_{frame + i:07d}.npz", rgb_static=frames[i],
                     rgb_gripper=np.full((84, 84, 3), e, np.uint8), actions=np.full(7, e + i / 10, np.float32),
                     rel_actions=np.full(7, i / 10, np.float32), robot_obs=np.full(15, e, np.float32),
                     scene_obs=np.full(24, i, np.float32), seg_static=ids[i])
        name, text = tasks[e % len(tasks)]
        ann.append(text), task.append(name), indx.append((frame, frame + t - 1)), ids_list.append((frame, frame + t - 1))
        frame += t
    np.save(split / "ep_start_end_ids.npy", np.array(ids_list))
    lang = {"language": {"ann": ann, "task": task, "emb": np.zeros((0,))}, "info": {"indx": indx}}
    np.save(split / "lang_annotations" / "auto_lang_ann.npy", lang, allow_pickle=True)
    (split / "entities.json").write_text(json.dumps({"names": {str(k): v for k, v in NAMES.items()}}))
    return Path(root)


@pytest.fixture
def calvin_dir(tmp_path):
    return write_calvin(tmp_path / "calvin")


@pytest.fixture
def calvin_writer():
    """write_calvin(root, episodes=, t=, size=) for tests that need a bigger dataset."""
    return write_calvin

"""Cross-package: `sim` grounding and segmentation on a real playtable frame (visaflow-ground + visaflow-envs + CLI)."""

import json

import numpy as np
import pytest

pytest.importorskip("pybullet")
playtable = pytest.importorskip("visaflow_envs.playtable.env", reason="the playtable env (visaflow-envs) is needed")

from visaflow_core import EntitySegmentation, registry
from visaflow_ground import entities, ground_and_segment
from visaflow_ground.sim import entity_ids


@pytest.fixture(scope="module")
def frame():
    env = playtable.PlaytableEnv(scene="D")
    try:
        obs, _ = env.reset(seed=0)
        names = dict(env.entity_names)
    finally:
        env.close()
    return obs["rgb_static"], EntitySegmentation(obs["seg_static"], names)


def test_lift_the_red_block_masks_cover_block_and_gripper(frame):
    image, seg = frame
    phrases = entities("lift the red block", "robot")
    assert phrases == ["gripper", "red block"]
    result = ground_and_segment(
        image, phrases, registry.create("grounder", "sim"), registry.create("segmenter", "sim"), segmentation=seg
    )
    assert result.missing == [] and result.warnings == []
    assert [d.phrase for d in result.detections] == phrases
    for det, mask in zip(result.detections, result.masks):
        truth = seg.mask(det.phrase)
        assert truth.sum() > 50, f"{det.phrase} hardly visible in the frame"
        np.testing.assert_array_equal(mask, truth)
        ys, xs = np.nonzero(mask)
        x0, y0, x1, y1 = det.box
        assert x0 <= xs.min() and xs.max() < x1 and y0 <= ys.min() and ys.max() < y1
    # the box segmenter's masks contain the entity pixels too
    boxes = registry.create("segmenter", "box").segment(image, result.boxes)
    for mask, box_mask in zip(result.masks, boxes):
        assert box_mask[mask].all() and box_mask.sum() >= mask.sum()


def test_every_playtable_instruction_names_entities_the_env_renders(frame):
    from visaflow_core.datasets.calvin_tasks import TRAIN_INSTRUCTIONS, VALIDATION_INSTRUCTION

    _, seg = frame
    assert len(TRAIN_INSTRUCTIONS) == len(VALIDATION_INSTRUCTION) == 34
    texts = [t for ts in TRAIN_INSTRUCTIONS.values() for t in ts] + list(VALIDATION_INSTRUCTION.values())
    for text in texts:
        phrases = entities(text, "robot")
        assert phrases[0] == "gripper" and len(phrases) >= 2, f"no object in {text!r}: {phrases}"
        for phrase in phrases:
            assert entity_ids(seg, phrase), f"{phrase!r} (from {text!r}) is not a playtable entity name"


def test_franka_instructions_name_franka_entities():
    franka = pytest.importorskip("visaflow_envs.franka")
    seg = EntitySegmentation(np.zeros((4, 4), np.int16), franka.ENTITY_NAMES)
    for text in franka.INSTRUCTIONS.values():
        phrases = entities(text, "robot")
        assert len(phrases) >= 2 and all(entity_ids(seg, p) for p in phrases), (text, phrases)


def test_cli_ground_on_a_playtable_frame(frame, tmp_path):
    from click.testing import CliRunner
    from PIL import Image
    from visaflow_cli.main import cli

    image, seg = frame
    Image.fromarray(image).save(tmp_path / "frame.png")
    np.savez(tmp_path / "seg.npz", ids=seg.ids, names=json.dumps(seg.names))
    args = ["ground", str(tmp_path / "frame.png"), "--instruction", "lift the red block", "--grounder", "sim",
            "--segmenter", "sim", "--segmentation", str(tmp_path / "seg.npz"), "--out", str(tmp_path / "masks.png"),
            "--json", str(tmp_path / "ground.json")]
    run = CliRunner().invoke(cli, args)
    assert run.exit_code == 0, run.output
    overlay = np.asarray(Image.open(tmp_path / "masks.png"))
    assert overlay.shape == image.shape and (overlay != image).any()
    report = json.loads((tmp_path / "ground.json").read_text())
    assert [d["phrase"] for d in report["detections"]] == ["gripper", "red block"]
    assert report["detections"][1]["mask_pixels"] == int(seg.mask("red block").sum())
    # an entity the frame lacks is a warning, not an error
    run = CliRunner().invoke(cli, args[:-2] + ["--phrases", "red block,hand"])
    assert run.exit_code == 0 and "no detection for 'hand'" in run.output
    run = CliRunner().invoke(cli, args[:6] + ["--segmenter", "nope"])
    assert run.exit_code != 0 and "Available segmenters" in run.output

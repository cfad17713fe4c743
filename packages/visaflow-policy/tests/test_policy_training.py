"""Stage 1 (Eq. 3), stage 2 (Eq. 4), exact resume and the NaN guard, on small synthetic feature stores."""

from __future__ import annotations

import json
import math

import pytest
import torch
from safetensors.torch import load_file
from visaflow_policy import NonFiniteLossError, TrainConfig, finetune, pretrain
from visaflow_policy.datasets import WindowDataset, clips_past, collect_clips, open_stores, split_holdout


def _train(stage, **overrides):
    base = {"batch_size": 16, "warmup_fraction": 0.1, "progress_bar": False, "log_every": 5, "eval_windows": 96}
    return TrainConfig.for_stage(stage, **{**base, **overrides})


def test_stage1_beats_copying_z_then_stage2_trains_from_it(tmp_path, human_store, robot_store, tiny_config, tiny_language):
    run1 = tmp_path / "stage1"
    info = pretrain(human_store, run1, config=tiny_config, language=tiny_language,
                    train=_train("pretrain", max_steps=120, lr=1e-3))
    start, end = info["eval_start"]["obs"], info["eval_end"]["obs"]
    copy = info["eval_end"]["baseline_obs_copy_current_z"]
    assert start == pytest.approx(copy)  # the residual [OBS] head starts at the copy-current-z baseline
    assert end <= 0.7 * copy, (copy, end)  # and learns the sinusoidal motion of the synthetic clips (120 steps: 0.57x)
    assert "| obs |" in (run1 / "summary.md").read_text()
    assert (run1 / "model.safetensors").is_file() and (run1 / "checkpoints" / "last" / "trainer_state.pt").is_file()
    metrics = [json.loads(line) for line in (run1 / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics][-1] == 120 and metrics[-1]["obs"] < metrics[0]["obs"]
    assert "action_head" in info["untrained_modules"] and "obs_head" not in info["untrained_modules"]

    run2 = tmp_path / "stage2"
    info2 = finetune(robot_store, run2, init=run1, language=tiny_language, train=_train("finetune", max_steps=60))
    assert info2["init"]["loaded"] > 0 and info2["init"]["new"] == [] and info2["init"]["mismatched"] == []
    assert {"action_head", "state_proj"} <= set(info2["init"]["not_trained_by_init"])
    assert info2["eval_end"]["act"] < info2["eval_start"]["act"]
    saved = json.loads((run2 / "config.json").read_text())  # state statistics of the training clips, for the agent
    assert len(saved["state_mean"]) == len(saved["state_std"]) == saved["state_dim"] - 1 and min(saved["state_std"]) >= 0.0099
    assert info2["eval_end"]["loss"] < info2["eval_start"]["loss"]
    assert json.loads((run2 / "train_config.json").read_text())["init"] == str(run1)

    wider = finetune(robot_store, tmp_path / "chunk5", init=run1, config=tiny_config.replace(chunk=5),
                     language=tiny_language, train=_train("finetune", max_steps=2))
    assert "action_head.dec_queries" in wider["init"]["mismatched"] and "action_head.dec_queries" in wider["init"]["new"]
    assert wider["init"]["loaded"] == info2["init"]["loaded"] - len(wider["init"]["mismatched"])

    scratch = finetune(robot_store, tmp_path / "scratch", init=None, config=tiny_config, language=tiny_language,
                       train=_train("finetune", max_steps=5))
    assert scratch["init"] is None and scratch["steps"] == 5
    fresh = finetune(robot_store, tmp_path / "blend0", init=run1, config=tiny_config, language=tiny_language,
                     train=_train("finetune", max_steps=2), init_blend=0.0)  # blend 0: the same seed's fresh start
    assert fresh["init"]["blend"] == 0.0 and fresh["eval_start"] == scratch["eval_start"]
    half = finetune(robot_store, tmp_path / "blend05", init=run1, config=tiny_config, language=tiny_language,
                    train=_train("finetune", max_steps=2), init_blend=0.5)
    assert half["eval_start"]["act"] not in (scratch["eval_start"]["act"], info2["eval_start"]["act"])
    image = finetune(robot_store, tmp_path / "image-only", init=run1, config=tiny_config, language=tiny_language,
                     train=_train("finetune", max_steps=2), init_only=["z_norm", "cls_proj", "resampler", "latent_proj"])
    assert image["init"]["only"] == ["z_norm", "cls_proj", "resampler", "latent_proj"]
    assert "blocks.0.qkv.weight" in image["init"]["new"] and "resampler.latents" not in image["init"]["new"]
    assert image["eval_start"]["act"] not in (scratch["eval_start"]["act"], info2["eval_start"]["act"])
    card = (tmp_path / "scratch" / "README.md").read_text()  # the model card carries the run's settings and numbers
    assert '"stage": "finetune"' in card and '"max_steps": 5' in card and "### results" in card

    # predicted vs expert actions over a whole clip, as the agent would act (what action_predictions.png draws)
    from visaflow_policy import VisaFlowModel
    from visaflow_policy.diagnostics import predict_clip_actions, r2_per_dim

    model = VisaFlowModel.from_pretrained(run2)
    dataset = WindowDataset(collect_clips(open_stores(robot_store), "finetune"), model.config, tiny_language, "finetune")
    run = predict_clip_actions(model, dataset, 1)
    length = int(dataset.clips[1][2]["length"])
    assert run["predicted"].shape == run["expert"].shape == (length, 7)
    assert ((run["predicted"][:, 6] >= 0) & (run["predicted"][:, 6] <= 1)).all()
    assert set(run["expert"][:, 6].tolist()) <= {0.0, 1.0}
    assert r2_per_dim(run["expert"], run["expert"])["x"] == 1.0
    with pytest.raises(ValueError, match="stage-2"):
        predict_clip_actions(model, WindowDataset(dataset.clips, model.config, tiny_language, "pretrain"), 0)


def test_killed_and_resumed_run_matches_uninterrupted(tmp_path, robot_store, tiny_config, tiny_language):
    cfg = tiny_config.replace(dropout=0.1)  # dropout and CVAE sampling both draw from the RNG
    kw = {"max_steps": 16, "checkpoint_every": 100, "eval_windows": 8}
    full = finetune(robot_store, tmp_path / "full", config=cfg, language=tiny_language, train=_train("finetune", **kw))
    assert full["steps_per_epoch"] == 12  # 8 clips x 24 windows / 16: the stop below is mid-epoch 0
    stopped = finetune(robot_store, tmp_path / "resumed", config=cfg, language=tiny_language,
                       train=_train("finetune", stop_after=5, **kw))
    assert stopped["stopped_at"] == 5 and not (tmp_path / "resumed" / "model.safetensors").exists()
    resumed = finetune(robot_store, tmp_path / "resumed", config=cfg, language=tiny_language,
                       train=_train("finetune", **kw))
    assert resumed["resumed_from"].endswith("0000005") and resumed["steps"] == 16
    a = load_file(str(tmp_path / "full" / "model.safetensors"))
    b = load_file(str(tmp_path / "resumed" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    steps = json.loads((tmp_path / "resumed" / "run.json").read_text())["steps"]
    assert steps == 16


def test_non_finite_loss_stops_naming_the_step(tmp_path, make_store, tiny_config, tiny_language):
    store = make_store(tmp_path / "huge", n_clips=2, robot=False, scale=1e30)  # finite, but overflows in float32
    with pytest.raises(NonFiniteLossError, match=r"non-finite loss at step 1 "):
        pretrain(store, tmp_path / "run", config=tiny_config, language=tiny_language, train=_train("pretrain", max_steps=3))


def test_dataset_windows_targets_and_errors(tmp_path, human_store, robot_store, tiny_config, tiny_language):
    stores = open_stores([robot_store])
    cfg = tiny_config.replace(z_tokens=17, z_dim=32, lang_dim=tiny_language.dim)
    ds = WindowDataset(collect_clips(stores, "finetune", per_task=3), cfg, tiny_language, "finetune")
    assert len(ds.clips) == 6 and ds.tasks == {"task0": 3, "task1": 3} and len(ds) == 6 * 24
    first = ds[0]  # window ending at step 0: only the last step is real
    assert first["valid"].tolist() == [False, False, False, True]
    assert first["obs_target"].shape == (cfg.history, cfg.fwd_n, cfg.obs_targets, 32)
    assert first["state"].shape == (cfg.history, cfg.state_dim)
    last = ds[23]  # window ending at the clip's last step: no future, chunk truncated
    assert not last["obs_mask"][-1].any() and last["action_mask"][-1].tolist() == [True, False, False]
    assert last["progress"][-1] == 1.0 and set(last["actions"][..., -1].unique().tolist()) <= {0.0, 1.0}
    assert torch.equal(ds[5]["obs_current"][-1], ds[4]["obs_target"][-1, 0])  # copy-current z = pooled z_t
    with pytest.raises(ValueError, match="stage 2 needs robot features"):
        collect_clips(open_stores([human_store]), "finetune")
    with pytest.raises(ValueError, match="no usable clips"):
        collect_clips(stores, "pretrain", domain="human")


def test_holdout_keeps_small_tasks_whole(robot_store):
    clips = collect_clips(open_stores([robot_store]), "finetune")
    n = len(clips)
    train, held = split_holdout(clips, 0.1, min_clips=100)
    assert len(train) == n and held == []
    train, held = split_holdout(clips, 0.25, min_clips=2)
    tasks = {c[2]["task"] for c in held}
    assert held and len(train) + len(held) == n and tasks == {c[2]["task"] for c in clips}
    assert not {c[1] for c in held} & {c[1] for c in train}


def test_holdout_past_scores_the_demos_a_few_demo_run_never_saw(tmp_path, robot_store, tiny_config, tiny_language):
    clips = collect_clips(open_stores([robot_store]), "finetune")  # 8 clips, tasks alternating: 4 a task
    first = {c[1] for c in collect_clips(open_stores([robot_store]), "finetune", per_task=3)}
    past = clips_past(clips, 3)
    assert [c[1] for c in past] == [c[1] for c in clips if c[1] not in first] and len(past) == 2
    info = finetune(robot_store, tmp_path / "k2", config=tiny_config, language=tiny_language,
                    train=_train("finetune", max_steps=2), per_task=2, holdout_past=3)
    assert info["clips"] == 4 and info["eval_on"] == "2 held-out clips"
    assert set(info["held_out_clips"]) == {c[1] for c in past} and not set(info["held_out_clips"]) & first
    assert json.loads((tmp_path / "k2" / "train_config.json").read_text())["holdout_past"] == 3
    whole = finetune(robot_store, tmp_path / "k4", config=tiny_config, language=tiny_language,
                     train=_train("finetune", max_steps=1), per_task=4, holdout_past=4)
    assert whole["eval_on"] == "the 8 training clips (no task has more than 4 clips)" and whole["held_out_clips"] == []
    with pytest.raises(ValueError, match="holdout_past=1 needs per_task <= 1"):
        finetune(robot_store, tmp_path / "bad", config=tiny_config, language=tiny_language,
                 train=_train("finetune", max_steps=1), per_task=2, holdout_past=1)


def test_language_sampled_per_window_from_the_paraphrases(robot_store, tiny_config, tiny_language):
    clips = collect_clips(open_stores([robot_store]), "finetune", per_task=1)
    clips = [(s, cid, {**info, "instructions": [info["instruction"], "another way to say it"]}) for s, cid, info in clips]
    cfg = tiny_config.replace(z_tokens=17, z_dim=32, lang_dim=tiny_language.dim)
    fixed = WindowDataset(clips, cfg, tiny_language, "finetune")
    sampled = WindowDataset(clips, cfg, tiny_language, "finetune", sample_language=True)
    own = fixed[0]["lang"]
    assert all(torch.equal(fixed[0]["lang"], own) for _ in range(5))
    torch.manual_seed(0)
    draws = {tuple(sampled[0]["lang"][:4].tolist()) for _ in range(20)}
    assert len(draws) == 2


def test_bf16_autocast_and_checkpoint_rotation(tmp_path, robot_store, tiny_config, tiny_language):
    info = finetune(robot_store, tmp_path / "bf16", config=tiny_config, language=tiny_language,
                    train=_train("finetune", max_steps=6, bf16=True, checkpoint_every=2, keep_checkpoints=2))
    assert math.isfinite(info["eval_end"]["loss"]) and info["eval_end"]["loss"] < info["eval_start"]["loss"]
    names = sorted(p.name for p in (tmp_path / "bf16" / "checkpoints").iterdir())
    assert names == ["0000004", "0000006", "last"]
    assert (tmp_path / "bf16" / "checkpoints" / "last").resolve().name == "0000006"


def test_a_checkpoint_of_another_config_is_refused_naming_the_difference(tmp_path, robot_store, tiny_config, tiny_language):
    from visaflow_policy.checkpoint import CheckpointMismatchError

    kw = {"max_steps": 4, "checkpoint_every": 2, "eval_windows": 8, "stop_after": 2}
    finetune(robot_store, tmp_path / "run", config=tiny_config, language=tiny_language, train=_train("finetune", **kw))
    other = tiny_config.replace(dropout=0.3)
    with pytest.raises(CheckpointMismatchError, match=r"another model config \(dropout: 0\.\d+ -> 0\.3\)"):
        finetune(robot_store, tmp_path / "run", config=other, language=tiny_language, train=_train("finetune", **kw))


def test_tensorboard_logger_records_what_metrics_jsonl_records(tmp_path, robot_store, tiny_config, tiny_language):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    finetune(robot_store, tmp_path / "tb", config=tiny_config, language=tiny_language,
             train=_train("finetune", max_steps=10, logger="tensorboard"))
    lines = [json.loads(line) for line in (tmp_path / "tb" / "metrics.jsonl").read_text().splitlines()]
    events = EventAccumulator(str(tmp_path / "tb" / "tensorboard"))
    events.Reload()
    loss = events.Scalars("finetune/loss")
    assert [e.step for e in loss] == [r["step"] for r in lines]
    assert [e.value for e in loss] == pytest.approx([r["loss"] for r in lines], rel=1e-6)
    assert "finetune/eval_end/arm" in events.Tags()["scalars"]


def test_an_unknown_or_missing_logger_says_what_to_do(tmp_path, robot_store, tiny_config, tiny_language, monkeypatch):
    import sys

    with pytest.raises(ValueError, match="unknown logger 'wandb': choose one of tensorboard or none"):
        finetune(robot_store, tmp_path / "a", config=tiny_config, language=tiny_language,
                 train=_train("finetune", max_steps=2, logger="wandb"))
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    with pytest.raises(ImportError, match=r"pip install 'visaflow-policy\[tensorboard\]'"):
        finetune(robot_store, tmp_path / "b", config=tiny_config, language=tiny_language,
                 train=_train("finetune", max_steps=2, logger="tensorboard"))


def test_flow_forecast_targets_and_its_stage_1(tmp_path, make_store, tiny_config, tiny_language):
    """flow_forecast = K: each [OBS]_j forecasts the entities' centroid displacement K j steps ahead; the hand of
    the synthetic tracks moves 1 px a step, right or left as the instruction says, so stage 1 can learn it."""
    import numpy as np
    from visaflow_core.featurestore import FeatureStore
    from visaflow_policy.geometry import FLOW_FORECAST_SCALE, flow_centroids

    store = make_store(tmp_path / "tracks", n_clips=8, length=24, seed=3, tracks=True)
    cfg = tiny_config.replace(z_tokens=17, z_dim=32, lang_dim=tiny_language.dim, flow_forecast=2)
    ds = WindowDataset(collect_clips(open_stores([store]), "pretrain"), cfg, tiny_language, "pretrain")
    item = ds[10]  # clip 0 (hand moving right), window ending at step 10: steps 7..10
    assert item["flow_target"].shape == (cfg.history, cfg.fwd_n, cfg.flow_slots, 2)
    step = FLOW_FORECAST_SCALE * 2 / 64  # 1 px a step in a 64 px frame, in [-1, 1] units, x the scale
    torch.testing.assert_close(item["flow_target"][-1, :, 0], torch.tensor([[2 * step, 0.0], [4 * step, 0.0],
                                                                          [6 * step, 0.0]]))
    assert not item["flow_target"][-1, :, 1].any()  # the object is still
    assert item["flow_mask"][-1, :, :2].all() and not item["flow_mask"][..., 2].any()  # no third entity
    assert not item["flow_mask"][0, :, 1].any()  # step 7: the object is hidden
    assert item["flow_mask"][-1, :, 0].all() and not ds[22]["flow_mask"][-1, :, 0].any()  # past the clip's end
    tracks = FeatureStore(store).load("clip001", ["points", "visible"])  # the hand moving left
    c = flow_centroids(tracks["points"], tracks["visible"], [4, 4], (64, 64), slots=3)
    assert c.shape == (24, 3, 3) and c[6, 1, 0] == 0.0 and c[0, 1, 0] == 1.0
    np.testing.assert_allclose(c[1, 0, 1] - c[0, 0, 1], -2 / 64, atol=1e-6)  # task 1 moves left

    info = pretrain(store, tmp_path / "stage1", config=cfg, language=tiny_language,
                    train=_train("pretrain", max_steps=120, lr=1e-3))
    end = info["eval_end"]
    assert end["flow"] < 0.5 * end["baseline_flow_still"], end  # it learns where the hand goes (0.35x)
    assert info["eval_end"]["loss"] == pytest.approx(end["obs"] + 0.1 * end["flow"], rel=1e-5)
    assert "| flow |" in (tmp_path / "stage1" / "summary.md").read_text()
    assert "flow_head" not in info["untrained_modules"]
    with pytest.raises(ValueError, match="flow_forecast must be >= 0"):
        cfg.replace(flow_forecast=-1)
    from visaflow_policy import VisaFlowModel

    assert not hasattr(VisaFlowModel(cfg.replace(flow_forecast=0)), "flow_head")  # off: the model as before


def test_each_stage_standardises_z_with_its_own_clips(tmp_path, human_store, robot_store, tiny_config, tiny_language):
    config = tiny_config.replace(z_standardise=True)
    run1 = tmp_path / "stage1"
    pretrain(human_store, run1, config=config, language=tiny_language, train=_train("pretrain", max_steps=2))
    run2 = tmp_path / "stage2"
    finetune(robot_store, run2, init=run1, config=config, language=tiny_language, train=_train("finetune", max_steps=2))
    for run, store, stage in ((run1, human_store, "pretrain"), (run2, robot_store, "finetune")):
        saved = json.loads((run / "config.json").read_text())
        clips = json.loads((run / "run.json").read_text())["held_out_clips"]
        trained = [c for c in collect_clips(open_stores(store), stage) if c[1] not in clips]
        z = torch.cat([torch.from_numpy(s.load(cid, keys=["z"])["z"]).double() for s, cid, _ in trained])
        assert torch.allclose(torch.tensor(saved["z_mean"]), torch.stack([z[:, 0].mean(0), z[:, 1:].mean((0, 1))]).float(),
                              atol=1e-4)
        assert torch.allclose(torch.tensor(saved["z_std"]),
                              torch.stack([z[:, 0].std(0, unbiased=False), z[:, 1:].std((0, 1), unbiased=False)]).float().clamp_min(1e-3),
                              atol=1e-4)
    assert json.loads((run1 / "config.json").read_text())["z_mean"] != json.loads((run2 / "config.json").read_text())["z_mean"]

"""`python -m visaflow_policy.trainer` has one option per TrainConfig setting, so the two cannot drift."""

from __future__ import annotations

from dataclasses import fields

from visaflow_policy import LossWeights, TrainConfig
from visaflow_policy.trainer import parse_command_line

# a value other than the finetune default for every TrainConfig field
CHANGED = {"epochs": 3.5, "max_steps": 7, "batch_size": 4, "lr": 0.5, "weight_decay": 0.2, "warmup_fraction": 0.5,
           "min_lr_ratio": 0.1, "grad_clip": 0.0, "bf16": True, "seed": 3, "device": "cpu", "num_workers": 1,
           "log_every": 2, "checkpoint_every": 3, "keep_checkpoints": 0, "eval_windows": 5, "holdout": 0.0,
           "holdout_min_clips": 2, "resume": False, "stop_after": 4, "progress_bar": False, "logger": "tensorboard",
           "loss": LossWeights(arm=2.0, gripper=0.5, kl=0.0, lambda_fwd=1.5, lambda_prog=0.25, lambda_flow=0.75)}


def _option(name: str, value) -> list[str]:
    flag = "--" + name.replace("_", "-")
    if isinstance(value, bool):
        return [flag if value else flag.replace("--", "--no-", 1)]
    return [flag, str(value)]


def test_every_train_config_field_is_an_option():
    default = TrainConfig.for_stage("finetune")
    assert set(CHANGED) == {f.name for f in fields(TrainConfig)}
    assert all(getattr(default, k) != v for k, v in CHANGED.items() if k != "loss")
    assert all(getattr(default.loss, f.name) != getattr(CHANGED["loss"], f.name) for f in fields(LossWeights))
    argv = ["finetune", "--store", "S", "--out", "O"]
    for name, value in CHANGED.items():
        if name == "loss":
            for f in fields(LossWeights):
                argv += _option(f"loss_{f.name}", getattr(value, f.name))
        else:
            argv += _option(name, value)
    args, train = parse_command_line(argv)
    assert train == TrainConfig.for_stage("finetune", **CHANGED) and args.store == ["S"]


def test_unset_options_keep_the_stage_defaults():
    _, train = parse_command_line(["pretrain", "--store", "S", "--out", "O", "--loss-kl", "0.5"])
    assert train == TrainConfig.for_stage("pretrain", loss=LossWeights(kl=0.5))
    assert train.lr == 3.6e-4

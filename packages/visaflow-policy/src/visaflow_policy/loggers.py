"""Optional experiment loggers beside OUT/metrics.jsonl (which is always written): `TrainConfig.logger`.

`"tensorboard"` writes event files to OUT/tensorboard (view: `tensorboard --logdir OUT`), one scalar per
metrics.jsonl field under `STAGE/NAME`, and the end-of-run evaluation under `STAGE/eval_end/NAME`.
"""

from __future__ import annotations

from pathlib import Path

from visaflow_core.extras import MissingExtraError

LOGGERS = ("tensorboard",)


class TensorBoardLogger:
    """Scalars to OUT/tensorboard through torch.utils.tensorboard's SummaryWriter."""

    def __init__(self, out_dir: Path, stage: str):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as exc:
            raise MissingExtraError(
                f"logger='tensorboard' needs tensorboard: pip install 'visaflow-policy[tensorboard]' ({exc})") from exc
        self.stage = stage
        self.writer = SummaryWriter(log_dir=str(Path(out_dir) / "tensorboard"))

    def log(self, values: dict[str, float], step: int, group: str | None = None) -> None:
        prefix = f"{self.stage}/{group}/" if group else f"{self.stage}/"
        for name, value in values.items():
            if name != "step" and isinstance(value, int | float):
                self.writer.add_scalar(prefix + name, value, step)

    def close(self) -> None:
        self.writer.close()


def make_logger(name: str | None, out_dir: Path, stage: str) -> TensorBoardLogger | None:
    """The logger `name` names (None or "none": only metrics.jsonl)."""
    if name in (None, "", "none"):
        return None
    if name == "tensorboard":
        return TensorBoardLogger(out_dir, stage)
    raise ValueError(f"unknown logger {name!r}: choose one of {', '.join(LOGGERS)} or none")

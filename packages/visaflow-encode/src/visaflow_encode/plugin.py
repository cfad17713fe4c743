"""Built-in visaflow-encode plugins: the frozen `mae` and `dino` encoders (heavy imports stay lazy)."""

from __future__ import annotations

from typing import Any

from visaflow_core import hookimpl


def _mae(**options: Any):
    from visaflow_encode.encoders import MAEEncoder

    return MAEEncoder(**options)


def _dino(**options: Any):
    from visaflow_encode.encoders import DinoEncoder

    return DinoEncoder(**options)


@hookimpl
def register_encoders(register) -> None:
    """Register the frozen ViT-MAE ("mae") and DINOv2 ("dino") encoders."""
    register("mae", _mae)
    register("dino", _dino)

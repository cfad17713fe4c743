"""Helpers for the optional execution engines (Ray), shared by every package that starts one."""

from __future__ import annotations

import os
import sys


def prepare_local_ray() -> None:
    """Call before `ray.init` of a LOCAL cluster (not `address=`): Ray >= 2.45 would re-run every worker
    through `uv run`, uploading the working tree, whenever the driver runs under uv; local workers share
    this interpreter and environment, so that is switched off (RAY_ENABLE_UV_RUN_RUNTIME_ENV=0 unless the
    user set it). Ray reads the flag once, on its first import, so when Ray is already imported (by the
    caller, pytest.importorskip("ray"), ...) the value is applied to its constants module too."""
    os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
    constants = sys.modules.get("ray._private.ray_constants")
    if hasattr(constants, "RAY_ENABLE_UV_RUN_RUNTIME_ENV"):
        constants.RAY_ENABLE_UV_RUN_RUNTIME_ENV = os.environ["RAY_ENABLE_UV_RUN_RUNTIME_ENV"].lower() in ("1", "true")

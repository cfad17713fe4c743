"""`visaflow_core.engines.prepare_local_ray`: Ray's uv-run runtime env is off for local clusters, even after import."""

from __future__ import annotations

import os
import sys
import types

from visaflow_core.engines import prepare_local_ray


def test_prepare_local_ray_sets_the_flag_and_patches_an_imported_ray(monkeypatch):
    monkeypatch.delenv("RAY_ENABLE_UV_RUN_RUNTIME_ENV", raising=False)
    constants = types.SimpleNamespace(RAY_ENABLE_UV_RUN_RUNTIME_ENV=True)  # what Ray read on its import
    monkeypatch.setitem(sys.modules, "ray._private.ray_constants", constants)
    prepare_local_ray()
    assert os.environ["RAY_ENABLE_UV_RUN_RUNTIME_ENV"] == "0" and constants.RAY_ENABLE_UV_RUN_RUNTIME_ENV is False
    monkeypatch.setenv("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "1")  # a user's explicit choice is kept
    prepare_local_ray()
    assert constants.RAY_ENABLE_UV_RUN_RUNTIME_ENV is True

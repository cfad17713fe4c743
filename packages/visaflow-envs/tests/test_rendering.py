"""Headless MuJoCo backend selection (visaflow_envs.rendering)."""

from __future__ import annotations

import os

import pytest
from visaflow_envs import rendering


@pytest.fixture
def fresh(monkeypatch):
    """rendering with its cache cleared and MUJOCO_GL / PYOPENGL_PLATFORM restored afterwards."""
    monkeypatch.setattr(rendering, "_cached", None)
    for name in ("MUJOCO_GL", "PYOPENGL_PLATFORM"):
        monkeypatch.setenv(name, "")  # records the original value, so teardown restores it
        monkeypatch.delenv(name)
    return rendering


def test_existing_mujoco_gl_is_respected(fresh, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "OSMesa")
    assert fresh.mujoco_backend() == "osmesa"
    assert fresh.mujoco_backend() == "osmesa"  # cached
    assert os.environ["PYOPENGL_PLATFORM"] == "osmesa"


def test_probe_picks_a_backend_that_renders(fresh):
    chosen = fresh.mujoco_backend()
    assert chosen in fresh.CANDIDATES
    assert os.environ["MUJOCO_GL"] == chosen
    ok, why = fresh.probe(chosen)
    assert ok, why


def test_no_working_backend_says_what_to_install(fresh, monkeypatch):
    monkeypatch.setattr(fresh, "CANDIDATES", ("no-such-gl",))
    with pytest.raises(RuntimeError, match="libosmesa6"):
        fresh.mujoco_backend()

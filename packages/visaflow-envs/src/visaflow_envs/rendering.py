"""Headless MuJoCo rendering: pick the OpenGL backend (EGL, else OSMesa) before mujoco is imported.

MuJoCo reads ``MUJOCO_GL`` when ``mujoco`` is first imported, so call :func:`mujoco_backend` before that
import (``visaflow_envs.franka`` does). An existing ``MUJOCO_GL`` is respected as is; otherwise each
backend is probed in a subprocess (a broken GL stack can abort the process, so never probe in-process),
and the answer is cached for this process and exported to child processes through the environment.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys

_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 8, 8)\n"
    "r.update_scene(mujoco.MjData(m))\n"
    "assert r.render().shape == (8, 8, 3)\n"
)

#: backends probed in order when MUJOCO_GL is unset
CANDIDATES = ("egl", "osmesa")

_cached: str | None = None


def _preload_triton() -> None:
    """Load triton (torch's GPU compiler) before Mesa's GL libraries, if it is installed.

    Both bundle LLVM: importing triton after MuJoCo has loaded Mesa's EGL/OSMesa (llvmpipe)
    segfaults the process, and transformers imports triton through torch._dynamo. The other order is safe.
    """
    import importlib.util

    if "triton" not in sys.modules and importlib.util.find_spec("triton") is not None:
        with contextlib.suppress(Exception):  # a broken triton only matters to code that uses it
            import triton  # noqa: F401


def probe(backend: str, timeout: float = 60.0) -> tuple[bool, str]:
    """Render an 8x8 image with `backend` in a fresh interpreter -> (works, last line of its stderr)."""
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return False, f"timed out after {timeout:.0f} s"
    lines = proc.stderr.strip().splitlines()
    return proc.returncode == 0, (lines[-1] if lines else "")


def mujoco_backend() -> str:
    """The MuJoCo GL backend this process uses ("egl" or "osmesa", or the user's MUJOCO_GL).

    Sets MUJOCO_GL and PYOPENGL_PLATFORM when they are unset. Raises RuntimeError with the packages
    to install when no headless backend works.
    """
    global _cached
    if _cached is not None:
        return _cached
    _preload_triton()
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not chosen:
        errors = {}
        for backend in CANDIDATES:
            ok, why = probe(backend)
            if ok:
                chosen = backend
                break
            errors[backend] = why
        else:
            raise RuntimeError(
                "no headless OpenGL backend works for MuJoCo: "
                + "; ".join(f"{b}: {e or 'failed'}" for b, e in errors.items())
                + ". Install EGL (apt-get install libegl1 libgl1) or OSMesa (apt-get install libosmesa6), "
                "or set MUJOCO_GL to a backend that works (egl, osmesa, glfw)."
            )
        os.environ["MUJOCO_GL"] = chosen
        os.environ["PYOPENGL_PLATFORM"] = chosen  # what the probe ran with
    elif chosen in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    _cached = chosen
    return chosen

"""`visaflow plugins list` and `visaflow info`."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import click

PACKAGES = (
    "visaflow-core", "visaflow-ground", "visaflow-track", "visaflow-encode", "visaflow-policy",
    "visaflow-envs", "visaflow-cli",
)
OPTIONAL = ("torch", "transformers", "huggingface-hub", "timm", "segment-anything", "groundingdino-py",
            "gymnasium-robotics", "pybullet", "mujoco", "av", "ray", "cotracker")

# Each probe runs in a fresh interpreter: render backends are process-global and may crash the process.
RENDER_PROBES = {
    "pybullet TinyRenderer": (
        "import pybullet as p; c=p.connect(p.DIRECT);"
        "img=p.getCameraImage(32,32,renderer=p.ER_TINY_RENDERER,physicsClientId=c); assert img[0]==32"
    ),
    "pybullet EGL": (
        "import pybullet as p, pkgutil; c=p.connect(p.DIRECT);"
        "egl=pkgutil.get_loader('eglRenderer'); assert egl is not None, 'no eglRenderer';"
        "pid=p.loadPlugin(egl.get_filename(),'_eglRendererPlugin',physicsClientId=c); assert pid>=0;"
        "img=p.getCameraImage(32,32,renderer=p.ER_BULLET_HARDWARE_OPENGL,physicsClientId=c); assert img[0]==32"
    ),
    "MuJoCo EGL": "egl",
    "MuJoCo OSMesa": "osmesa",
}
MUJOCO_PROBE = (
    "import mujoco; m=mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>');"
    "r=mujoco.Renderer(m,16,16); d=mujoco.MjData(m); mujoco.mj_forward(m,d); r.update_scene(d); r.render()"
)


PLURALS = {"policy": "policies", "language": "language encoders"}


@click.group("plugins")
def plugins() -> None:
    """Inspect installed visaflow plugins."""


@plugins.command("list")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list of {kind, name, distribution, version}.")
def plugins_list(as_json: bool) -> None:
    """List every registered grounder, segmenter, tracker, encoder, language encoder, policy and env."""
    from visaflow_core import registry

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", registry.PluginWarning)
        rows = [
            {"kind": e.kind, "name": e.name, "distribution": e.distribution, "version": e.version}
            for e in registry.entries()
        ]
    for w in caught:
        click.echo(f"warning: {w.message}", err=True)
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    width = max([len(r["name"]) for r in rows] + [4])
    for kind in registry.KINDS:
        click.echo(click.style(PLURALS.get(kind, f"{kind}s"), bold=True))
        for r in (r for r in rows if r["kind"] == kind):
            click.echo(f"  {r['name']:<{width}}  {r['distribution'] or '-'} {r['version'] or ''}")


def _version(dist: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def _probe(code: str, env: dict[str, str] | None = None, timeout: float = 60) -> tuple[bool, str]:
    try:
        out = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=timeout,
                             env={**os.environ, **(env or {})})
    except subprocess.TimeoutExpired:
        return False, "timed out"
    if out.returncode == 0:
        return True, "works"
    lines = (out.stderr or out.stdout).strip().splitlines()
    return False, lines[-1] if lines else f"exit {out.returncode}"


def render_backends() -> dict[str, tuple[bool, str]]:
    """Which headless render backends work on this machine, each probed in a subprocess."""
    result = {}
    for name, code in RENDER_PROBES.items():
        if name.startswith("MuJoCo"):
            result[name] = _probe(MUJOCO_PROBE, env={"MUJOCO_GL": code, "PYOPENGL_PLATFORM": code})
        else:
            result[name] = _probe(code)
    return result


def torch_summary() -> str:
    try:
        import torch
    except Exception as exc:  # noqa: BLE001 - never crash on a missing optional part
        return f"not available ({exc.__class__.__name__})"
    cuda = torch.cuda.is_available()
    device = f"cuda ({torch.cuda.get_device_name(0)})" if cuda else "cpu"
    return f"{torch.__version__}, device {device}, {torch.get_num_threads()} CPU threads"


def _binary_owner(distributions: list[str]) -> str | None:
    """The distribution whose RECORD hash matches the cv2 extension binary on disk: the one `import cv2` loads.

    opencv-python and opencv-python-headless write the same cv2/ files, so with both installed the last
    one installed owns the binary.
    """
    from importlib.metadata import distribution

    for name in distributions:
        for file in distribution(name).files or []:
            if file.parts[0] != "cv2" or not file.name.endswith((".so", ".pyd")) or file.hash is None:
                continue
            path = Path(file.locate())
            if file.hash.mode == "sha256" and path.is_file():
                digest = base64.urlsafe_b64encode(hashlib.sha256(path.read_bytes()).digest()).rstrip(b"=").decode()
                if digest == file.hash.value:
                    return name
    return None


def opencv_summary() -> dict[str, str]:
    """The cv2 that is imported: version, GUI backend (build information), folder, the wheel its binary is from."""
    try:
        import cv2
    except Exception as exc:  # noqa: BLE001 - never crash on a missing optional part
        return {"error": f"not available ({exc.__class__.__name__}: {exc})"}
    from importlib.metadata import packages_distributions

    build = cv2.getBuildInformation().splitlines()
    gui = next((line.split(":", 1)[1].strip() for line in build if line.strip().startswith("GUI:")), "unknown")
    installed = sorted(set(packages_distributions().get("cv2", [])))
    return {
        "version": cv2.__version__,
        "gui": gui,
        "path": str(Path(cv2.__file__).parent),
        "distribution": _binary_owner(installed) or "unknown",
        "installed": ", ".join(installed) or "none",
    }


@click.command("info")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def info(as_json: bool) -> None:
    """Package versions, torch and device, the imported OpenCV, and which render backends work here."""
    report = {
        "python": sys.version.split()[0],
        "packages": {p: _version(p) for p in PACKAGES},
        "optional": {p: _version(p) for p in OPTIONAL},
        "torch": torch_summary(),
        "opencv": opencv_summary(),
        "render": {k: {"ok": ok, "detail": d} for k, (ok, d) in render_backends().items()},
    }
    try:
        from visaflow_envs.rendering import mujoco_backend

        report["mujoco_backend"] = mujoco_backend()
    except Exception as exc:  # noqa: BLE001 - the envs package may be absent or its backend unavailable
        report["mujoco_backend"] = f"unavailable ({exc.__class__.__name__}: {exc})"
    if as_json:
        click.echo(json.dumps(report, indent=2))
        return
    click.echo(f"python {report['python']}")
    for section in ("packages", "optional"):
        click.echo(click.style(section, bold=True))
        for name, ver in report[section].items():
            click.echo(f"  {name:<24} {ver or 'not installed'}")
    click.echo(click.style("torch", bold=True) + f"  {report['torch']}")
    cv = report["opencv"]
    click.echo(click.style("opencv", bold=True) + "  " + (cv.get("error") or (
        f"{cv['version']} from {cv['distribution']}, GUI {cv['gui']}, {cv['path']} (installed: {cv['installed']})")))
    click.echo(click.style("render backends", bold=True))
    for name, r in report["render"].items():
        click.echo(f"  {name:<24} {'ok ' if r['ok'] else 'no '} {r['detail']}")
    click.echo(f"  MuJoCo backend chosen: {report['mujoco_backend']}")


COMMANDS = [plugins, info]

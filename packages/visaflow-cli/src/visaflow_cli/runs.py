"""Run folders: resolved config, versions and git revision, logs, per-stage completion markers.

    RUN_DIR/
      config.toml, config.json     the resolved configuration
      versions.json                package versions, python, torch, git revision
      run.log                      everything logged during the run
      stages/<name>.json           written when a stage finishes: a resumed run skips it
      ...                          stage outputs (features/, pretrain/, finetune/, eval/, results.*)
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from visaflow_cli.config import to_toml

PACKAGES = ("visaflow-core", "visaflow-ground", "visaflow-track", "visaflow-encode", "visaflow-policy",
            "visaflow-envs", "visaflow-cli", "torch", "transformers", "pybullet", "mujoco", "opencv-python-headless")

log = logging.getLogger("visaflow")


def git_revision() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], check=False, capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).parent)
        dirty = subprocess.run(["git", "status", "--porcelain"], check=False, capture_output=True, text=True, timeout=5,
                               cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return None
    return (out.stdout.strip() + ("-dirty" if dirty else "")) if out.returncode == 0 else None


def versions() -> dict[str, Any]:
    found = {}
    for dist in PACKAGES:
        try:
            found[dist] = version(dist)
        except PackageNotFoundError:
            found[dist] = None
    return {"python": sys.version.split()[0], "packages": found, "git": git_revision()}


class RunConflictError(RuntimeError):
    """A run folder holds a run of another configuration."""


def config_differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """'key: old -> new' for every leaf where two JSON-like configs differ; a key one side lacks and the other holds as
    None is no difference (a setting added since, at its default), so a newer version resumes an older run folder."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [d for k in {**old, **new} for d in config_differences(old.get(k, "<unset>"), new.get(k, "<unset>"),
                                                                        f"{prefix}{k}.")]
    same = old == new or (old, new) in (("<unset>", None), (None, "<unset>"))
    return [] if same else [f"{prefix.rstrip('.')}: {old!r} -> {new!r}"]


def write_atomic(path: Path, text: str) -> None:
    """Write `text` to `path` so that a reader in another process sees the old file or the new one, never half."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def move_aside(root: Path) -> Path:
    """Rename the folder `root` to a free sibling ROOT.previous-YYYYmmdd-HHMMSS[-k] and return that path."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target, k = root.with_name(f"{root.name}.previous-{stamp}"), 1
    while target.exists():
        target, k = root.with_name(f"{root.name}.previous-{stamp}-{k}"), k + 1
    root.rename(target)
    return target


def _writes_to(handler: logging.Handler, path: str) -> bool:
    """Whether `handler` is a FileHandler whose open file is the one now at `path` (not one moved aside since)."""
    if not isinstance(handler, logging.FileHandler) or handler.baseFilename != path or handler.stream is None:
        return False
    try:
        return os.path.samestat(os.fstat(handler.stream.fileno()), os.stat(path))
    except OSError:
        return False


class Run:
    """A run folder; `stage(name, fn)` runs `fn()` once and records its JSON-able result.

    Rerunning with the same configuration resumes; with another one, RunConflictError names the keys that
    differ, unless `force`, which moves the old folder aside (ROOT.previous-<time>) and starts afresh."""

    def __init__(self, root: str | Path, config: dict[str, Any], force: bool = False):
        self.root = Path(root)
        self.config = config
        previous = self.root / "config.json"
        if previous.exists():
            diff = config_differences(json.loads(previous.read_text()), json.loads(json.dumps(config)))
            if diff and not force:
                shown = "\n".join(f"  - {d}" for d in diff[:8]) + (f"\n  - ... {len(diff) - 8} more" if len(diff) > 8 else "")
                raise RunConflictError(
                    f"run folder {self.root} holds a run of another configuration:\n{shown}\n"
                    "Rerun with its settings to resume it, give a new --out, or pass --force to move it aside "
                    f"({self.root.name}.previous-<time>) and start afresh.")
            if diff:
                log.warning("moved the earlier run of %s to %s", self.root, move_aside(self.root))
        self.root.mkdir(parents=True, exist_ok=True)
        # atomic: the processes of `run_in_processes` open the same folder at once and read config.json
        write_atomic(self.root / "config.json", json.dumps(config, indent=2))
        write_atomic(self.root / "config.toml", to_toml(config))
        write_atomic(self.root / "versions.json", json.dumps(versions(), indent=2))
        (self.root / "stages").mkdir(exist_ok=True)
        self._attach_log()

    def _attach_log(self) -> None:
        """run.log gets everything logged, once: a second Run of the same folder in one process (a stage run in
        process by `map_in_processes`) does not attach it again."""
        path = str((self.root / "run.log").resolve())
        root = logging.getLogger()
        if not any(_writes_to(h, path) for h in root.handlers):
            handler = logging.FileHandler(path)
            handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
            root.addHandler(handler)
        if root.level > logging.INFO or root.level == logging.NOTSET:
            root.setLevel(logging.INFO)

    def path(self, *parts: str) -> Path:
        return self.root.joinpath(*parts)

    def done(self, name: str) -> dict[str, Any] | None:
        marker = self.root / "stages" / f"{name}.json"
        return json.loads(marker.read_text()) if marker.exists() else None

    def stage(self, name: str, fn: Callable[[], dict[str, Any] | None], key: Any = None) -> dict[str, Any]:
        """Run `fn` unless stage `name` already finished with the same `key` (its inputs)."""
        marker = self.root / "stages" / f"{name}.json"
        previous = self.done(name)
        key = json.loads(json.dumps(key))
        if previous is not None and previous.get("key") == key:
            log.info("stage %s already finished, skipping (delete %s to redo it)", name, marker)
            return previous["result"]
        log.info("stage %s: starting", name)
        start = time.time()
        result = fn() or {}
        record = {"key": key, "result": result, "seconds": round(time.time() - start, 2)}
        write_atomic(marker, json.dumps(record, indent=2, default=str))
        log.info("stage %s: done in %.1f s", name, record["seconds"])
        return json.loads(json.dumps(result, default=str))

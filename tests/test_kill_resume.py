"""Fault tests: a real `visaflow` process killed with SIGKILL at a seeded random point of its work, then rerun,
ends with the same result as an uninterrupted run (array for array; the trained weights exactly), and no
reader ever sees a half-written file.

`visaflow extract` has its own kill test in visaflow-encode's tests (test_extract.py). `visaflow eval --tasks`
(single-task evaluation) does not resume yet; the multistep protocol does (its sequences.jsonl).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow
EXE = str(Path(sys.executable).with_name("visaflow"))
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _run(args: list[str], timeout: int = 600) -> None:
    done = subprocess.run([EXE, *args], capture_output=True, text=True, timeout=timeout, env=ENV, check=False)
    assert done.returncode == 0, done.stderr[-3000:]


def _kill_when(args: list[str], ready: Callable[[], bool], timeout: float = 600) -> None:
    """Start `visaflow ARGS`, SIGKILL it as soon as `ready()` holds, and check it really died mid-way."""
    proc = subprocess.Popen([EXE, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=ENV)
    start = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            pytest.fail(f"the run finished (rc {proc.returncode}) before the kill point: {proc.stderr.read()[-2000:]!r}")
        if time.monotonic() - start > timeout:
            proc.kill()
            pytest.fail("the kill point was never reached")
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    assert proc.returncode == -signal.SIGKILL


def _npz_arrays(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for path in sorted(folder.rglob("*.npz")):
        with np.load(path, allow_pickle=True) as data:
            out[str(path.relative_to(folder))] = {k: data[k] for k in data.files}
    return out


def _assert_same_arrays(a: Path, b: Path) -> None:
    left, right = _npz_arrays(a), _npz_arrays(b)
    assert left.keys() == right.keys() and left
    for name in left:
        assert left[name].keys() == right[name].keys(), name
        for key in left[name]:
            x, y = left[name][key], right[name][key]
            assert x.dtype == y.dtype and np.array_equal(x, y), (name, key)


def _no_partial_files(folder: Path) -> None:
    leftovers = [p for p in folder.rglob("*") if p.name.endswith((".tmp", ".partial"))]
    assert not leftovers, leftovers


def test_data_generate_killed_then_resumed_equals_uninterrupted(tmp_path):
    args = ["data", "generate", "--env", "playtable", "--scenes", "D", "--tasks", "open_drawer,turn_on_led",
            "--per-task", "2", "--val-scenes", "", "--seed", "3", "--language", "none", "--out"]
    _run([*args, str(tmp_path / "clean")])
    clean = tmp_path / "clean" / "training"
    total = len(list(clean.glob("episode_*.npz")))
    stop = int(np.random.default_rng(11).integers(total // 5, total * 4 // 5))  # a seeded random frame
    killed = tmp_path / "killed" / "training"
    _kill_when([*args, str(tmp_path / "killed")], lambda: len(list(killed.glob("episode_*.npz"))) >= stop)
    if (killed / "lang_annotations" / "auto_lang_ann.npy").exists():  # what a reader sees now: whole episodes only
        from visaflow_core.datasets.calvin import CalvinDataset

        ds = CalvinDataset(tmp_path / "killed", "training")
        assert all(len(ds.clip(a).frames) == a.end - a.start + 1 for a in ds.annotations)
    _run([*args, str(tmp_path / "killed")])
    _no_partial_files(killed)
    _assert_same_arrays(clean, killed)
    for name in ("ep_start_end_ids.npy", "scene_info.npy"):
        assert np.array_equal(np.load(clean / name, allow_pickle=True), np.load(killed / name, allow_pickle=True))


def test_videos_generate_killed_then_resumed_equals_uninterrupted(tmp_path):
    from visaflow_core.video import read_video

    args = ["videos", "generate", "--n", "8", "--size", "64", "--min-frames", "12", "--max-frames", "14", "--seed", "2",
            "--out"]
    _run([*args, str(tmp_path / "clean")])
    clips = sorted((tmp_path / "clean").rglob("*.webm")) or sorted((tmp_path / "clean").rglob("*.mp4"))
    assert len(clips) == 8
    stop = int(np.random.default_rng(12).integers(2, 7))
    killed = tmp_path / "killed"
    _kill_when([*args, str(killed)], lambda: len(list(killed.rglob(f"*{clips[0].suffix}"))) >= stop)
    assert all(len(read_video(p)) >= 12 for p in killed.rglob(f"*{clips[0].suffix}"))  # every clip there is whole
    complete = len(list(killed.rglob("*.seg.npz")))  # a clip is done once its sidecar follows its video
    _run([*args, str(killed)])
    _no_partial_files(killed)
    for clip in clips:
        other = killed / clip.relative_to(tmp_path / "clean")
        assert np.array_equal(read_video(clip), read_video(other)), clip.name
    for index in ("labels.json", "train.json", "validation.json"):  # generator.json holds timings
        assert json.loads((tmp_path / "clean" / index).read_text()) == json.loads((killed / index).read_text()), index
    _assert_same_arrays(tmp_path / "clean", killed)
    assert json.loads((killed / "generator.json").read_text())["reused"] >= max(complete, 1)  # it did resume


def test_finetune_killed_then_resumed_ends_with_the_same_weights(tmp_path):
    from safetensors.numpy import load_file

    data = tmp_path / "robot"
    _run(["data", "generate", "--env", "playtable", "--scenes", "D", "--tasks", "open_drawer", "--per-task", "2",
          "--val-scenes", "", "--seed", "5", "--language", "none", "--out", str(data)])
    args = ["finetune", "--robot", str(data), "--set", "finetune.steps=60",
            "--set", "finetune.batch_size=4", "--set", "threads=1", "--set", "flow.points=32", "--out"]
    _run([*args, str(tmp_path / "clean")])
    killed = tmp_path / "killed"
    checkpoints = killed / "train" / "finetune-wo-pre" / "checkpoints"
    _kill_when([*args, str(killed)], lambda: (checkpoints / "last").exists())  # after the step-30 checkpoint
    assert load_file((checkpoints / "last").resolve() / "model.safetensors")  # the checkpoint a resume reads is whole
    _run([*args, str(killed)])
    _no_partial_files(killed)
    weights = [load_file(run / "train" / "finetune-wo-pre" / "model.safetensors") for run in (tmp_path / "clean", killed)]
    assert weights[0].keys() == weights[1].keys()
    for key in weights[0]:
        assert np.array_equal(weights[0][key], weights[1][key]), key
    report = json.loads((killed / "train" / "finetune-wo-pre" / "run.json").read_text())
    assert report["resumed_from"], "the rerun did not resume from the checkpoint"


def test_eval_killed_then_resumed_equals_uninterrupted(tmp_path):
    args = ["eval", "--policy", "expert", "--sequences", "6", "--seed", "4", "--videos", "0", "--out"]
    _run([*args, str(tmp_path / "clean")])
    journal = tmp_path / "killed" / "sequences.jsonl"
    stop = int(np.random.default_rng(13).integers(1, 5))  # finished sequences before the kill

    def finished() -> int:
        return len(journal.read_text().splitlines()) - 1 if journal.is_file() else 0

    _kill_when([*args, str(tmp_path / "killed")], lambda: finished() >= stop)
    assert not (tmp_path / "killed" / "results.json").exists()  # no half result: only the journal
    _run([*args, str(tmp_path / "killed")])
    _no_partial_files(tmp_path / "killed")
    clean, killed = (json.loads((tmp_path / run / "results.json").read_text()) for run in ("clean", "killed"))
    assert clean.pop("resumed_sequences") == 0 and killed.pop("resumed_sequences") >= stop  # it did resume
    assert clean == killed and clean["sequences"] == 6

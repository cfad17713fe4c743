"""The multistep protocol on the playtable with the scripted expert: in process, over a process pool, over a Ray
head node on 127.0.0.1, and from the CLI."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from visaflow_core.video import video_info
from visaflow_envs.calvin.evaluate import evaluate_multistep, protocol_for
from visaflow_envs.playtable import PlaytableEnv
from visaflow_envs.playtable.expert import ExpertPolicy

STATE = {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed", "red_block": "table",
         "blue_block": "slider_left", "pink_block": "table", "grasped": 0}
SEQUENCES = [(STATE, ("turn_on_led", "open_drawer")), ({**STATE, "led": 1, "drawer": "open"}, ("turn_off_led", "close_drawer"))]


def make_env(render: bool):
    return PlaytableEnv(scene="D", render=render)


def make_expert(env, seed: int):
    return ExpertPolicy(env=env, seed=seed)


def _outcome(results):
    return [(r["completed"], [(s["task"], s["success"], s["steps"]) for s in r["subtasks"]]) for r in results["sequence_results"]]


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    return out, evaluate_multistep(make_env, make_expert, SEQUENCES, seed=3, workers=1, out_dir=out, videos=1,
                                   progress=False, ep_len=150, render=False, label="expert")


def test_expert_completes_and_outputs_are_written(local_run):
    out, res = local_run
    assert res["sequences"] == 2 and res["avg_len"] == 2.0
    assert res["success_rates"][:2] == [1.0, 1.0] and res["success_rates"][2:] == [0.0, 0.0, 0.0]
    assert set(res["per_task"]) == {"turn_on_led", "open_drawer", "turn_off_led", "close_drawer"}
    assert json.loads((out / "results.json").read_text())["avg_len"] == 2.0
    md = (out / "results.md").read_text()
    assert "| Method | 1 | 2 | 3 | 4 | 5 | Avg. Len. |" in md and "| expert | 100.0% | 100.0% | 0.0% |" in md
    assert (out / "success_rates.png").stat().st_size > 1000
    info = video_info(out / "videos" / "rollout_000.mp4")
    steps = sum(s["steps"] for s in res["sequence_results"][0]["subtasks"])
    assert info["frames"] == steps + 1 and (info["width"], info["height"]) == (200, 200)
    assert res["sequence_results"][1]["video"] is None


def test_same_seed_same_numbers_in_process_and_over_a_process_pool(local_run):
    _, res = local_run
    again = evaluate_multistep(make_env, make_expert, SEQUENCES, seed=3, workers=1, videos=0, progress=False, ep_len=150, render=False)
    assert _outcome(again) == _outcome(res)
    pooled = evaluate_multistep(make_env, make_expert, SEQUENCES, seed=3, workers=2, videos=0, progress=False, ep_len=150,
                                render=False)
    assert _outcome(pooled) == _outcome(res) and pooled["engine"] == "pool"


def test_the_local_pool_does_not_import_ray():
    code = ("import sys; from visaflow_envs.calvin.evaluate import evaluate_multistep; "
            "from visaflow_envs.playtable import PlaytableEnv; from visaflow_envs.playtable.expert import ExpertPolicy; "
            "r = evaluate_multistep(lambda render: PlaytableEnv(render=render), lambda env, seed: ExpertPolicy(env=env, seed=seed), "
            "1, workers=2, videos=0, progress=False, ep_len=5, render=False); "
            "assert r['engine'] == 'pool'; print('ray' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _node_alive(port: int) -> bool:
    """Whether `ray status` reaches the head node on 127.0.0.1:`port` and sees its node."""
    status = [str(Path(sys.executable).with_name("ray")), "status", f"--address=127.0.0.1:{port}"]
    try:
        return subprocess.run(status, check=False, capture_output=True, timeout=30).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def test_same_numbers_over_a_ray_head_node_on_localhost(local_run):
    pytest.importorskip("ray")
    port, temp = _free_port(), tempfile.mkdtemp(prefix="vfray", dir="/tmp")  # Ray's socket paths must stay short
    head = subprocess.Popen([str(Path(sys.executable).with_name("ray")), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
                             f"--port={port}", "--num-cpus=2", "--include-dashboard=false", f"--temp-dir={temp}",
                             "--disable-usage-stats"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, env={**os.environ, "RAY_ENABLE_UV_RUN_RUNTIME_ENV": "0"})
    try:
        import ray

        deadline = time.monotonic() + 90
        while not list(Path(temp).glob("session_*/logs/raylet.out")) and time.monotonic() < deadline:
            time.sleep(0.5)
        # on a loaded machine the raylet registers with the GCS well after its log appears, and a driver that
        # connects before it does fails ("No node info found"): wait until `ray status` sees the node
        while time.monotonic() < deadline and not _node_alive(port):
            time.sleep(1)
        res = evaluate_multistep(make_env, make_expert, SEQUENCES, seed=3, workers=2, videos=0, progress=False, ep_len=150,
                                 render=False, address=f"127.0.0.1:{port}")
        assert not ray.is_initialized()  # the driver's connection is closed again
    finally:
        os.killpg(head.pid, signal.SIGTERM)  # the head node and the processes it started (its own session)
        try:
            head.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
        shutil.rmtree(temp, ignore_errors=True)
    assert _outcome(res) == _outcome(local_run[1]) and res["engine"] == "ray"


def test_ray_workers_that_never_start_fail_in_bounded_time_with_the_reason():
    from visaflow_core.engines import wait_for_ray_actors

    class Stuck:  # a Ray whose actors never report ready (as when their worker processes die at start)
        def __init__(self):
            self.killed = []

        def wait(self, refs, num_returns, timeout):
            return [], refs

        def kill(self, actor):
            self.killed.append(actor)

    class Actor:
        class ready:
            @staticmethod
            def remote():
                return object()

    stuck, start = Stuck(), time.monotonic()
    with pytest.raises(RuntimeError, match="2 of 2 Ray workers did not start within 1 s.*RAY_ENABLE_UV_RUN_RUNTIME_ENV"):
        wait_for_ray_actors(stuck, [Actor(), Actor()], timeout_s=1)
    assert time.monotonic() - start < 5 and len(stuck.killed) == 2


def test_the_protocol_runs_on_envs_made_by_gymnasium(local_run):
    import gymnasium

    def make_gym_env(render: bool):
        return gymnasium.make("visaflow/Playtable-v0", scene="D", render=render)

    res = evaluate_multistep(make_gym_env, make_expert, SEQUENCES, seed=3, workers=1, videos=0, progress=False, ep_len=150,
                             render=False)
    assert _outcome(res) == _outcome(local_run[1])


class SegmentationLog(ExpertPolicy):
    """The expert, noting in `seen` the seg_static it was handed at each step (None where the obs has none)."""

    def __init__(self, seen: list, **options):
        super().__init__(**options)
        self.seen = seen

    def step(self, obs, instruction):
        self.seen.append(obs.get("seg_static"))
        return super().step(obs, instruction)


def test_on_demand_segmentation_reaches_each_subtask_start_and_changes_nothing_else():
    runs = {}
    for mode in (True, "on_demand"):
        seen: list = []
        res = evaluate_multistep(lambda render, mode=mode: PlaytableEnv(scene="D", render=render, static_size=64,
                                                                          segmentation=mode),
                                 lambda env, seed, seen=seen: SegmentationLog(seen, env=env, seed=seed), SEQUENCES[:1],
                                 seed=3, videos=0, progress=False, ep_len=150, render=True)
        runs[mode] = (_outcome(res), seen)
    (full, full_seen), (lean, lean_seen) = runs[True], runs["on_demand"]
    assert full == lean and full[0][0] == 2 and len(full_seen) == len(lean_seen)
    starts = {0, full[0][1][0][2]}  # the first step of each subtask
    assert {i for i, seg in enumerate(lean_seen) if seg is not None} == starts
    for i in starts:
        np.testing.assert_array_equal(lean_seen[i], full_seen[i])


def test_failed_subtask_stops_the_sequence():
    res = evaluate_multistep(make_env, make_expert, [(STATE, ("open_drawer", "turn_on_led"))], seed=0, videos=0,
                             progress=False, ep_len=5, render=False)
    assert res["avg_len"] == 0.0
    assert [s["task"] for s in res["sequence_results"][0]["subtasks"]] == ["open_drawer"]


def test_unsupported_env_and_missing_calvin_errors():
    with pytest.raises(TypeError, match="multistep_protocol"):
        protocol_for(object())
    from visaflow_core import registry
    from visaflow_envs.calvin.real_env import CalvinNotInstalledError

    with pytest.raises(CalvinNotInstalledError, match="--env playtable"):
        registry.create("env", "calvin", scene="D")
    with pytest.raises(ValueError, match="workers"):
        evaluate_multistep(make_env, make_expert, SEQUENCES, workers=0)


def test_eval_cli_writes_json(tmp_path):
    from click.testing import CliRunner
    from visaflow_cli.main import cli

    json_out = tmp_path / "m.json"
    result = CliRunner().invoke(cli, ["eval", "--env", "playtable", "--scene", "D", "--policy", "expert", "--sequences", "2",
                                      "--seed", "0", "--ep-len", "40", "--videos", "0", "--json", str(json_out), "--out", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    metrics = json.loads(json_out.read_text())
    assert {"success_rates", "avg_len", "ci95", "sequences", "per_task"} <= set(metrics) and metrics["sequences"] == 2
    # CALVIN's own keys, as its evaluate_policy.py writes them, so its aggregation scripts read the file
    assert metrics["avg_seq_len"] == metrics["avg_len"]
    assert metrics["chain_sr"] == {str(i): rate for i, rate in enumerate(metrics["success_rates"], start=1)}
    assert metrics["task_info"] == {t: {"success": c["success"], "total": c["attempts"]} for t, c in metrics["per_task"].items()}
    assert json.loads((tmp_path / "run" / "results.json").read_text())["chain_sr"] == metrics["chain_sr"]
    assert "| expert |" in result.output and (tmp_path / "run" / "results.md").is_file()


def test_the_sequence_journal_skips_a_cut_short_line_and_other_settings(tmp_path):
    from visaflow_envs.calvin.evaluate import Journal

    journal = Journal(tmp_path / "sequences.jsonl", {"seed": 1, "sequences": [({"a": 1}, ("t",))]})
    journal.start({})
    journal.append({"index": 0, "completed": 2})
    journal.append({"index": 1, "completed": 5})
    with journal.path.open("a") as f:
        f.write('{"index": 2, "compl')  # killed mid-write
    assert sorted(journal.load()) == [0, 1]
    journal.start(journal.load())
    assert len(journal.path.read_text().splitlines()) == 3  # header + the two whole lines
    assert Journal(journal.path, {"seed": 2, "sequences": []}).load() == {}

"""CALVIN's multistep evaluation protocol, in process, over a local process pool or over a Ray cluster.

For each of N seeded (initial symbolic state, 5 tasks) sequences (`sequences.get_sequences`): reset the
env to a scene realising the state, then for each subtask reset the policy, give it the task's
validation instruction and run up to EP_LEN=360 steps, checking the task oracle against the info at
the subtask's start after every step; the sequence stops at its first failed subtask.

Determinism: sequence i uses seed `seed * 1_000_003 + i` for its scene layout, env reset and policy
(a fresh policy per sequence via `policy_factory(env, seed)`), so the numbers do not depend on how
sequences are spread over workers. Workers: `workers=1` runs in process; `workers > 1` runs a local
`concurrent.futures` process pool (forkserver processes, no Ray import); `address=` sends sequences to Ray actors on a
cluster (`ray.init(address=...)`; "local" starts one on this machine), whose workers must start within
`visaflow_core.engines.RAY_WORKER_START_TIMEOUT_S` or the run fails saying why. Outputs in `out_dir`: results.json, results.md (the paper's table),
success_rates.png, videos/rollout_XXX.mp4 (rgb_static of the first `videos` sequences).

Resume: with an `out_dir`, every finished sequence is appended to `sequences.jsonl` (one fsync'ed line,
after a header with the run's settings); a run killed at any point and started again with the same
settings skips the sequences already there and ends with the same results (a line cut short by the
kill is ignored). Other settings start the journal afresh.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from visaflow_envs.calvin import metrics
from visaflow_envs.calvin.sequences import get_sequences

EP_LEN = 360
SEED_STRIDE = 1_000_003

#: env_factory(render: bool) -> env; policy_factory(env, seed: int) -> Policy
EnvFactory = Callable[..., Any]
PolicyFactory = Callable[[Any, int], Any]


class PlaytableProtocol:
    """The multistep protocol's view of a PlaytableEnv: symbolic reset, task oracle, instructions."""

    def __init__(self, env):
        from visaflow_envs.playtable.env import SimulationError

        self.env = env
        self.recoverable = (SimulationError,)

    def reset(self, state: dict, seed: int):
        from visaflow_envs.playtable.state import scene_obs_for_symbolic_state

        scene_obs = scene_obs_for_symbolic_state(state, self.env.scene, np.random.default_rng(seed))
        return self.env.reset(seed=seed, scene_obs=scene_obs)

    def info(self) -> dict:
        return self.env.get_info()

    def success(self, start_info: dict, info: dict, task: str) -> bool:
        from visaflow_envs.playtable.tasks import get_task_info_for_set

        return task in get_task_info_for_set(start_info, info, {task})

    def instruction(self, task: str) -> str:
        from visaflow_core.datasets.calvin_tasks import VALIDATION_INSTRUCTION

        return VALIDATION_INSTRUCTION[task]

    def subtask_observation(self, obs: dict) -> dict:
        """The observation a subtask starts from, with seg_static (what a `sim` grounder re-grounds on) when the
        env renders it on demand; any other observation as it is."""
        env = self.env
        if env.segmentation == "on_demand" and env.render_enabled and "seg_static" not in obs:
            obs = {**obs, "seg_static": env.segment_static()}
        return obs


def subtask_observation(proto, obs: dict) -> dict:
    """`proto.subtask_observation(obs)` where the protocol has one (a plugin's may not): the first observation of
    a subtask, completed with what the env renders only on demand."""
    complete = getattr(proto, "subtask_observation", None)
    return obs if complete is None else complete(obs)


def protocol_for(env):
    """The protocol adapter an env gives with its `multistep_protocol()` (PlaytableEnv, CalvinEnv, a plugin's env)."""
    env = base_env(env)
    if hasattr(env, "multistep_protocol"):
        return env.multistep_protocol()
    raise TypeError(
        f"{type(env).__name__} cannot run CALVIN's multistep protocol: give it a multistep_protocol() method "
        "returning an object with reset(state, seed), info(), success(start_info, info, task), instruction(task) "
        "and a tuple `recoverable` of exception types, or use the playtable / calvin envs"
    )


def base_env(env):
    """The env under gymnasium's wrappers (`gymnasium.make` adds a time limit and order checks that the protocol,
    with its own EP_LEN and resets, must not go through); any other env as it is."""
    return getattr(env, "unwrapped", env)


class SequenceRunner:
    """Runs sequences one at a time in one process (one per pool process or Ray actor); envs are built lazily.

    With render=False the policy gets observations without images (fast, for state-based experts);
    sequences that record a video always run on a rendering env. reuse_env=False builds a fresh env per
    sequence: pybullet keeps solver state across resets, so a reused env can shift a rollout by a step or two.
    """

    def __init__(self, env_factory: EnvFactory, policy_factory: PolicyFactory, ep_len: int, render: bool,
                 out_dir: str | None, reuse_env: bool = False):
        self.env_factory, self.policy_factory = env_factory, policy_factory
        self.ep_len, self.render, self.reuse_env = ep_len, render, reuse_env
        self.out_dir = None if out_dir is None else Path(out_dir)
        self._envs: dict[bool, Any] = {}

    def _env(self, render: bool):
        if render not in self._envs:
            self._envs[render] = self.env_factory(render=render)
        return self._envs[render]

    def run(self, index: int, state: dict, tasks: Sequence[str], seed: int, video: bool) -> dict:
        """One sequence -> {"index", "initial_state", "tasks", "completed", "subtasks": [...], "video"}."""
        from visaflow_core.video import VideoWriter

        rendering = self.render or video
        env = base_env(self._env(rendering))
        proto = protocol_for(env)
        obs, _ = proto.reset(state, seed)
        policy = self.policy_factory(env, seed)
        writer = None
        video_path = None
        if video and self.out_dir is not None:
            video_path = self.out_dir / "videos" / f"rollout_{index:03d}.mp4"
            writer = VideoWriter(video_path, fps=30)
            writer.write(obs["rgb_static"])
        subtasks, frame = [], 0
        try:
            for task in tasks:
                instruction = proto.instruction(task)
                policy.reset()
                start_info = proto.info()
                record = {"task": task, "instruction": instruction, "success": False, "steps": 0, "start_frame": frame}
                obs = subtask_observation(proto, obs)
                try:
                    for step in range(1, self.ep_len + 1):
                        obs, *_ = env.step(policy.step(obs, instruction))
                        frame += 1
                        if writer is not None:
                            writer.write(obs["rgb_static"])
                        if proto.success(start_info, proto.info(), task):
                            record.update(success=True, steps=step)
                            break
                    else:
                        record["steps"] = self.ep_len
                except proto.recoverable as exc:  # the env broke: this subtask fails, the env is reset next sequence
                    record["error"] = f"{type(exc).__name__}: {exc}"
                subtasks.append(record)
                if not record["success"]:
                    break
        finally:
            if writer is not None:
                writer.close()
            if not self.reuse_env:
                self._envs.pop(rendering).close()
        completed = sum(r["success"] for r in subtasks)
        return {
            "index": index, "initial_state": dict(state), "tasks": list(tasks), "completed": int(completed),
            "subtasks": subtasks, "video": None if video_path is None else str(video_path.relative_to(self.out_dir)),
        }

    def ready(self) -> bool:
        """True once this runner exists (Ray's start-up check)."""
        return True

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def _progress_bar(total: int, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="sequences", unit="seq", disable=None if enabled else True)


class Journal:
    """`sequences.jsonl`: a header line {"settings": ...}, then one finished sequence result per line."""

    def __init__(self, path: Path, settings: dict):
        self.path, self.settings = path, json.loads(json.dumps(settings, default=_json_default))

    def load(self) -> dict[int, dict]:
        """{index: result} of the sequences finished by an earlier run with the same settings, else {}."""
        if not self.path.is_file():
            return {}
        lines = self.path.read_text().splitlines()
        try:
            if json.loads(lines[0]).get("settings") != self.settings:
                return {}
        except (IndexError, json.JSONDecodeError):
            return {}
        done = {}
        for line in lines[1:]:
            try:
                result = json.loads(line)
            except json.JSONDecodeError:  # the last line of a killed run
                continue
            done[int(result["index"])] = result
        return done

    def start(self, done: dict[int, dict]) -> None:
        """Rewrite the journal with its header and the `done` results (drops a cut-short line)."""
        from visaflow_envs.calvin.recording import _atomic_write

        text = "".join(json.dumps(r, default=_json_default) + "\n" for r in [{"settings": self.settings}, *done.values()])
        _atomic_write(self.path, lambda tmp: tmp.write_text(text))

    def append(self, result: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(result, default=_json_default) + "\n")
            f.flush()
            os.fsync(f.fileno())


def _run_local(runner_args, jobs, bar, on_result: Callable[[dict], None]) -> list[dict]:
    runner = SequenceRunner(*runner_args)
    results = []
    try:
        for job in jobs:
            results.append(runner.run(*job))
            on_result(results[-1])
            bar.update(1)
            bar.set_postfix(avg_len=f"{np.mean([r['completed'] for r in results]):.2f}")
    finally:
        runner.close()
    return results


#: the SequenceRunner of a pool process (built by `_start_pool_runner`, closed at the process's exit)
_POOL_RUNNER: SequenceRunner | None = None


def _start_pool_runner(runner_args: tuple) -> None:
    import atexit

    global _POOL_RUNNER
    _POOL_RUNNER = SequenceRunner(*runner_args)
    atexit.register(_POOL_RUNNER.close)


def _pool_run(*job) -> dict:
    return _POOL_RUNNER.run(*job)  # type: ignore[union-attr]


def _run_pool(runner_args, jobs, workers: int, bar, on_result: Callable[[dict], None]) -> list[dict]:
    """Sequences over a local process pool of `workers` processes (each with its own SequenceRunner)."""
    from concurrent.futures import FIRST_COMPLETED, wait

    from visaflow_core.engines import local_process_pool

    results: list[dict | None] = [None] * len(jobs)
    with local_process_pool(workers, _start_pool_runner, (runner_args,)) as pool:
        pending = {pool.submit(_pool_run, *job): k for k, job in enumerate(jobs)}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    k = pending.pop(future)
                    results[k] = future.result()
                    on_result(results[k])
                    bar.update(1)
        finally:
            for future in pending:
                future.cancel()
    return results  # type: ignore[return-value]


def start_local_ray(ray, workers: int, attempts: int = 2) -> None:
    """ray.init for a local cluster of `workers` CPUs; Ray waits 30 s for its raylet, so a loaded machine gets a retry."""
    from visaflow_core.engines import prepare_local_ray

    prepare_local_ray()
    for attempt in range(attempts):
        try:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
            return
        except Exception as exc:  # Ray raises a bare Exception when its raylet does not come up in time
            ray.shutdown()
            if attempt == attempts - 1:
                raise RuntimeError(f"Ray could not start a local cluster ({exc}); retry, or evaluate in process with --workers 1") from exc


def _run_ray(runner_args, jobs, workers: int, address: str, bar, on_result: Callable[[dict], None]) -> list[dict]:
    """Sequences over `workers` Ray actors of the cluster at `address` ("local": a new one on this machine)."""
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - ray is an optional extra
        raise RuntimeError("address= needs Ray: pip install 'visaflow-envs[ray]' (or evaluate without an address)") from exc
    from visaflow_core.engines import prepare_local_ray, wait_for_ray_actors

    started = not ray.is_initialized()
    if started:
        if address == "local":
            start_local_ray(ray, workers)
        else:
            if address.split(":")[0] in ("127.0.0.1", "localhost"):  # a cluster on this machine shares this environment
                prepare_local_ray()
            ray.init(address=address, log_to_driver=False, logging_level="ERROR")
    try:
        remote = ray.remote(num_cpus=1)(SequenceRunner)
        actors = [remote.remote(*runner_args) for _ in range(workers)]
        wait_for_ray_actors(ray, actors)
        # static round-robin: actor k runs jobs k, k+W, ... in order (its calls execute in submission order)
        pending = {actors[k % workers].run.remote(*job): k for k, job in enumerate(jobs)}
        results: list[dict | None] = [None] * len(jobs)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                k = pending.pop(ref)
                results[k] = ray.get(ref)
                on_result(results[k])
                bar.update(1)
        ray.get([a.close.remote() for a in actors])
        return results  # type: ignore[return-value]
    finally:
        if started:
            ray.shutdown()


def evaluate_multistep(
    env_factory: EnvFactory,
    policy_factory: PolicyFactory,
    sequences: int | Sequence[tuple[dict, Sequence[str]]] = 1000,
    seed: int = 0,
    workers: int = 1,
    out_dir: str | os.PathLike | None = None,
    videos: int = 3,
    progress: bool = True,
    ep_len: int = EP_LEN,
    render: bool = True,
    label: str = "policy",
    reuse_env: bool = False,
    address: str | None = None,
    tasks: Sequence[str] | None = None,
    length: int = 5,
) -> dict:
    """Run CALVIN's multistep protocol -> {"success_rates": [s1..s5], "avg_len", "ci95", "sequences", "per_task", ...}.

    env_factory(render=bool) builds an env (playtable, calvin, or any env with `multistep_protocol()`, also
    under gymnasium's wrappers: `gymnasium.make("visaflow/Playtable-v0", render=render)`);
    policy_factory(env, seed) builds a fresh policy per sequence (cache heavy weights inside it).
    `sequences`: a count (seeded CALVIN sampling; `tasks` / `length`: of a task subset, `length` tasks long,
    see `sequences.get_sequences`) or explicit (initial state, tasks) pairs.
    workers > 1 spreads sequences over a local process pool (no Ray); with `address` (a Ray cluster's address,
    or "local" for a new local cluster) over `workers` Ray actors instead (ray.init is called if needed).
    reuse_env=True keeps one env per worker (saves ~1 s a sequence; results then depend slightly on the
    order a worker ran its sequences in, which the pool does not fix).
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if ep_len < 1:
        raise ValueError(f"ep_len must be >= 1, got {ep_len}")
    pairs = get_sequences(int(sequences), seed, length, tasks) if isinstance(sequences, (int, np.integer)) else [(dict(s), tuple(t)) for s, t in sequences]
    if not pairs:
        raise ValueError("no sequences to evaluate")
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    jobs = [(i, state, tasks, seed * SEED_STRIDE + i, i < videos) for i, (state, tasks) in enumerate(pairs)]
    runner_args = (env_factory, policy_factory, ep_len, render, None if out is None else str(out), reuse_env)
    done: dict[int, dict] = {}
    on_result: Callable[[dict], None] = lambda _: None
    if out is not None:
        journal = Journal(out / "sequences.jsonl", {"sequences": pairs, "seed": seed, "ep_len": ep_len, "videos": videos,
                                                    "render": render, "label": label, "reuse_env": reuse_env})
        done = journal.load()
        journal.start(done)
        on_result = journal.append
    todo = [job for job in jobs if job[0] not in done]
    with _progress_bar(len(jobs), progress) as bar:
        bar.update(len(jobs) - len(todo))
        if not todo:
            fresh = []
        elif address is not None:
            fresh = _run_ray(runner_args, todo, min(workers, len(todo)), address, bar, on_result)
        elif workers == 1:
            fresh = _run_local(runner_args, todo, bar, on_result)
        else:
            fresh = _run_pool(runner_args, todo, min(workers, len(todo)), bar, on_result)
    per_sequence = sorted([*done.values(), *fresh], key=lambda r: r["index"])
    per_task: dict[str, dict[str, int]] = {}
    for result in per_sequence:
        for sub in result["subtasks"]:
            counts = per_task.setdefault(sub["task"], {"success": 0, "attempts": 0})
            counts["attempts"] += 1
            counts["success"] += int(sub["success"])
    results = metrics.summarize([r["completed"] for r in per_sequence], per_task)
    results.update(seed=seed, ep_len=ep_len, workers=workers, engine="ray" if address is not None else
                   ("local" if workers == 1 else "pool"), reuse_env=reuse_env, label=label,
                   resumed_sequences=len(done), sequence_results=per_sequence)
    if out is not None:
        write_outputs(results, out, label)
    return results


def write_outputs(results: dict, out: Path, label: str) -> None:
    """results.json, results.md (paper table + 95% intervals + per-task rates) and success_rates.png."""
    from visaflow_envs.calvin.recording import _atomic_write

    _atomic_write(out / "results.json", lambda tmp: tmp.write_text(json.dumps(results, indent=2, default=_json_default)))
    ci = results["ci95"]
    lines = [metrics.markdown_table({label: results}).rstrip("\n"), "",
             f"{results['sequences']} sequences, seed {results['seed']}, EP_LEN {results['ep_len']}.", "",
             "95% intervals (Wilson for rates, normal for Avg. Len.): "
             + ", ".join(f"{i + 1}: {100 * lo:.1f}-{100 * hi:.1f}%" for i, (lo, hi) in enumerate(ci["success_rates"]))
             + f"; Avg. Len. {ci['avg_len'][0]:.2f}-{ci['avg_len'][1]:.2f}", "",
             "| task | success | attempts | rate |", "|---|---|---|---|"]
    lines += [f"| {t} | {c['success']} | {c['attempts']} | {100 * c['rate']:.1f}% |" for t, c in results["per_task"].items()]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    metrics.plot_success_rates({label: results}, out / "success_rates.png")


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot serialise {type(value).__name__}")

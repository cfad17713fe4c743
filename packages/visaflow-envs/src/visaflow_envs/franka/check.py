"""`visaflow envs check --env franka`: the scripted experts' success rates on every task and the sequence."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from tqdm.auto import tqdm

from visaflow_envs.franka.tasks import EPISODE_LENGTH, INSTRUCTIONS, SEQUENCE, SEQUENCE_NAME, TASKS

#: the franka env has one scene; these spellings (the CLI's default "D" included) all mean it
SCENES = (None, "D", "default", "franka")


def run_subtask(
    env, policy, task: str, horizon: int = EPISODE_LENGTH, on_step: Callable[[dict], None] | None = None
) -> tuple[bool, int]:
    """Run `policy` on `task` from the env's current state for at most `horizon` steps -> (success, steps).

    The subtask is judged against the state at its start (``env.begin_subtask``); policy.reset() is called first.
    """
    env.begin_subtask(task)
    policy.reset()
    obs = env.observe()
    instruction = INSTRUCTIONS[task]
    for t in range(1, horizon + 1):
        obs, _, terminated, truncated, _ = env.step(policy.step(obs, instruction))
        if on_step is not None:
            on_step(obs)
        if terminated:
            return True, t
        if truncated:
            break
    return False, horizon


def run_sequence(env, policy, horizon: int = EPISODE_LENGTH) -> list[bool]:
    """Chain SEQUENCE's subtasks from the env's current state; stop at the first failure -> per-subtask success."""
    results: list[bool] = []
    for task in SEQUENCE:
        ok, _ = run_subtask(env, policy, task, horizon)
        results.append(ok)
        if not ok:
            break
    return results + [False] * (len(SEQUENCE) - len(results))


def expert_check(
    scene: str | None = None, episodes: int = 12, seed: int = 0, progress: bool = True, noise: float = 0.0
) -> dict[str, Any]:
    """Expert success rate per task from `episodes` seeded layouts (seeds seed .. seed+episodes-1).

    -> {"move_container": rate, "pick_eggplant": rate, "move_container->pick_eggplant": rate}.
    Runs without cameras (the expert reads state only; physics is the same).
    """
    from visaflow_envs.franka.env import FrankaEnv
    from visaflow_envs.franka.expert import FrankaExpert

    if scene not in SCENES:
        raise ValueError(f"the franka env has a single scene; got scene={scene!r} (leave it out)")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env = FrankaEnv(render=False)
    expert = FrankaExpert(noise=noise, seed=seed)
    rates: dict[str, Any] = {}
    bar = tqdm(total=episodes * (len(TASKS) + 1), desc="franka expert check", disable=not progress)
    try:
        for task in (*TASKS, SEQUENCE_NAME):
            wins = 0
            for i in range(episodes):
                env.reset(seed=seed + i, task=task)
                if task == SEQUENCE_NAME:
                    wins += all(run_sequence(env, expert))
                else:
                    wins += run_subtask(env, expert, task)[0]
                bar.update(1)
            rates[task] = wins / episodes
    finally:
        bar.close()
        env.close()
    return rates

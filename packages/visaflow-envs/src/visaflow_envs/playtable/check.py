"""`expert_check`: the scripted expert on every task from seeded initial states where the task can start."""

from __future__ import annotations

import numpy as np

from . import scene as S
from .state import sample_symbolic_state, scene_obs_for_symbolic_state
from .tasks import TASK_NAMES, get_task_info_for_set

EP_LEN = 360  # CALVIN's steps per subtask


def _needs(task: str) -> dict:
    """Symbolic constraints a task's initial state must meet (values are allowed sets)."""
    parts = task.split("_")
    if parts[0] in ("rotate", "push") and parts[1] in ("red", "blue", "pink"):
        return {f"{parts[1]}_block": {"table"}}
    if parts[0] == "lift":
        block = f"{parts[1]}_block"
        return {block: {"slider_left", "slider_right"}} if parts[3] == "slider" else \
            {block: {"table"}, **({"drawer": {"open"}} if parts[3] == "drawer" else {})}
    return {
        "move_slider_left": {"slider": {"right"}}, "move_slider_right": {"slider": {"left"}},
        "open_drawer": {"drawer": {"closed"}}, "close_drawer": {"drawer": {"open"}},
        "place_in_drawer": {"drawer": {"open"}}, "push_into_drawer": {"drawer": {"open"}},
        "turn_on_lightbulb": {"lightbulb": {0}}, "turn_off_lightbulb": {"lightbulb": {1}},
        "turn_on_led": {"led": {0}}, "turn_off_led": {"led": {1}},
    }.get(task, {})


def initial_scene_obs(task: str, scene: str, rng: np.random.Generator) -> np.ndarray:
    """scene_obs (24,) of a random initial state in which `task` can be started."""
    spec = S.get_scene(scene)
    needs = _needs(task)
    for _ in range(10000):
        state = sample_symbolic_state(rng)
        on_table = [b for b in S.BLOCKS if state[b] == "table"]
        if not all(state[k] in v for k, v in needs.items()):
            continue
        if task in ("stack_block", "unstack_block") and len(on_table) < 2:
            continue
        if task == "place_in_slider" and (not on_table or all(state[b] != "table" for b in S.BLOCKS)
                                          or {"slider_left", "slider_right"} <= set(state.values())):
            continue
        break
    obs = scene_obs_for_symbolic_state(state, scene, rng)
    parts = task.split("_")
    if parts[0] == "lift" and parts[3] == "drawer":  # put the block into the open drawer
        k = S.BLOCKS.index(f"{parts[1]}_block")
        half = S.block_half_extents(spec, S.BLOCKS[k])
        y = S.DESK_FRONT_Y - obs[1] / 2 - 0.02 + rng.uniform(-0.01, 0.01)
        obs[6 + 6 * k: 12 + 6 * k] = [spec.drawer_x + rng.uniform(-0.015, 0.015), y, S.DRAWER_FLOOR_Z + half[2] + 0.001,
                                       0, 0, rng.uniform(-0.2, 0.2)]
    if task == "unstack_block":  # stack one table block on another
        on_table = [b for b in S.BLOCKS if state[b] == "table"]
        upper, lower = (S.BLOCKS.index(b) for b in rng.permutation(on_table)[:2])
        hu, hl = (S.block_half_extents(spec, S.BLOCKS[i]) for i in (upper, lower))
        base = obs[6 + 6 * lower: 9 + 6 * lower]
        obs[6 + 6 * upper: 12 + 6 * upper] = [base[0], base[1], base[2] + hl[2] + hu[2] + 0.001, 0, 0,
                                               obs[11 + 6 * lower] + rng.uniform(-0.3, 0.3)]
    return obs


def run_task(env, expert, task: str, scene_obs: np.ndarray, seed: int, ep_len: int = EP_LEN) -> bool:
    """Reset env to scene_obs, run the prerequisite (a grasp for place tasks) and the expert; success?"""
    from visaflow_core.datasets.calvin_tasks import VALIDATION_INSTRUCTION

    obs, _ = env.reset(seed=seed, scene_obs=scene_obs)
    if task in ("place_in_slider", "place_in_drawer"):  # CALVIN's precondition: a block is grasped
        table = [b for b in S.BLOCKS if abs(obs["scene_obs"][8 + 6 * S.BLOCKS.index(b)] - S.TABLE_Z) < 0.05]
        if not table:
            return False
        expert.reset()
        lift = f"lift_{table[0].split('_')[0]}_block_table"
        for _ in range(ep_len):
            obs, *_ = env.step(expert.step(obs, VALIDATION_INSTRUCTION[lift]))
            if expert.task_done:
                break
        if not env.get_info()["grasped"]:
            return False
    start = env.get_info()
    expert.reset()
    instruction = VALIDATION_INSTRUCTION[task]
    for _ in range(ep_len):
        obs, *_ = env.step(expert.step(obs, instruction))
        if get_task_info_for_set(start, env.get_info(), {task}):
            return True
    return False


def expert_check(scene: str = "D", episodes: int = 10, seed: int = 0, progress: bool = False,
                 tasks=None) -> dict[str, float]:
    """{task: success rate} of the expert over `episodes` seeded initial states per task (render=False)."""
    from tqdm import tqdm

    from visaflow_envs.playtable.expert import ExpertPolicy

    from .env import PlaytableEnv

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    names = list(TASK_NAMES if tasks is None else tasks)
    unknown = sorted(set(names) - set(TASK_NAMES))
    if unknown:
        raise ValueError(f"unknown playtable tasks {unknown}; see visaflow_envs.playtable.tasks.TASK_NAMES")
    env = PlaytableEnv(scene=scene, render=False)
    expert = ExpertPolicy(env=env)
    out: dict[str, float] = {}
    try:
        bar = tqdm(total=len(names) * episodes, desc=f"expert check scene {env.scene}", disable=not progress)
        for task in names:
            ok = 0
            for ep in range(episodes):
                ep_seed = seed * 100003 + TASK_NAMES.index(task) * 1009 + ep
                rng = np.random.default_rng(ep_seed)
                ok += run_task(env, expert, task, initial_scene_obs(task, env.scene, rng), ep_seed)
                bar.update(1)
            out[task] = ok / episodes
        bar.close()
    finally:
        env.close()
    return out

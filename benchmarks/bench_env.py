"""env: playtable steps/s with both cameras vs 30 Hz real time, on one core (target >= 2x).

`PlaytableEnv(scene="D", static_size=128, segmentation="on_demand")` driven by the scripted expert through
`TASKS` in turn (open the drawer, turn on the LED, ...): each step is IK + 8 physics substeps at 240 Hz +
rgb_static 128x128 (the embedded encoder's input size, which `visaflow demo` records at) + rgb_gripper 84x84
(pybullet TinyRenderer, CPU), and at each task's first step the segmentation too, as the multistep protocol
renders it for a `sim` grounder's re-grounding (`subtask_observation`). The process is pinned to one core with
torch/OpenCV at 1 thread. The same loop without rendering (`render=False`) is timed too for the breakdown,
and so are, side by side, the segmentation at every step (the env's default, what it measured before),
CALVIN's 200-px static camera, and no gripper camera (`gripper_camera=False`).
"""

from __future__ import annotations

import os
import time

from _common import load_text, threads

TASKS = ["open_drawer", "turn_on_led", "move_slider_left", "turn_on_lightbulb",
         "close_drawer", "turn_off_led", "move_slider_right", "turn_off_lightbulb"]


STATIC_SIZE = 128  # what the embedded encoder reads (its image_size); CALVIN renders 200
#: The candidate's options: the segmentation only where it is read (each task's first step)
CANDIDATE = {"segmentation": "on_demand"}
#: The segmentation at every step, CALVIN's resolution and no gripper camera, each timed side by side with the candidate
VARIANTS = {"segmentation_every_step": {"segmentation": True}, "static_200_both_cameras": {"static_size": 200},
            "static_200_on_demand": {"static_size": 200, **CANDIDATE}, "no_gripper_camera": {"gripper_camera": False, **CANDIDATE}}


def _steps_per_s(configs: dict[str, dict], steps: int) -> tuple[dict[str, float], int]:
    """Expert steps/s of one env per named PlaytableEnv options, stepped in turn (one step each) so the load
    of a shared machine hits every config alike, and the tasks the first config's expert finished."""
    from visaflow_core.datasets.calvin_tasks import VALIDATION_INSTRUCTION
    from visaflow_envs.playtable import PlaytableEnv
    from visaflow_envs.playtable.expert import ExpertPolicy

    envs = {name: PlaytableEnv(scene="D", seed=0, **{"static_size": STATIC_SIZE, **options})
            for name, options in configs.items()}
    try:
        state = {}
        for name, env in envs.items():
            obs, _ = env.reset(seed=0)
            state[name] = {"obs": obs, "expert": ExpertPolicy(env=env, seed=0), "task": 0, "seconds": 0.0,
                           "protocol": env.multistep_protocol(), "new_task": True}
        for _ in range(steps):
            for name, env in envs.items():
                st = state[name]
                start = time.perf_counter()
                if st["new_task"]:  # what the multistep protocol hands a policy at a subtask's first step
                    st["obs"] = st["protocol"].subtask_observation(st["obs"])
                action = st["expert"].step(st["obs"], VALIDATION_INSTRUCTION[TASKS[st["task"] % len(TASKS)]])
                st["new_task"] = st["expert"].task_done
                if st["new_task"]:
                    st["task"] += 1
                st["obs"], *_ = env.step(action)
                st["seconds"] += time.perf_counter() - start
        return {name: steps / st["seconds"] for name, st in state.items()}, state[next(iter(state))]["task"]
    finally:
        for env in envs.values():
            env.close()


def _camera_ms(calls: int) -> tuple[float, float]:
    """Median ms of render_static() (rgb + segmentation) and of render_gripper() at a reset state."""
    import numpy as np
    from visaflow_envs.playtable import PlaytableEnv

    env = PlaytableEnv(scene="D", seed=0, static_size=STATIC_SIZE)
    try:
        env.reset(seed=0)
        times: dict[str, list[float]] = {"static": [], "gripper": []}
        for _ in range(calls):
            for name, fn in (("static", env.render_static), ("gripper", env.render_gripper)):
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)
        return float(np.median(times["static"])) * 1e3, float(np.median(times["gripper"])) * 1e3
    finally:
        env.close()


def run(quick: bool = False) -> dict:
    steps = 5 if quick else 150
    cores = {min(os.sched_getaffinity(0))} if hasattr(os, "sched_getaffinity") else None
    with threads(1, cores):
        rates, tasks = _steps_per_s({"candidate": CANDIDATE, "no_render": {"render": False}, **VARIANTS}, steps)
        rendered, physics = rates.pop("candidate"), rates.pop("no_render")
        variants = rates
        static_ms, gripper_ms = _camera_ms(3 if quick else 30)
    render_ms = 1e3 / rendered - 1e3 / physics
    return {
        "what": f"playtable steps/s, both cameras (rgb_static {STATIC_SIZE} px, segmentation at task starts), "
                f"{steps} expert steps",
        "baseline": "real time", "baseline_value": 30.0,
        "candidate": "playtable", "candidate_value": rendered,
        "unit": "steps/s", "ratio": rendered / 30.0, "target": ">= 2x", "met": rendered / 30.0 >= 2,
        "details": {"steps_per_s_rendered": rendered, "steps_per_s_no_render": physics, "render_ms_per_step": render_ms,
                    "render_static_ms": static_ms, "render_gripper_ms": gripper_ms, "variants_steps_per_s": variants,
                    "tasks_done": tasks},
        "notes": (f"{1e3 / rendered:.1f} ms/step = physics+IK {1e3 / physics:.1f} ms ({physics:.0f} steps/s without "
                  f"cameras) + rendering both cameras {render_ms:.1f} ms (rgb_static {STATIC_SIZE} px + segmentation "
                  f"{static_ms:.1f} ms, "
                  f"rgb_gripper {gripper_ms:.1f} ms, timed alone); the segmentation at the first step of each of "
                  f"{tasks + 1} tasks; side by side: "
                  + ", ".join(f"{k} {v:.1f} steps/s ({v / 30:.2f}x)" for k, v in variants.items())
                  + f"; pinned to core {sorted(cores or [])}, 1 thread; "
                  f"{load_text()}"),
    }

"""eval: CALVIN multistep evaluation sequences/s, 1 worker vs a local process pool of 2 (target >= 1.6x).

`visaflow_envs.calvin.evaluate.evaluate_multistep` on the playtable (scene D) with the scripted expert,
state-based (render=False, as `visaflow eval --policy expert` runs it), 20 seeded CALVIN sequences of 5
subtasks, CALVIN's EP_LEN 360, no videos. Baseline: workers=1 (in process). Candidate: workers=2, the
local `concurrent.futures` pool (forked processes, no Ray); pool start-up and env construction are timed.
Both runs must give the same per-sequence outcomes (the protocol's seeding makes them worker-independent).
"""

from __future__ import annotations

import time

from _common import load_text, threads


def _env(render: bool):
    from visaflow_envs.playtable import PlaytableEnv

    return PlaytableEnv(scene="D", render=render)


def _expert(env, seed: int):
    from visaflow_envs.playtable.expert import ExpertPolicy

    return ExpertPolicy(env=env, seed=seed)


def run(quick: bool = False) -> dict:
    from visaflow_envs.calvin.evaluate import evaluate_multistep

    sequences, ep_len = (2, 5) if quick else (20, 360)
    common = {"sequences": sequences, "seed": 0, "videos": 0, "progress": False, "ep_len": ep_len, "render": False}
    with threads(1):
        t0 = time.perf_counter()
        one = evaluate_multistep(_env, _expert, workers=1, **common)
        t1 = time.perf_counter()
        two = evaluate_multistep(_env, _expert, workers=2, **common)
        t2 = time.perf_counter()
    outcome = lambda r: [(s["completed"], [x["steps"] for x in s["subtasks"]]) for s in r["sequence_results"]]
    if outcome(one) != outcome(two):
        raise AssertionError("1-worker and 2-worker evaluations disagree on the per-sequence outcomes")
    steps = sum(x["steps"] for s in one["sequence_results"] for x in s["subtasks"])
    s1, s2 = sequences / (t1 - t0), sequences / (t2 - t1)
    return {
        "what": f"{sequences} CALVIN sequences, expert, EP_LEN {ep_len}",
        "baseline": "1 worker", "baseline_value": s1,
        "candidate": "2 pool workers", "candidate_value": s2,
        "unit": "sequences/s", "ratio": s2 / s1, "target": ">= 1.6x", "met": s2 / s1 >= 1.6,
        "details": {"seconds_1": t1 - t0, "seconds_2": t2 - t1, "env_steps": steps, "avg_len": one["avg_len"]},
        "notes": (f"{steps} env steps in all, Avg. Len. {one['avg_len']:.2f}, identical outcomes on both; "
                  f"{t1 - t0:.1f} s vs {t2 - t1:.1f} s; local process pool, no Ray; {load_text()}"),
    }

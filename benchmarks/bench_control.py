"""control: closed-loop step latency of the default CPU config vs the 33.3 ms budget of 30 Hz control, on 2 cores.

One step = `env.step(action)` (8 physics substeps at 240 Hz + IK + rendering what the agent consumes:
rgb_static at 128 px, the embedded encoder's input size, as `visaflow demo` records and evaluates
(`eval.env_options` static_size=128), pybullet TinyRenderer; the default agent does not read rgb_gripper, so the
env runs with `gripper_camera=False`, and reads the segmentation only when it grounds, at the first step of a
subtask, where the protocol renders it (`segmentation="on_demand"`, `subtask_observation`)) +
`agent.step(obs, instruction)` (the `visaflow` agent: StreamingFlow with sim grounding, 256 lk points, Eq. 1 + 2,
the SMALL_CONFIG MAE, then the `tiny` policy transformer). The policy is untrained (latency does not depend on its weights) and its
actions drive the env. Reported: the median step over 60 steps after 5 warm-up steps, and the breakdown
(render timed by extra render calls at the same state, featurizer by a timing wrapper around it), with
1 torch/OpenCV thread (the setting to use on 2 shared cores: see benchmarks/README.md), the median
of 20 steps with 2 threads, and for comparison the same loop with CALVIN's 200-px static camera (what it
measured before, which the encoder resizes to 128 px) and with both cameras at 200 px.
"""

from __future__ import annotations

import time

import numpy as np
from _common import INSTRUCTION, SCRATCH, language, load_text, small_mae, threads

BUDGET_MS = 1000.0 / 30.0
STATIC_SIZE = 128  # what the embedded encoder reads (its image_size); CALVIN renders 200


class TimedFeaturizer:
    """A visaflow_core.Featurizer that delegates to `inner` and records the seconds of each step call."""

    def __init__(self, inner):
        self.inner, self.seconds = inner, []

    def reset(self, frame, instruction, **context):
        return self.inner.reset(frame, instruction, **context)

    def step(self, frame, **context):
        start = time.perf_counter()
        z = self.inner.step(frame, **context)
        self.seconds.append(time.perf_counter() - start)
        return z


def _agent(env, language):
    from visaflow_core import registry
    from visaflow_encode.pipeline import FlowPipeline, StreamingFlow
    from visaflow_policy import VisaFlowAgent, VisaFlowConfig, VisaFlowModel

    encoder = registry.create("encoder", "mae", weights=str(small_mae()))
    pipe = FlowPipeline(registry.create("grounder", "sim"), registry.create("segmenter", "sim"),
                        registry.create("tracker", "lk"), encoder)
    run_dir = SCRATCH / "policy-tiny"
    cfg = VisaFlowConfig.preset("tiny", z_tokens=encoder.n_tokens, z_dim=encoder.dim,
                                lang_dim=int(np.asarray(language.encode(["probe"])).shape[-1]))
    VisaFlowModel(cfg).save_pretrained(run_dir)
    featurizer = TimedFeaturizer(StreamingFlow(pipe))
    return VisaFlowAgent(run_dir, featurizer, language=language, entity_names=env.entity_names), featurizer


def _loop(warmup: int, steps: int, **env_options) -> dict:
    """Median milliseconds of each part of a closed-loop step over `steps` steps after `warmup` steps."""
    from visaflow_envs.playtable import PlaytableEnv, SimulationError

    env = PlaytableEnv(scene="D", seed=0, **{"gripper_camera": False, "static_size": STATIC_SIZE,
                                             "segmentation": "on_demand", **env_options})
    protocol = env.multistep_protocol()
    try:
        agent, featurizer = _agent(env, language())
        obs, _ = env.reset(seed=0)
        action = agent.step(protocol.subtask_observation(obs), INSTRUCTION)  # grounds on the first frame
        env_s, agent_s, render_s, resets = [], [], [], 0
        for i in range(warmup + steps):
            t0 = time.perf_counter()
            try:
                obs, *_ = env.step(action)
            except SimulationError:  # an untrained policy may push the arm into a bad state: start over
                obs, _ = env.reset(seed=i)
                obs = protocol.subtask_observation(obs)
                agent.reset()
                resets += 1
            t1 = time.perf_counter()
            action = agent.step(obs, INSTRUCTION)
            t2 = time.perf_counter()
            env.render_static(segmentation=env.segmentation is True)
            if env.gripper_camera:
                env.render_gripper()
            t3 = time.perf_counter()
            if i >= warmup:
                env_s.append(t1 - t0)
                agent_s.append(t2 - t1)
                render_s.append(t3 - t2)
    finally:
        env.close()
    flow_s = featurizer.seconds[-steps:]
    total = np.array(env_s) + np.array(agent_s)
    med = lambda xs: float(np.median(xs)) * 1e3
    return {"step_ms": med(total), "env_step_ms": med(env_s), "render_ms": med(render_s),
            "physics_ik_ms": med(env_s) - med(render_s), "agent_step_ms": med(agent_s),
            "streaming_flow_ms": med(flow_s), "policy_forward_ms": med(agent_s) - med(flow_s),
            "p90_step_ms": float(np.percentile(total, 90)) * 1e3, "resets": resets}


def run(quick: bool = False) -> dict:
    warmup, steps = (1, 3) if quick else (5, 60)
    with threads(1):
        b = _loop(warmup, steps)
    with threads(2):
        two = _loop(warmup, steps // 3)
    with threads(1):
        calvin = _loop(warmup, steps // 3, static_size=200)
        both = _loop(warmup, steps // 3, static_size=200, gripper_camera=True)
    return {
        "what": f"closed-loop step latency, median of {steps} steps",
        "baseline": "30 Hz budget", "baseline_value": BUDGET_MS,
        "candidate": "step", "candidate_value": b["step_ms"],
        "unit": "ms", "ratio": b["step_ms"] / BUDGET_MS, "target": "<= 1 (33.3 ms)", "met": b["step_ms"] <= BUDGET_MS,
        "details": {"threads_1": b, "threads_2": two, "static_200": calvin, "static_200_both_cameras": both},
        "notes": (f"1 torch thread, rgb_static {STATIC_SIZE} px: render rgb_static {b['render_ms']:.1f} ms + physics/IK "
                  f"{b['physics_ik_ms']:.1f} ms + streaming flow {b['streaming_flow_ms']:.1f} ms + policy and agent "
                  f"{b['policy_forward_ms']:.1f} ms; p90 {b['p90_step_ms']:.1f} ms; with 2 torch threads the median step "
                  f"is {two['step_ms']:.0f} ms (flow {two['streaming_flow_ms']:.0f}, policy {two['policy_forward_ms']:.0f}); "
                  f"with CALVIN's 200-px static camera {calvin['step_ms']:.0f} ms (render {calvin['render_ms']:.0f}, flow "
                  f"{calvin['streaming_flow_ms']:.0f}), and with both cameras at 200 px {both['step_ms']:.0f} ms (render "
                  f"{both['render_ms']:.0f}); "
                  f"{load_text()}"),
    }

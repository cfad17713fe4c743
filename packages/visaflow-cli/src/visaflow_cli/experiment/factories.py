"""Factories: the objects a run is made of, built from its configuration: flow pipelines (sharing built
plugins by their name and options), the closed-loop agent and env factories of the evaluation, torch's
thread count, and the robot dataset folders."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from visaflow_cli.experiment.catalogue import FLOW_KINDS


def plugins_of(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """(kind, name, options) of every plugin a spec builds."""
    keys = ["tracker", "encoder"] + (["grounder", "segmenter"] if spec["use_segmentation"] else [])
    return [(FLOW_KINDS[k], spec[k], spec[f"{k}_options"]) for k in keys]


def plugin_key(kind: str, name: str, options: dict[str, Any]) -> str:
    return json.dumps([kind, name, options], sort_keys=True, default=str)


def build_pipeline(spec: dict[str, Any], plugins: dict[str, Any] | None = None):
    """A FlowPipeline for `spec`, reusing already built plugin objects from `plugins` (filled in place)."""
    from visaflow_core import registry
    from visaflow_encode.pipeline import FlowPipeline
    from visaflow_ground import entities

    plugins = {} if plugins is None else plugins

    def get(key: str):
        if not (key in ("grounder", "segmenter") and not spec["use_segmentation"]):
            k = plugin_key(FLOW_KINDS[key], spec[key], spec[f"{key}_options"])
            if k not in plugins:
                plugins[k] = registry.create(FLOW_KINDS[key], spec[key], **spec[f"{key}_options"])
            return plugins[k]
        return None

    return FlowPipeline(get("grounder"), get("segmenter"), get("tracker"), get("encoder"),
                        radius=spec["radius"], alpha=spec["alpha"], num_points=spec["num_points"],
                        use_segmentation=spec["use_segmentation"], manipulator=spec["manipulator"], entities=entities,
                        gripper=bool(spec.get("gripper", False)))


def map_in_processes(fn, jobs: list, desc: str, unit: str, workers: int | None = None) -> list:
    """[fn(job) for job in jobs] under a progress bar, over `workers` spawned processes (None: one per job; one job:
    in process). `fn` must be importable (a module-level function); results keep the jobs' order."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from tqdm.auto import tqdm

    results = []
    with tqdm(total=len(jobs), desc=desc, unit=unit, disable=None) as bar:
        if len(jobs) == 1:
            results.append(fn(jobs[0]))
            bar.update(1)
        else:
            with ProcessPoolExecutor(min(workers or len(jobs), len(jobs)), mp_context=get_context("spawn")) as pool:
                for result in pool.map(fn, jobs):
                    results.append(result)
                    bar.update(1)
    return results


def robot_roots(config: dict[str, Any]) -> list[Path]:
    """The robot dataset folders data.robot names (one folder or a list; none when unset)."""
    robot = config["data"].get("robot")
    if robot is None:
        return []
    return [Path(r) for r in ([robot] if isinstance(robot, (str, os.PathLike)) else robot)]


class AgentFactory:
    """policy_factory(env, seed) for `evaluate_multistep`: a registered closed-loop agent (`policy`: `visaflow`, or a
    baseline such as `gr-mg` / `diffusion`) over a streaming featurizer.

    Picklable (Ray workers build their own copy); the pipeline and agent are built once per process.
    overlay=True wraps the agent so each step also records a flow-overlay frame (see report.py); agent_options go to
    the agent (e.g. the `visaflow` agent's temporal_ensemble).
    """

    def __init__(self, run_dir: str, spec: dict[str, Any], language: dict[str, Any], device: str = "cpu",
                 overlay: bool = False, policy: str = "visaflow", agent_options: dict[str, Any] | None = None):
        self.run_dir, self.spec, self.language, self.device, self.overlay = run_dir, spec, language, device, overlay
        self.policy, self.agent_options = policy, dict(agent_options or {})
        self._agent = None

    def __call__(self, env, seed: int):
        if self._agent is None:
            from visaflow_core import registry
            from visaflow_encode.pipeline import StreamingFlow

            from visaflow_cli.report import OverlayAgent

            featurizer = StreamingFlow(build_pipeline(self.spec), domain="robot")
            language = registry.create("language", self.language["name"], **self.language.get("options", {}))
            agent = registry.create("policy", self.policy, run_dir=self.run_dir, featurizer=featurizer,
                                    language=language, device=self.device, **self.agent_options)
            self._agent = OverlayAgent(agent, featurizer) if self.overlay else agent
        self._agent.entity_names = getattr(env, "entity_names", None)
        if self.overlay:
            self._agent.agent.entity_names = self._agent.entity_names
        return self._agent


def make_env(env_name: str, scene: str, render: bool = True, options: dict[str, Any] | None = None):
    """env_factory(render=...) for `evaluate_multistep`; `options` go to the env (eval.env_options, e.g. the
    playtable's static_size / gripper_camera)."""
    from visaflow_core import registry

    return registry.create("env", env_name, scene=scene, render=render, **(options or {}))


def apply_threads(config: dict[str, Any]) -> None:
    """torch.set_num_threads(config["threads"]) when set (1 keeps small models fast on a shared CPU)."""
    if config.get("threads"):
        import torch

        torch.set_num_threads(int(config["threads"]))

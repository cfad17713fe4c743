"""`visaflow envs check`: run the scripted experts and report per-task success."""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import click

#: env name -> "module:function" with signature (scene, episodes, seed, progress) -> {task: success_rate}
EXPERT_CHECKS = {
    "playtable": "visaflow_envs.playtable.check:expert_check",
    "franka": "visaflow_envs.franka.check:expert_check",
}


@click.group("envs")
def envs() -> None:
    """Environments: check the scripted experts."""


@envs.command("check")
@click.option("--env", "env_name", type=click.Choice(sorted(EXPERT_CHECKS)), default="playtable", show_default=True)
@click.option("--scene", default="D", show_default=True, help="Scene (playtable: A, B, C or D).")
@click.option("--episodes", default=10, show_default=True, help="Seeded initial states per task.")
@click.option("--seed", default=0, show_default=True)
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), help="Write the report here.")
def check(env_name: str, scene: str, episodes: int, seed: int, json_out: Path | None) -> None:
    """Run the expert on every task from N seeded initial states where its precondition holds."""
    module_name, func_name = EXPERT_CHECKS[env_name].split(":")
    expert_check = getattr(importlib.import_module(module_name), func_name)
    tasks = expert_check(scene=scene, episodes=episodes, seed=seed, progress=True)
    report = {"env": env_name, "scene": scene, "episodes": episodes, "tasks": tasks}
    width = max(len(t) for t in tasks)
    for task, rate in tasks.items():
        click.echo(f"{task:<{width}}  {rate:6.2f}")
    click.echo(f"mean success {sum(tasks.values()) / len(tasks):.3f} over {len(tasks)} tasks")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report, indent=2))
        click.echo(f"wrote {json_out}")


COMMANDS = [envs]

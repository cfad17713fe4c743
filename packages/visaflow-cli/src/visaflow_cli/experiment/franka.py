"""The MuJoCo Franka scene (the paper's real-world experiment) in composed runs: the settings a run's demos are
for, the policy factory `evaluate_franka` wants, and the results in the paper's format (per setting and arm:
successes of 12 trials and the subtasks'; a bar chart like its real-world figure)."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

#: bar colours of the arms in the chart, in order
COLOURS = ("#d9a520", "#4a7ab7", "#7b4a9e", "#5aa469", "#c0504d")
LABELS = {"move_container": "MoveContainer", "pick_eggplant": "PickEggplant"}


def settings_of(roots: Iterable[Path], split: str = "training") -> list[str]:
    """The Franka settings recorded in the robot folders (`visaflow data generate --env franka`), in order."""
    found: dict[str, None] = {}
    for root in roots:
        manifest = Path(root) / split / "recording.json"
        data = json.loads(manifest.read_text()) if manifest.is_file() else {}
        if data.get("env") != "franka":
            raise ValueError(f"{root}/{split} is not a Franka recording (no recording.json of env franka); record one "
                             f"with `visaflow data generate --env franka --out {root}`")
        found.update(dict.fromkeys(e["setting"] for e in data["episodes"]))
    return list(found)


class SettingFactory:
    """policy_factory(setting) for `evaluate_franka` over an `AgentFactory` (policy_factory(env, seed))."""

    def __init__(self, agent_factory, seed: int = 0):
        self.agent_factory, self.seed = agent_factory, seed

    def __call__(self, setting: str):
        from visaflow_envs.franka.env import FrankaEnv

        return self.agent_factory(FrankaEnv, self.seed)  # the factory reads only the env's entity_names


def franka_row(results: dict[str, Any], setting: str) -> dict[str, Any]:
    """evaluate_franka's results -> {"successes", "trials", "rate", "subtasks": {task: {"successes", "rate"}}}; the
    two-stage setting's successes count the chained episodes, and "product" is the paper's whole-sequence rate."""
    from visaflow_envs.franka.tasks import SEQUENCE_NAME

    r = results[setting]
    if setting == SEQUENCE_NAME:
        subtasks = {t: {"successes": int(sum(v["success"])), "rate": v["rate"]} for t, v in r["subtasks"].items()}
        return {"successes": int(sum(r["sequence"]["success"])), "trials": len(r["sequence"]["success"]),
                "rate": r["sequence"]["rate"], "product": r["product"], "subtasks": subtasks}
    k = int(sum(r["success"]))
    return {"successes": k, "trials": len(r["success"]), "rate": r["rate"],
            "subtasks": {setting: {"successes": k, "rate": r["rate"]}}}


def collect(rows: dict[str, dict[str, Any]], videos_dir: Path) -> tuple[dict[str, dict], dict[str, dict[str, str]]]:
    """{arm: evaluate_franka results} -> ({setting: {arm: franka_row}}, {setting: {arm: video}}); each arm's first-
    trial MP4 of a setting is copied to videos_dir/<setting>-<arm>.mp4."""
    import shutil

    from visaflow_envs.franka.tasks import SEQUENCE_NAME, TASKS

    from visaflow_cli.experiment.catalogue import slug

    table: dict[str, dict] = {}
    videos: dict[str, dict[str, str]] = {}
    for arm, results in rows.items():
        for setting in (s for s in (*TASKS, SEQUENCE_NAME) if s in results):
            table.setdefault(setting, {})[arm] = franka_row(results, setting)
            source = results.get("videos", {}).get(setting)
            if source:
                target = Path(videos_dir) / f"{setting.replace('->', '-then-')}-{slug(arm)}.mp4"
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(source, target)
                videos.setdefault(setting, {})[arm] = str(target)
    return table, videos


def markdown(table: dict[str, dict[str, dict[str, Any]]]) -> str:
    """{setting: {arm: row}} -> a Markdown table (successes / trials; the two-stage setting also per subtask)."""
    lines = ["| setting | arm | successes | subtasks | whole sequence (product) |", "|---|---|---|---|---|"]
    for setting, arms in table.items():
        for arm, row in arms.items():
            subs = ", ".join(f"{LABELS.get(t, t)} {s['successes']}/{row['trials']}" for t, s in row["subtasks"].items())
            product = f"{row['product']:.1%}" if "product" in row else ""
            lines.append(f"| {setting} | {arm} | {row['successes']}/{row['trials']} ({row['rate']:.1%}) | {subs} | {product} |")
    return "\n".join(lines) + "\n"


def plot(table: dict[str, dict[str, dict[str, Any]]], path: str | Path) -> Path:
    """The paper's real-world figure: left the single-stage tasks, right the two-stage task's subtasks and the
    whole sequence (product of the subtask rates), one bar per arm, labelled k/12."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np
    from visaflow_envs.franka.tasks import SEQUENCE, SEQUENCE_NAME, TASKS

    arms = list(dict.fromkeys(a for rows in table.values() for a in rows))
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    groups = {
        left: [(LABELS[t], t, None) for t in TASKS if t in table],
        right: ([(f"Subtask {i + 1}\n{LABELS[t]}", SEQUENCE_NAME, t) for i, t in enumerate(SEQUENCE)]
                + [("whole\nsequence", SEQUENCE_NAME, "product")]) if SEQUENCE_NAME in table else [],
    }
    width = 0.8 / max(1, len(arms))
    for ax, bars in groups.items():
        for j, arm in enumerate(arms):
            values, texts = [], []
            for _, setting, sub in bars:
                row = table[setting].get(arm)
                if row is None:
                    values.append(0.0)
                    texts.append("-")
                elif sub == "product":
                    values.append(row["product"])
                    texts.append(f"{row['product']:.0%}")
                else:
                    s = row["subtasks"][sub or setting]
                    values.append(s["rate"])
                    texts.append(f"{s['successes']}/{row['trials']}")
            x = np.arange(len(bars)) + (j - (len(arms) - 1) / 2) * width
            ax.bar(x, values, width, label=arm, color=COLOURS[j % len(COLOURS)])
            for xi, v, t in zip(x, values, texts):
                ax.text(xi, v + 0.02, t, ha="center", fontsize=7)
        ax.set_xticks(range(len(bars)), [b[0] for b in bars])
        ax.set_ylim(0, 1.3)  # the band above 1.1 holds the legend, clear of the bars' labels
        ax.set_yticks(np.linspace(0, 1, 6))
    left.set_title("single-stage tasks")
    right.set_title("long-horizon task")
    left.set_ylabel("success rate (12 initial positions)")
    left.legend(fontsize=7, loc="upper center", ncol=len(arms), frameon=False)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_results(root: str | Path, experiment: str, table: dict[str, dict[str, dict[str, Any]]],
                  extra: dict[str, Any] | None = None, notes: Sequence[str] = ()) -> str:
    """ROOT/results.json {"settings": {setting: {arm: row}}, ...extra}, results.md and real_world.png -> the table."""
    root = Path(root)
    text = markdown(table)
    payload = {"experiment": experiment, "settings": table, **(extra or {})}
    tmp = root / "results.json.tmp"
    tmp.write_text(json.dumps(payload, indent=2, default=str))
    tmp.replace(root / "results.json")
    lines = [f"# {experiment}", "", text, ("12 fixed initial positions per setting (visaflow_envs.franka.tasks."
             "initial_scenes); the two-stage task's subtask 2 is attempted from its own start where subtask 1 failed, "
             "so each subtask gets 12 trials; 'product' is the paper's whole-sequence number (rate 1 x rate 2)."), "",
             *notes]
    (root / "results.md").write_text("\n".join(lines).rstrip() + "\n")
    plot(table, root / "real_world.png")
    return text

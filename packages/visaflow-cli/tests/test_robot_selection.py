"""The first-K-per-task rule over several recording folders counts a task's demos in all folders together."""

from __future__ import annotations

import numpy as np
from visaflow_cli.experiment.stages import select_robot_demos


def _annotations_only(root, tasks):
    """A CALVIN split folder with only lang_annotations/auto_lang_ann.npy: one 10-frame window per task entry."""
    lang = {"language": {"ann": [f"do {t}" for t in tasks], "task": list(tasks)},
            "info": {"episodes": [], "indx": [(10 * i, 10 * i + 9) for i in range(len(tasks))]}}
    (root / "training" / "lang_annotations").mkdir(parents=True)
    np.save(root / "training" / "lang_annotations" / "auto_lang_ann.npy", lang, allow_pickle=True)
    return root


def test_per_task_counts_over_every_folder_in_folder_order(tmp_path):
    # two shards of one recording, each holding both tasks (as the demo's chains do)
    roots = [_annotations_only(tmp_path / "robot-D-0", ["open_drawer", "turn_on_led", "open_drawer"]),
             _annotations_only(tmp_path / "robot-D-1", ["turn_on_led", "open_drawer", "turn_on_led"])]
    chosen = select_robot_demos(roots, "training", per_task=2)
    assert [(folder, a.task, a.start) for folder, _, a in chosen] == [
        ("robot-D-0", "open_drawer", 0), ("robot-D-0", "turn_on_led", 10), ("robot-D-0", "open_drawer", 20),
        ("robot-D-1", "turn_on_led", 0)]
    assert len(select_robot_demos(roots, "training")) == 6  # no rule: every demo of every folder

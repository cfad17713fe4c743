"""The first-K-per-task rule over several recording folders counts a task's demos in all folders together, and a
few-demo run (data.per_task) is scored on the demos past each task's first K."""

from __future__ import annotations

import numpy as np
from visaflow_cli.experiment.stages import Experiment, select_robot_demos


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


def test_few_demo_stage_2_trains_on_the_first_k_and_is_scored_past_them():
    def selection(per_task, percent=None):
        arm = {"variant": "full"} if percent is None else {"variant": "full", "percent": percent}
        experiment = Experiment(None, {"data": {"percent": 10, "per_task": per_task}}, {"arm": arm})
        return experiment._stage2_selection(arm)

    assert selection(None) == (None, None)  # no rule: every extracted demo, train.holdout of them held out
    assert selection(8) == (8, 8)  # train on each task's first 8, score the demos past them
    assert selection(None, percent=5) == (26, None)  # an arm's own fraction (5% -> 26 a task)
    assert selection(8, percent=5) == (8, 8) and selection(30, percent=5) == (26, 30)  # the smaller K, scored past N

"""CALVIN's symbolic initial states, task chaining and seeded 5-task sequence sampling."""

from __future__ import annotations

from collections import Counter

import pytest
from visaflow_envs.calvin.sequences import (
    TASK_CATEGORIES,
    TASK_NAMES,
    apply_task,
    get_sequences,
    initial_states,
    is_valid_sequence,
    next_states,
    plan_to,
)
from visaflow_envs.playtable.tasks import TASK_NAMES as PLAYTABLE_TASKS


def test_tasks_and_initial_states_match_calvin():
    assert len(TASK_NAMES) == 34 and set(TASK_NAMES) == set(PLAYTABLE_TASKS)
    assert len(set(TASK_CATEGORIES.values())) == 11
    states = initial_states()
    assert len(states) == 192
    for s in states:
        places = [s[b] for b in ("red_block", "blue_block", "pink_block")]
        assert places.count("table") in (1, 2) and places.count("slider_left") < 2 and places.count("slider_right") < 2
        assert s["grasped"] == 0


def test_preconditions_and_effects():
    s = {"led": 0, "lightbulb": 1, "slider": "right", "drawer": "closed", "red_block": "table",
         "blue_block": "slider_left", "pink_block": "table", "grasped": 0}
    assert next_states(s, "close_drawer") == []
    s = apply_task(s, "open_drawer")
    assert s["drawer"] == "open"
    s = apply_task(s, "lift_blue_block_slider")  # the door on the right frees the left slot
    assert (s["blue_block"], s["grasped"]) == ("grasped", 1)
    assert next_states(s, "turn_on_led") == []  # nothing else while holding a block
    assert len(next_states(s, "stack_block")) == 2  # on red or on pink: ambiguous
    s = apply_task(s, "place_in_drawer")
    assert (s["blue_block"], s["grasped"]) == ("drawer", 0)
    with pytest.raises(ValueError, match="applicable variants"):
        apply_task(s, "move_slider_right")
    with pytest.raises(KeyError, match="unknown CALVIN task"):
        next_states(s, "fly")


def test_sequences_chain_are_distinct_and_seeded():
    seqs = get_sequences(40, seed=0)
    assert len(seqs) == 40
    for state, tasks in seqs:
        assert len(tasks) == 5 and len({TASK_CATEGORIES[t] for t in tasks}) == 5
        assert is_valid_sequence(state, tasks)
    assert seqs == get_sequences(40, seed=0)
    assert seqs != get_sequences(40, seed=1)
    # counts split evenly over the initial states, as np.array_split in CALVIN: 40 sequences -> 40 states
    assert len({tuple(sorted(s.items())) for s, _ in seqs}) == 40
    assert Counter(t for _, ts in seqs for t in ts).most_common(1)[0][1] < 40
    with pytest.raises(ValueError):
        get_sequences(0)


def test_plan_to_prepares_preconditions():
    start = initial_states()[0]
    assert plan_to(start, "turn_on_led") == []
    plan = plan_to(start, "unstack_block")
    assert len(plan) == 2
    s = start
    for task in plan:
        s = apply_task(s, task)
    assert len(next_states(s, "unstack_block")) == 1


ARTICULATED = ["open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "turn_on_led", "turn_off_led",
               "turn_on_lightbulb", "turn_off_lightbulb"]


def test_sequences_of_a_task_subset():
    from visaflow_envs.calvin.sequences import get_sequences, is_valid_sequence, max_sequence_length

    assert max_sequence_length(ARTICULATED) == 3  # drawer, sliding door, lights: three categories
    pairs = get_sequences(30, seed=1, length=3, tasks=ARTICULATED)
    assert len(pairs) == 30 and pairs == get_sequences(30, seed=1, length=3, tasks=list(reversed(ARTICULATED)))
    for state, seq in pairs:
        assert len(seq) == 3 and set(seq) <= set(ARTICULATED) and is_valid_sequence(state, seq)
    assert len({seq[0] for _, seq in pairs}) >= 4  # a short list still covers varied states and first tasks
    assert get_sequences(30, seed=2, length=3, tasks=ARTICULATED) != pairs
    with pytest.raises(ValueError, match="length <= 3"):
        get_sequences(5, length=4, tasks=ARTICULATED)
    with pytest.raises(ValueError, match="unknown tasks"):
        get_sequences(5, length=1, tasks=["open_drawer", "fly"])

"""CALVIN's symbolic world model: initial states, task preconditions / effects, 5-task sequence sampling.

Faithful to `calvin_agent/evaluation/multistep_sequences.py`:

- a symbolic state is {led, lightbulb: 0|1, slider: "left"|"right", drawer: "open"|"closed",
  <color>_block: "table"|"slider_left"|"slider_right"|"drawer"|"grasped"|"stacked_top"|"stacked_bottom",
  grasped: 0|1};
- initial states enumerate led x lightbulb x slider x drawer x block locations (table / slider sides),
  keeping those with 1-2 blocks on the table and < 2 blocks per slider side, nothing grasped;
- a task applies when exactly one of its variants' conditions holds; a sequence is 5 distinct tasks
  whose conditions chain and whose categories are all distinct;
- `num_sequences` are split evenly over the initial states (np.array_split), state i is sampled by
  rejection with `RandomState(i + seed * n_states)` and the whole list is shuffled with `RandomState(seed)`.
  With seed 0 this is CALVIN's own list (its worker i seeds `np.random.seed(i)` and it shuffles under seed 0).
"""

from __future__ import annotations

import functools
from collections import deque
from itertools import product

import numpy as np

BLOCKS = ("red_block", "blue_block", "pink_block")
_COLORS = ("red", "blue", "pink")
SLIDER_SIDES = ("slider_right", "slider_left")


def _task_table() -> dict[str, list[dict]]:
    """{task: [variant {"condition": {...}, "effect": {...}}]} in CALVIN's task order."""
    t: dict[str, list[dict]] = {}

    def on_table(block: str) -> list[dict]:
        return [{"condition": {block: "table", "grasped": 0}, "effect": {block: "table"}}]

    for verb in ("rotate", "push"):
        for color, block in zip(_COLORS, BLOCKS):
            for side in ("right", "left"):
                t[f"{verb}_{color}_block_{side}"] = on_table(block)
    t["move_slider_left"] = [{"condition": {"slider": "right", "grasped": 0}, "effect": {"slider": "left"}}]
    t["move_slider_right"] = [{"condition": {"slider": "left", "grasped": 0}, "effect": {"slider": "right"}}]
    t["open_drawer"] = [{"condition": {"drawer": "closed", "grasped": 0}, "effect": {"drawer": "open"}}]
    t["close_drawer"] = [{"condition": {"drawer": "open", "grasped": 0}, "effect": {"drawer": "closed"}}]
    grab = {"grasped": 1}
    for color, block in zip(_COLORS, BLOCKS):
        held = {block: "grasped", **grab}
        t[f"lift_{color}_block_table"] = [{"condition": {block: "table", "grasped": 0}, "effect": held}]
        # a block on one side of the sliding door is reachable when the door covers the other side
        t[f"lift_{color}_block_slider"] = [
            {"condition": {block: "slider_left", "slider": "right", "grasped": 0}, "effect": held},
            {"condition": {block: "slider_right", "slider": "left", "grasped": 0}, "effect": held},
        ]
        t[f"lift_{color}_block_drawer"] = [{"condition": {block: "drawer", "drawer": "open", "grasped": 0}, "effect": held}]
    t["place_in_slider"] = [
        {"condition": {block: "grasped", "slider": side, "grasped": 1}, "effect": {block: f"slider_{side}", "grasped": 0}}
        for block in BLOCKS
        for side in ("right", "left")
    ]
    t["place_in_drawer"] = [
        {"condition": {block: "grasped", "drawer": "open", "grasped": 1}, "effect": {block: "drawer", "grasped": 0}}
        for block in BLOCKS
    ]
    pairs = [(top, bottom) for top in BLOCKS for bottom in BLOCKS if top != bottom]
    t["stack_block"] = [
        {"condition": {top: "grasped", bottom: "table", "grasped": 1}, "effect": {top: "stacked_top", bottom: "stacked_bottom", "grasped": 0}}
        for top, bottom in pairs
    ]
    t["unstack_block"] = [
        {"condition": {top: "stacked_top", bottom: "stacked_bottom", "grasped": 0}, "effect": {top: "table", bottom: "table"}}
        for top, bottom in pairs
    ]
    for light in ("lightbulb", "led"):
        t[f"turn_on_{light}"] = [{"condition": {light: 0, "grasped": 0}, "effect": {light: 1}}]
        t[f"turn_off_{light}"] = [{"condition": {light: 1, "grasped": 0}, "effect": {light: 0}}]
    t["push_into_drawer"] = [
        {
            "condition": {block: "table", **{o: list(SLIDER_SIDES) for o in BLOCKS if o != block}, "drawer": "open", "grasped": 0},
            "effect": {block: "drawer", "grasped": 0},
        }
        for block in BLOCKS
    ]
    return t


#: task name -> list of variants with symbolic "condition" and "effect" dicts.
TASKS: dict[str, list[dict]] = _task_table()
#: The 34 task names in CALVIN's order.
TASK_NAMES: tuple[str, ...] = tuple(TASKS)


def _category(task: str) -> int:
    if task.startswith(("rotate_", "push_")) and task != "push_into_drawer":
        return 1
    for prefix, cat in (("move_slider", 2), ("open_drawer", 3), ("close_drawer", 3), ("place_in", 7), ("turn_", 8)):
        if task.startswith(prefix):
            return cat
    if task.startswith("lift_"):
        return {"table": 4, "slider": 5, "drawer": 6}[task.rsplit("_", 1)[1]]
    return {"push_into_drawer": 9, "stack_block": 10, "unstack_block": 11}[task]


#: task -> category; a sequence never holds two tasks of one category.
TASK_CATEGORIES: dict[str, int] = {t: _category(t) for t in TASK_NAMES}

#: Values each symbolic variable takes in the enumerated initial states (CALVIN's order).
INITIAL_CONDITIONS: dict[str, list] = {
    "led": [0, 1],
    "lightbulb": [0, 1],
    "slider": ["right", "left"],
    "drawer": ["closed", "open"],
    "red_block": ["table", "slider_right", "slider_left"],
    "blue_block": ["table", "slider_right", "slider_left"],
    "pink_block": ["table", "slider_right", "slider_left"],
    "grasped": [0],
}


def check_condition(state: dict, condition: dict) -> bool:
    """True when every variable matches (a list value means "any of")."""
    for key, want in condition.items():
        have = state[key]
        if isinstance(want, list):
            if have not in want:
                return False
        elif have != want:
            return False
    return True


def next_states(state: dict, task: str) -> list[dict]:
    """The states reached by each variant of `task` whose condition holds in `state`."""
    if task not in TASKS:
        raise KeyError(f"unknown CALVIN task {task!r}; tasks: {', '.join(TASK_NAMES)}")
    return [{**state, **v["effect"]} for v in TASKS[task] if check_condition(state, v["condition"])]


def apply_task(state: dict, task: str) -> dict:
    """The unique successor state of `task` from `state`; ValueError when it does not apply unambiguously."""
    states = next_states(state, task)
    if len(states) != 1:
        raise ValueError(f"task {task} has {len(states)} applicable variants in state {state}")
    return states[0]


def initial_states() -> list[dict]:
    """CALVIN's evaluation initial states: 1-2 blocks on the table, < 2 blocks per slider side."""
    states = []
    for values in product(*INITIAL_CONDITIONS.values()):
        if values.count("table") in (1, 2) and values.count("slider_right") < 2 and values.count("slider_left") < 2:
            states.append(dict(zip(INITIAL_CONDITIONS, values)))
    return states


def is_valid_sequence(state: dict, sequence) -> bool:
    """Each task applies with exactly one variant in turn, and all task categories differ."""
    for task in sequence:
        states = next_states(state, task)
        if len(states) != 1:
            return False
        state = states[0]
    categories = [TASK_CATEGORIES[t] for t in sequence]
    return len(set(categories)) == len(categories)


def _sample_for_state(state: dict, count: int, rng: np.random.RandomState, length: int,
                      names: tuple[str, ...] = TASK_NAMES) -> list[tuple[str, ...]]:
    # rng.permutation(n)[:k] is the draw legacy RandomState.choice(names, k, replace=False) makes, 4x cheaper
    out = []
    while len(out) < count:
        seq = tuple(names[j] for j in rng.permutation(len(names))[:length])
        if is_valid_sequence(state, seq):
            out.append(seq)
    return out


def max_sequence_length(tasks) -> int:
    """The longest valid sequence a task subset allows: one task per category, at most 5."""
    return min(5, len({TASK_CATEGORIES[t] for t in tasks}))


def _has_sequence(state: dict, names: tuple[str, ...], length: int) -> bool:
    """Whether some valid `length`-task sequence of `names` starts at `state` (depth-first)."""
    def search(current: dict, used: frozenset, depth: int) -> bool:
        if depth == length:
            return True
        for task in names:
            if TASK_CATEGORIES[task] in used:
                continue
            succ = next_states(current, task)
            if len(succ) == 1 and search(succ[0], used | {TASK_CATEGORIES[task]}, depth + 1):
                return True
        return False

    return search(state, frozenset(), 0)


@functools.lru_cache(maxsize=8)
def _cached_sequences(num_sequences: int, seed: int, length: int, tasks: tuple[str, ...] | None = None) -> tuple:
    states = initial_states()
    names = TASK_NAMES
    if tasks is not None:
        names = tasks
        # a seeded order of the states, so that fewer sequences than states still cover varied states
        states = [s for s in states if _has_sequence(s, names, length)]
        states = [states[i] for i in np.random.RandomState(seed).permutation(len(states))]
    counts = [len(c) for c in np.array_split(np.arange(num_sequences), len(states))]
    pairs = []
    for i, (state, count) in enumerate(zip(states, counts)):
        if count:
            rng = np.random.RandomState(i + seed * len(states))
            pairs.extend((state, seq) for seq in _sample_for_state(state, count, rng, length, names))
    np.random.RandomState(seed).shuffle(pairs)
    return tuple(pairs)


def get_sequences(num_sequences: int = 1000, seed: int = 0, length: int = 5,
                  tasks=None) -> list[tuple[dict, tuple[str, ...]]]:
    """`num_sequences` (initial symbolic state, `length` task names) pairs, seeded (seed 0 = CALVIN's list).

    `tasks`: draw the sequences from this subset of tasks only (e.g. the articulated ones), over a seeded
    order of the initial states from which such a sequence exists (CALVIN's fixed order would give a short
    list only the first states); `length` must then be <= `max_sequence_length(tasks)`.
    1000 sequences take ~30 s on one core (rejection sampling, as CALVIN); results are cached per process.
    """
    if num_sequences < 1:
        raise ValueError(f"num_sequences must be >= 1, got {num_sequences}")
    if not 1 <= length <= 5:
        raise ValueError(f"sequence length must be 1..5, got {length}")
    subset = None
    if tasks is not None:
        unknown = sorted(set(tasks) - set(TASK_NAMES))
        if unknown:
            raise ValueError(f"unknown tasks {unknown}; tasks: {', '.join(TASK_NAMES)}")
        subset = tuple(t for t in TASK_NAMES if t in set(tasks))  # CALVIN's order, whatever order was given
        if length > max_sequence_length(subset):
            raise ValueError(f"tasks {', '.join(subset)} span {max_sequence_length(subset)} task categories, so no "
                             f"sequence of {length} distinct-category tasks exists; use length <= "
                             f"{max_sequence_length(subset)}")
    return [(dict(state), seq) for state, seq in _cached_sequences(int(num_sequences), int(seed), int(length), subset)]


def plan_to(state: dict, task: str, max_depth: int = 4) -> list[str] | None:
    """Shortest list of tasks (breadth first, CALVIN task order) after which `task` applies uniquely.

    Used to record demonstrations of tasks whose precondition an initial state lacks (e.g. lift a block
    first, then place_in_slider). Returns [] when `task` applies already, None when unreachable.
    """
    key = lambda s: tuple(sorted(s.items()))
    queue, seen = deque([(state, [])]), {key(state)}
    while queue:
        current, plan = queue.popleft()
        if len(next_states(current, task)) == 1:
            return plan
        if len(plan) == max_depth:
            continue
        for name in TASK_NAMES:
            if name == task:
                continue
            succ = next_states(current, name)
            if len(succ) == 1 and key(succ[0]) not in seen:
                seen.add(key(succ[0]))
                queue.append((succ[0], plan + [name]))
    return None

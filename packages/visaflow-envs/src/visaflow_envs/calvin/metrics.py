"""CALVIN multistep metrics: success rates for 1..5 tasks in a row, Avg. Len., 95% intervals, tables.

`lengths` is the number of subtasks each sequence completed before its first failure (0..5).
The summary carries CALVIN's own keys beside ours (`calvin_keys`), so CALVIN's scripts read our results.json.
Intervals: Wilson score for each success rate (a binomial proportion, well behaved at 0 and 1); a
percentile bootstrap over the sequences (10,000 seeded resamples) for Avg. Len. A bootstrap of identical
lengths (six failed sequences) collapses to a point, which says nothing at small n: then the interval is
[sum of the rates' Wilson lower bounds, sum of their upper bounds] (Avg. Len. is the sum of the 1..5 rates),
e.g. 0.00-1.95 for six zeros.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

Z95 = 1.959963984540054
SEQUENCE_LENGTH = 5
BOOTSTRAP_RESAMPLES = 10_000


def _lengths(lengths: Sequence[int], horizon: int = SEQUENCE_LENGTH) -> np.ndarray:
    arr = np.asarray(lengths, dtype=np.int64).reshape(-1)
    if arr.size == 0:
        raise ValueError("no sequences to score")
    if arr.min() < 0 or arr.max() > horizon:
        raise ValueError(f"completed lengths must lie in 0..{horizon}, got {arr.min()}..{arr.max()}")
    return arr


def success_rates(lengths: Sequence[int], horizon: int = SEQUENCE_LENGTH) -> list[float]:
    """Fraction of sequences with >= i completed subtasks, i = 1..horizon."""
    arr = _lengths(lengths, horizon)
    return [float(np.mean(arr >= i)) for i in range(1, horizon + 1)]


def avg_len(lengths: Sequence[int]) -> float:
    """Mean number of subtasks completed per sequence (CALVIN's Avg. Len.)."""
    return float(np.mean(_lengths(lengths)))


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion successes / n."""
    if n <= 0:
        raise ValueError("n must be positive")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact bounds at the ends, no 1e-17 residue
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def bootstrap_interval(values: Sequence[float], resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0,
                       level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of `values` (seeded, so a results file is reproducible)."""
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    means = np.random.default_rng(seed).choice(arr, size=(resamples, arr.size), replace=True).mean(axis=1)
    tail = (1 - level) / 2 * 100
    lo, hi = np.percentile(means, [tail, 100 - tail])
    return float(lo), float(hi)


def two_level_bootstrap_interval(groups: Sequence[Sequence[float]], resamples: int = BOOTSTRAP_RESAMPLES,
                                 seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile interval of the mean of group means (e.g. groups = training seeds, values = their sequences).

    Each resample draws len(groups) groups with replacement, then each drawn group's values with replacement, so
    the interval holds the spread between groups as well as within them (a one-level bootstrap over one group's
    values holds the latter only). With one group it is a one-level bootstrap of that group's values; with few groups
    (3 seeds give 10 distinct draws of groups) it is coarse, and says so by being wide."""
    arrays = [np.asarray(g, dtype=np.float64).reshape(-1) for g in groups]
    if not arrays or any(a.size == 0 for a in arrays):
        raise ValueError("two_level_bootstrap_interval needs at least one group, none of them empty")
    rng = np.random.default_rng(seed)
    k = len(arrays)
    # within[g, r * k + j]: group g's resampled mean for slot j of resample r, one fresh draw per slot
    within = np.stack([rng.choice(a, size=(resamples * k, a.size), replace=True).mean(axis=1) for a in arrays])
    picked = rng.integers(0, k, size=(resamples, k))
    slots = np.arange(resamples * k).reshape(resamples, k)
    means = within[picked, slots].mean(axis=1)
    tail = (1 - level) / 2 * 100
    lo, hi = np.percentile(means, [tail, 100 - tail])
    return float(lo), float(hi)


def ci95(lengths: Sequence[int], horizon: int = SEQUENCE_LENGTH) -> dict[str, list]:
    """{"success_rates": [[lo, hi]] * horizon (Wilson), "avg_len": [lo, hi] (bootstrap; see the module)}."""
    arr = _lengths(lengths, horizon)
    n = len(arr)
    rates = [list(wilson_interval(int(np.sum(arr >= i)), n)) for i in range(1, horizon + 1)]
    if np.all(arr == arr[0]):
        avg = [float(sum(lo for lo, _ in rates)), float(sum(hi for _, hi in rates))]
    else:
        avg = list(bootstrap_interval(arr))
    return {"success_rates": rates, "avg_len": avg}


def calvin_keys(lengths: Sequence[int], per_task: Mapping[str, Mapping[str, int]] | None = None) -> dict:
    """The entry CALVIN's `evaluate_policy.py` (`print_and_save`) writes per epoch into its results.json.

    {"avg_seq_len": mean length, "chain_sr": {"1": s1, ..., "5": s5}, "task_info": {task: {"success": k,
    "total": n}}}: chain_sr's keys are strings, as CALVIN's integer keys read back from its JSON file;
    a task's total counts its attempts (its successes plus the subtask a sequence stopped at).
    """
    return {
        "avg_seq_len": avg_len(lengths),
        "chain_sr": {str(i): rate for i, rate in enumerate(success_rates(lengths), start=1)},
        "task_info": {task: {"success": int(c["success"]), "total": int(c["attempts"])}
                      for task, c in sorted((per_task or {}).items())},
    }


def summarize(lengths: Sequence[int], per_task: Mapping[str, Mapping[str, int]] | None = None) -> dict:
    """The metrics dict `visaflow eval` writes: success_rates, avg_len, ci95, sequences, per_task, and
    CALVIN's avg_seq_len, chain_sr, task_info (`calvin_keys`).

    per_task maps task -> {"success": k, "attempts": n}; a "rate" is added to each entry.
    """
    out = {"success_rates": success_rates(lengths), "avg_len": avg_len(lengths), "ci95": ci95(lengths), "sequences": len(lengths)}
    tasks = {}
    for task, counts in sorted((per_task or {}).items()):
        attempts = int(counts["attempts"])
        tasks[task] = {"success": int(counts["success"]), "attempts": attempts, "rate": counts["success"] / attempts if attempts else 0.0}
    out["per_task"] = tasks
    out.update(calvin_keys(lengths, per_task))
    return out


def markdown_table(rows: Mapping[str, Mapping], title: str = "Method") -> str:
    """Rows {arm name: metrics dict with success_rates and avg_len} -> the paper's table.

    | Method | 1 | 2 | 3 | 4 | 5 | Avg. Len. |  with rates in percent (one decimal) and Avg. Len. to 2 decimals.
    """
    if not rows:
        raise ValueError("markdown_table needs at least one row")
    lines = [f"| {title} | 1 | 2 | 3 | 4 | 5 | Avg. Len. |", "|---|---|---|---|---|---|---|"]
    for name, metrics in rows.items():
        rates = list(metrics["success_rates"])
        if len(rates) != SEQUENCE_LENGTH:
            raise ValueError(f"row {name!r}: success_rates must have {SEQUENCE_LENGTH} entries, got {len(rates)}")
        cells = " | ".join(f"{100 * r:.1f}%" for r in rates)
        lines.append(f"| {name} | {cells} | {float(metrics['avg_len']):.2f} |")
    return "\n".join(lines) + "\n"


def plot_success_rates(rows: Mapping[str, Mapping], path) -> None:
    """Grouped bars of the 1..5 success rates per arm with their 95% intervals, saved as PNG."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
    x = np.arange(1, SEQUENCE_LENGTH + 1)
    width = 0.8 / len(rows)
    for k, (name, metrics) in enumerate(rows.items()):
        rates = np.asarray(metrics["success_rates"]) * 100
        offset = (k - (len(rows) - 1) / 2) * width
        yerr = None
        if "ci95" in metrics:
            ci = np.asarray(metrics["ci95"]["success_rates"]) * 100
            yerr = np.stack([rates - ci[:, 0], ci[:, 1] - rates])
        ax.bar(x + offset, rates, width, yerr=yerr, capsize=3, label=f"{name} (Avg. Len. {float(metrics['avg_len']):.2f})")
    ax.set_xticks(x)
    ax.set_xlabel("tasks completed in a row")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)

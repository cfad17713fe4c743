"""Multistep metrics: success rates, Avg. Len., 95% intervals, the paper's table and the plot."""

from __future__ import annotations

import numpy as np
import pytest
from visaflow_envs.calvin import metrics


def test_rates_avg_len_and_intervals():
    lengths = [5, 5, 4, 3, 0, 1, 2, 5]
    rates = metrics.success_rates(lengths)
    assert rates == [7 / 8, 6 / 8, 5 / 8, 4 / 8, 3 / 8]
    assert metrics.avg_len(lengths) == pytest.approx(25 / 8)
    # Avg. Len. equals the sum of the success rates (CALVIN's identity)
    assert metrics.avg_len(lengths) == pytest.approx(sum(rates))
    ci = metrics.ci95(lengths)
    for (lo, hi), r in zip(ci["success_rates"], rates):
        assert 0 <= lo < r < hi <= 1
    lo, hi = ci["avg_len"]
    assert lo < 25 / 8 < hi
    # all-success: the Wilson interval stays inside [0, 1] and is not degenerate
    lo, hi = metrics.wilson_interval(50, 50)
    assert hi == 1.0 and 0.9 < lo < 1.0
    with pytest.raises(ValueError, match="0..5"):
        metrics.success_rates([6])
    with pytest.raises(ValueError, match="no sequences"):
        metrics.avg_len([])


def test_summary_table_and_plot(tmp_path):
    res = metrics.summarize([5, 4, 0], {"open_drawer": {"success": 2, "attempts": 3}})
    assert res["sequences"] == 3 and res["per_task"]["open_drawer"]["rate"] == pytest.approx(2 / 3)
    paper = {"success_rates": [0.89, 0.738, 0.568, 0.448, 0.314], "avg_len": 2.96}
    table = metrics.markdown_table({"ViSA-Flow": paper, "ours": res})
    lines = table.strip().splitlines()
    assert lines[0] == "| Method | 1 | 2 | 3 | 4 | 5 | Avg. Len. |"
    assert lines[2] == "| ViSA-Flow | 89.0% | 73.8% | 56.8% | 44.8% | 31.4% | 2.96 |"
    assert lines[3].startswith("| ours | 66.7% | 66.7% |")
    metrics.plot_success_rates({"ours": res, "paper": paper}, tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="5 entries"):
        metrics.markdown_table({"x": {"success_rates": np.ones(3), "avg_len": 1}})


def test_summary_carries_calvins_own_keys():
    """CALVIN's print_and_save writes {"avg_seq_len", "chain_sr": {"1".."5"}, "task_info": {task: {"success", "total"}}}."""
    res = metrics.summarize([5, 4, 0], {"open_drawer": {"success": 2, "attempts": 3}, "turn_on_led": {"success": 1, "attempts": 1}})
    assert res["avg_seq_len"] == res["avg_len"] == 3.0
    assert res["chain_sr"] == {"1": 2 / 3, "2": 2 / 3, "3": 2 / 3, "4": 2 / 3, "5": 1 / 3}
    assert list(res["chain_sr"].values()) == res["success_rates"]
    assert res["task_info"] == {"open_drawer": {"success": 2, "total": 3}, "turn_on_led": {"success": 1, "total": 1}}


def test_avg_len_interval_is_a_seeded_bootstrap_and_never_a_point():
    lengths = [0, 1, 0, 2, 3, 1, 0, 1]
    lo, hi = metrics.ci95(lengths)["avg_len"]
    assert (lo, hi) == metrics.bootstrap_interval(lengths)  # reproducible: the resampling is seeded
    assert lo < np.mean(lengths) < hi
    # identical lengths: a bootstrap collapses; the interval is the sum of the rates' Wilson bounds instead
    lo, hi = metrics.ci95([0] * 6)["avg_len"]
    assert lo == 0.0 and hi == pytest.approx(5 * metrics.wilson_interval(0, 6)[1])
    lo, hi = metrics.ci95([2] * 20)["avg_len"]
    assert lo < 2.0 < hi


def test_two_level_interval_holds_the_spread_between_groups():
    # three training seeds whose sequences each agree within a seed but differ between seeds
    groups = [[0] * 20, [1] * 20, [2] * 20]
    lo, hi = metrics.two_level_bootstrap_interval(groups)
    assert (lo, hi) == metrics.two_level_bootstrap_interval(groups)  # seeded
    assert lo == 0.0 and hi == 2.0  # drawing seeds alone can give all-0 or all-2
    pooled_lo, pooled_hi = metrics.bootstrap_interval(np.concatenate(groups))
    assert pooled_hi - pooled_lo < 1.0 < hi - lo  # pooling the 60 values as one sample hides the seeds' spread
    # one group: a one-level bootstrap of its values
    values = [0, 1, 0, 2, 3, 1, 0, 1]
    lo, hi = metrics.two_level_bootstrap_interval([values])
    assert lo < np.mean(values) < hi
    assert lo == pytest.approx(metrics.bootstrap_interval(values)[0], abs=0.15)
    with pytest.raises(ValueError, match="none of them empty"):
        metrics.two_level_bootstrap_interval([[1, 2], []])

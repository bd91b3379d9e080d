"""The rliable statistics of a control-suite table: per series and task the run scores
(``TaskScores``), the IQM interval at each task and over every task (``ALL``), and the probability
of improvement of one series over another."""

from __future__ import annotations

import numpy as np
import pandas as pd

from icil.experiments.report import statistics
from icil.experiments.report.plotting import Layout, method_order

ALL = "all"
"""The key of the aggregate over every task (every N or k) among a series' intervals."""

TaskScores = dict[str, dict[object, np.ndarray]]
"""Per series (method or ablation), per task (an N or k), the run scores."""


def task_scores(rows: pd.DataFrame, layout: Layout) -> TaskScores:
    """The ok rows' normalized returns per series and task, in run order (a resample draws by
    position: the table's row order does not change an interval)."""
    ok = rows[(rows["status"] == "ok") & pd.to_numeric(rows["normalized_return"], errors="coerce").notna()]
    order = (
        method_order(ok["method"]) if layout.series == "method" else list(dict.fromkeys(ok[layout.series]))
    )
    ok = ok.sort_values("run", kind="stable")
    scores: TaskScores = {}
    for name in order:
        part = ok[ok[layout.series] == name]
        groups = part.groupby(layout.task, sort=True)["normalized_return"]
        scores[name] = {task: values.to_numpy(dtype=float) for task, values in groups}
    return scores


def iqm_intervals(by_task: dict[object, np.ndarray]) -> dict[object, statistics.Interval]:
    """The IQM interval at each task (the runs the sample) and over every task (``ALL``)."""
    intervals = {task: statistics.interval_estimate([runs]) for task, runs in by_task.items()}
    return {**intervals, ALL: statistics.interval_estimate(list(by_task.values()))}


def improvement(
    x: dict[object, np.ndarray], y: dict[object, np.ndarray], tasks: list
) -> dict[object, statistics.Interval]:
    """P(X > Y) at each task both have runs in, and over all of those (``ALL``)."""
    shared = [task for task in tasks if task in x and task in y]
    if not shared:
        return {}
    at_task = {task: statistics.improvement_interval([x[task]], [y[task]]) for task in shared}
    overall = statistics.improvement_interval([x[t] for t in shared], [y[t] for t in shared])
    return {**at_task, ALL: overall}

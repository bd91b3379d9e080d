"""The rliable figures of a test environment: each series' performance profile with its bootstrap
band, and its IQM with the 95% interval over every task and at each task."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from icil.experiments.report import statistics
from icil.experiments.report.plotting import TASK_AXES, Layout, save_tight_layout, series_style
from icil.experiments.report.score_intervals import ALL, TaskScores


def draw_profile(scores: TaskScores, layout: Layout, heading: str, path: Path) -> Path:
    """Each series' performance profile over every task, with its bootstrap band."""
    runs = {name: list(by_task.values()) for name, by_task in scores.items()}
    taus = statistics.profile_taus(list(runs.values()))
    figure, axis = plt.subplots(figsize=(6.4, 3.8))
    for index, (name, tasks) in enumerate(runs.items()):
        profile = statistics.performance_profile(tasks, taus)
        (line,) = axis.plot(taus, profile.fraction, label=layout.label(name), **series_style(name, index))
        axis.fill_between(taus, profile.low, profile.high, color=line.get_color(), alpha=0.12, linewidth=0)
    axis.set_xlabel("normalized return τ")
    axis.set_ylabel("fraction of runs with score > τ")
    axis.set_ylim(-0.02, 1.02)
    axis.set_title(heading, fontsize=9)
    axis.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    save_tight_layout(figure, path)
    return path


def draw_iqm(
    intervals: dict[str, dict[object, statistics.Interval]],
    tasks: list,
    layout: Layout,
    heading: str,
    path: Path,
) -> Path:
    """Each series' IQM with its 95% interval: over every task (left), and at each task (right)."""
    figure, (overall, by_task) = plt.subplots(
        1, 2, figsize=(9.6, 3.8), gridspec_kw={"width_ratios": [1, 2]}, sharey=True
    )
    _iqm_overall(overall, intervals, layout)
    _iqm_by_task(by_task, intervals, tasks, layout)
    overall.set_ylabel("IQM of normalized return")
    overall.set_title(f"all {layout.task_label}", fontsize=9)
    by_task.set_title(f"{heading}, at each {layout.task_label}", fontsize=9)
    by_task.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    save_tight_layout(figure, path)
    return path


def _error(intervals: Sequence[statistics.Interval]) -> np.ndarray:
    """Matplotlib's (2, n) error bars of ``intervals`` (clipped at 0: a percentile interval need not
    hold its point estimate)."""
    point = np.array([interval.point for interval in intervals])
    low = np.array([interval.low for interval in intervals])
    high = np.array([interval.high for interval in intervals])
    return np.clip([point - low, high - point], 0, None)


def _iqm_overall(axis, intervals: dict[str, dict[object, statistics.Interval]], layout: Layout) -> None:
    for index, (name, by_task) in enumerate(intervals.items()):
        style = {key: value for key, value in series_style(name, index).items() if key != "linestyle"}
        axis.errorbar(
            [index], [by_task[ALL].point], yerr=_error([by_task[ALL]]), marker="o", capsize=3, **style
        )
    axis.set_xticks(
        range(len(intervals)), [layout.label(name) for name in intervals], rotation=60, fontsize=7
    )


def _iqm_by_task(
    axis, intervals: dict[str, dict[object, statistics.Interval]], tasks: list, layout: Layout
) -> None:
    """IQM against N (or k), the series dodged sideways so that their bars do not hide each other."""
    step = float(np.min(np.diff(tasks))) if len(tasks) > 1 else 1.0
    width = 0.6 * step / max(len(intervals), 1)
    for index, (name, by_task) in enumerate(intervals.items()):
        keys = [task for task in tasks if task in by_task]
        shift = (index - (len(intervals) - 1) / 2) * width
        x = np.array(keys, dtype=float) + shift
        point = [by_task[key].point for key in keys]
        error = _error([by_task[key] for key in keys])
        style = series_style(name, index)
        axis.errorbar(
            x, point, yerr=error, marker="o", markersize=3, capsize=2, label=layout.label(name), **style
        )
    axis.set_xticks(tasks)
    axis.set_xlabel(TASK_AXES.get(layout.task, layout.task))

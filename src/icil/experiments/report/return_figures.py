"""Figures 3, 5 and 7: the normalized return against N (or k), one panel per evaluation environment
(the test laws first, then the training environments).

Each series (method or ablation) is drawn with the statistics of the benchmark's report: its IQM
with the 95% stratified-bootstrap interval (``statistics.interval_estimate``, the numbers of the
report's IQM tables) as a line and band, and below it the mean ± standard error over runs (the
numbers of the report's main tables). A reference row (causal-only, spurious-only) is a dashed line
without a band: a ceiling or floor to read the methods against, not a method. With one N the x axis
is the series instead, each an IQM with its interval and, beside it, the mean ± s.e.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.lines import Line2D

from icil.experiments.report import statistics
from icil.experiments.report.plotting import REFERENCES, Layout, env_order, save_figure, series_style

ENV_TITLES = {"test": "test environment", "train0": "training environment 0"}
BAND_ALPHA = 0.12
PANEL = (3.3, 2.5)
MOST_COLUMNS = 6


@dataclass(frozen=True)
class Point:
    """One (series, task, environment): the IQM and its interval, the mean and its standard error."""

    iqm: statistics.Interval
    mean: float
    sem: float


def return_points(rows: pd.DataFrame, layout: Layout) -> dict[str, dict[str, dict[object, Point]]]:
    """Per environment, per series, per task (N or k): the ok rows' ``Point``. Runs are taken in
    run order, as the report's IQM tables take them (so the intervals are the same numbers)."""
    returns = pd.to_numeric(rows["normalized_return"], errors="coerce")
    ok = rows[(rows["status"] == "ok") & returns.notna()].sort_values("run", kind="stable")
    points: dict[str, dict[str, dict[object, Point]]] = {}
    for env in env_order(ok["env"]):
        in_env = ok[ok["env"] == env]
        by_series: dict[str, dict[object, Point]] = {}
        for (name, task), part in in_env.groupby([layout.series, layout.task], sort=True):
            runs = part["normalized_return"].to_numpy(dtype=float)
            sem = float(runs.std(ddof=1) / np.sqrt(runs.size)) if runs.size > 1 else 0.0
            point = Point(statistics.interval_estimate([runs]), float(runs.mean()), sem)
            by_series.setdefault(str(name), {})[task] = point
        points[env] = by_series
    return points


def draw_returns(rows: pd.DataFrame, layout: Layout, order: Sequence[str], heading: str, path: Path) -> None:
    """``returns_figure`` written to ``path``."""
    save_figure(returns_figure(rows, layout, order, heading), path, dpi=110)


def returns_figure(rows: pd.DataFrame, layout: Layout, order: Sequence[str], heading: str) -> plt.Figure:
    """The figure of ``rows`` (one selection's rows of one suite); ``order``: the series in the
    order of the legend. Several N (or k): per environment a panel per series against the focus
    (``_against_task_figure``); one: per environment a panel of every series (``_one_task_figure``)."""
    points = return_points(rows, layout)
    tasks = sorted(
        {task for by_series in points.values() for by_task in by_series.values() for task in by_task}
    )
    series = [name for name in order if any(name in by_series for by_series in points.values())]
    if len(tasks) > 1:
        figure = _against_task_figure(points, series, tasks, layout)
    else:
        figure = _one_task_figure(points, series, tasks, layout)
    figure.suptitle(heading, fontsize=10)
    figure.tight_layout()
    return figure


def _grid(panels: int, most: int) -> tuple[int, int]:
    """(rows, columns) of ``panels`` panels, at most ``most`` a row, the rows as even as can be."""
    rows = max(1, math.ceil(panels / most))
    return rows, max(1, math.ceil(panels / rows))


def _against_task_figure(
    points: dict[str, dict[str, dict[object, Point]]], series: list[str], tasks: list, layout: Layout
) -> plt.Figure:
    """Small multiples against N: per environment a panel per series, each with the focus (ICIL)
    and the reference rows drawn in it too, so that each comparison is read on its own."""
    focus = layout.focus if layout.focus in series else None
    compared = [name for name in series if name != focus and name not in REFERENCES] or series[:1]
    references = [name for name in series if name in REFERENCES]
    block_rows, columns = _grid(len(compared), MOST_COLUMNS)
    envs = list(points)
    width, height = PANEL
    figure, axes = plt.subplots(
        block_rows * len(envs),
        columns,
        figsize=(width * columns + 2.0, height * block_rows * len(envs) + 0.5),
        sharey=True,
        squeeze=False,
    )
    step = float(np.min(np.diff(np.asarray(tasks, dtype=float))))
    for env_index, env in enumerate(envs):
        by_series = points[env]
        for slot, name in enumerate(compared):
            axis = axes[env_index * block_rows + slot // columns][slot % columns]
            drawn = [name, *([focus] if focus and focus != name else []), *references]
            for rank, other in enumerate(drawn):
                if other in by_series:
                    shift = (0.12 if rank == 0 else -0.12 if other == focus else 0.0) * step
                    _series_against_task(axis, by_series[other], other, series.index(other), layout, shift)
            versus = f" vs {layout.label(focus)}" if focus and focus != name else ""
            axis.set_title(
                f"{ENV_TITLES.get(env, env)}: {layout.label(name)}{versus}", fontsize=8, loc="left"
            )
            axis.set_xticks(list(tasks))
        for slot in range(len(compared), block_rows * columns):
            axes[env_index * block_rows + slot // columns][slot % columns].axis("off")
    for axis in axes[-1]:
        axis.set_xlabel(layout.task_axis, fontsize=7)
    _finish(figure, axes, [name for name in [focus, *references] if name], series, layout)
    return figure


def _series_against_task(
    axis: plt.Axes, by_task: dict[object, Point], name: str, index: int, layout: Layout, shift: float
) -> None:
    """A series' IQM as a line with its 95% interval as a band (a reference row: a dashed line, no
    band), and its mean ± s.e. as open markers, ``shift`` aside so as not to hide the line."""
    keys = sorted(by_task)
    x = np.asarray(keys, dtype=float)
    got = [by_task[key] for key in keys]
    style = series_style(name, index)
    (line,) = axis.plot(x, [p.iqm.point for p in got], label=layout.label(name), **style)
    if name in REFERENCES:
        return
    low, high = [p.iqm.low for p in got], [p.iqm.high for p in got]
    axis.fill_between(x, low, high, color=line.get_color(), alpha=BAND_ALPHA, linewidth=0)
    axis.errorbar(
        x + shift,
        [p.mean for p in got],
        yerr=[p.sem for p in got],
        linestyle="none",
        marker="o",
        markersize=3,
        markerfacecolor="white",
        capsize=1.5,
        elinewidth=0.8,
        color=line.get_color(),
    )


def _one_task_figure(
    points: dict[str, dict[str, dict[object, Point]]], series: list[str], tasks: list, layout: Layout
) -> plt.Figure:
    """One N: per environment a panel with a position per series (see ``_series_at_one_task``)."""
    envs = list(points) or ["test"]
    rows, columns = _grid(len(envs), 3)
    width, height = PANEL
    figure, axes = plt.subplots(
        rows, columns, figsize=(width * columns + 2.0, height * rows + 0.8), sharey=True, squeeze=False
    )
    for slot, env in enumerate(envs):
        axis = axes[slot // columns][slot % columns]
        _series_at_one_task(axis, points.get(env, {}), series, layout)
        title = ENV_TITLES.get(env, env)
        axis.set_title(
            f"{title}, {layout.task_label} = {tasks[0]}" if tasks else title, fontsize=8, loc="left"
        )
        if not points:
            axis.text(0.5, 0.5, "no finished run", ha="center", va="center", transform=axis.transAxes)
    for slot in range(len(envs), rows * columns):
        axes[slot // columns][slot % columns].axis("off")
    _finish(figure, axes, [name for name in series if name in REFERENCES], series, layout)  # the rest: ticks
    return figure


def _series_at_one_task(
    axis: plt.Axes, by_series: dict[str, dict[object, Point]], series: Sequence[str], layout: Layout
) -> None:
    """A position per series: its IQM and 95% interval (filled marker, thick bar) and beside it its
    mean ± s.e. (open marker); the reference rows as dashed horizontal lines at their IQM."""
    drawn = [name for name in series if name in by_series and name not in REFERENCES]
    for index, name in enumerate(series):
        if name not in by_series:
            continue
        (point,) = by_series[name].values()
        style = series_style(name, index)
        if name in REFERENCES:
            axis.axhline(
                point.iqm.point, color=style["color"], linestyle="--", linewidth=1.2, label=layout.label(name)
            )
            continue
        x = drawn.index(name)
        error = np.clip([[point.iqm.point - point.iqm.low], [point.iqm.high - point.iqm.point]], 0, None)
        axis.errorbar(
            [x], [point.iqm.point], yerr=error, marker="o", markersize=4, color=style["color"], linewidth=2.4
        )
        axis.errorbar(
            [x + 0.3],
            [point.mean],
            yerr=[point.sem],
            marker="o",
            markersize=3,
            capsize=1.5,
            color=style["color"],
            markerfacecolor="white",
            elinewidth=0.8,
        )
    axis.set_xticks(range(len(drawn)), [layout.label(name) for name in drawn], rotation=60, fontsize=7)
    axis.set_xlim(-0.6, len(drawn) - 0.1)


def _finish(
    figure: plt.Figure, axes: np.ndarray, named: Sequence[str], series: list[str], layout: Layout
) -> None:
    """The 0 and 1 lines, the y labels and one legend for the figure: what the line, band and open
    markers mean, and the series ``named`` (a reference row dashed); ``series`` gives the colours."""
    for axis in [axis for axis in axes.flat if axis.axison]:  # not the empty slots of a grid
        axis.axhline(1.0, color="grey", linestyle=":", linewidth=0.8)
        axis.axhline(0.0, color="grey", linestyle=":", linewidth=0.8)
        axis.tick_params(labelsize=7)
    for row in axes:
        row[0].set_ylabel("normalized return", fontsize=8)
    handles = [
        Line2D(
            [],
            [],
            color="0.3",
            marker="o",
            markersize=4,
            linewidth=2.0,
            label="IQM, 95% interval (band or bar)",
        ),
        Line2D(
            [],
            [],
            color="0.3",
            marker="o",
            markersize=3,
            markerfacecolor="white",
            linestyle="none",
            label="mean ± s.e. over runs",
        ),
    ]
    for name in named:
        style = series_style(name, series.index(name))
        label = f"{layout.label(name)}: IQM" if name in REFERENCES else layout.label(name)
        handles.append(Line2D([], [], **style, label=label))
    figure.legend(handles=handles, fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))

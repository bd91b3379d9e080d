"""Figures 3, 5, 6 and 7 in a report: each figure (figure 6 drawn here, the others by
``return_figures``) and its section: the mean ± standard error over runs against N (or k), ICIL
against the best baseline, and whether each method fits its own training data (``FITS``)."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from icil.experiments.report.figure_kinds import LAYOUTS
from icil.experiments.report.plotting import (
    REFERENCES,
    Layout,
    display_name,
    method_order,
    save_tight_layout,
    series_style,
)
from icil.experiments.report.report_tables import markdown_table, md_cell, summarize
from icil.experiments.report.return_figures import draw_returns


def control_section(experiment: str, suite: str, frame: pd.DataFrame, path: Path, title: str = "") -> str:
    """Figure 3, 5 (ablations), 6 (train-test) or 7 (noise) and its report section; ``title`` names
    the selection (empty: paper defaults)."""
    test = frame[frame["env"] == "test"]
    if experiment == "train-test":
        table = summarize(frame, ["method", "env", "n_traj"])
        methods = list(dict.fromkeys(table["method"]))
        figure, axes = plt.subplots(
            1, len(methods), figsize=(4.2 * len(methods), 3.4), sharey=True, squeeze=False
        )
        for axis, method in zip(axes[0], methods, strict=True):
            _lines(axis, table[table["method"] == method], "n_traj", "env")
            axis.set_title(display_name(method))
            axis.set_xlabel("trajectories per training environment")
            axis.legend(fontsize=8)
        axes[0][0].set_ylabel("normalized return")
        save_tight_layout(figure, path)
        lines = [f"## Figure 6: train vs test, {suite}{title}", ""]
        for method in methods:
            part = table[table["method"] == method]
            lines += [f"### {display_name(method)}", "", *markdown_table(part, "env", "n_traj"), ""]
        train0 = table[table["env"] == "train0"]
        return "\n".join(
            lines + _not_fitting(train0.assign(method=train0["method"].map(display_name)), "method")
        )
    if experiment == "noise":
        table = summarize(test, ["method", "n_spurious"])
        _draw_returns(frame, experiment, f"Robustness to spurious variables, {suite}{title}", path)
        return "\n".join(
            [
                f"## Figure 7: spurious variables, {suite}{title}",
                "",
                *markdown_table(
                    table.assign(method=table["method"].map(display_name)), "method", "n_spurious"
                ),
                "",
            ]
        )
    series = "ablation" if experiment == "ablations" else "method"
    table = summarize(test, [series, "n_traj"])
    heading = "ICIL ablations" if experiment == "ablations" else "Normalized return"
    _draw_returns(frame, experiment, f"{heading}, {suite}{title}", path)
    number = "5" if experiment == "ablations" else "3"
    comparison = _icil_against_best_baseline(table, test) if series == "method" else []
    if series == "method":
        table = table.assign(method=table["method"].map(display_name))
    return "\n".join(
        [
            f"## Figure {number}: {suite}{title}",
            "",
            *markdown_table(table, series, "n_traj"),
            "",
            *comparison,
            *_train0_table(frame, series),
        ]
    )


def _lines(axis, table: pd.DataFrame, x: str, series: str, label=lambda s: s) -> None:
    for index, (name, part) in enumerate(table.groupby(series, sort=False)):
        part = part.sort_values(x)
        style = series_style(name, index) if series in ("method", "ablation") else {}
        axis.errorbar(
            part[x],
            part["mean"],
            yerr=part["sem"],
            marker="o",
            markersize=4,
            capsize=3,
            label=label(name),
            **style,
        )
    axis.set_xticks(sorted(set(table[x])))
    axis.axhline(1.0, color="grey", linestyle=":", linewidth=0.8)
    axis.axhline(0.0, color="grey", linestyle=":", linewidth=0.8)


def _draw_returns(rows: pd.DataFrame, experiment: str, heading: str, path: Path) -> None:
    """Figure 3, 5 or 7 of ``rows``: per evaluation environment the IQM with its 95% interval and
    the mean ± s.e. against N (or k), as ``return_figures.draw_returns`` draws them."""
    layout = LAYOUTS.get(experiment, Layout())
    names = rows[layout.series]
    order = method_order(names) if layout.series == "method" else list(dict.fromkeys(names))
    draw_returns(rows, layout, order, heading, path)


def _train0_table(frame: pd.DataFrame, series: str) -> list[str]:
    """The same table in training environment 0, where the rows have it (does a method fit?)."""
    train0 = frame[frame["env"] == "train0"]
    if train0.empty:
        return []
    table = summarize(train0, [series, "n_traj"])
    if series == "method":
        table = table.assign(method=table["method"].map(display_name))
    return [
        "Training environment 0 (train0):",
        "",
        *markdown_table(table, series, "n_traj"),
        "",
        *_not_fitting(table, series),
    ]


FITS = 0.9
"""The normalized return in training environment 0 below which a method does not fit its own data
(issue 10: a baseline that does not fit is a bug to find, not a result)."""


def _not_fitting(train0: pd.DataFrame, series: str) -> list[str]:
    """Which series fall below ``FITS`` in train0; nothing where the table has no train0 rows."""
    if train0.empty:
        return []
    low = train0[train0["mean"] < FITS]
    if low.empty:
        return [f"Every {series} reaches {FITS} in train0 at every N.", ""]
    names = [
        f"{name} (N = {', '.join(str(n) for n in sorted(part['n_traj']))})"
        for name, part in low.groupby(series, sort=False)
    ]
    return [f"Below {FITS} in train0, so not fitting their own training data: {'; '.join(names)}.", ""]


def _icil_against_best_baseline(table: pd.DataFrame, rows: pd.DataFrame) -> list[str]:
    """ICIL against the baseline with the highest mean at each N.

    Run r gives every method the same demonstrations and test environment, so the gap is also
    given paired: the mean and standard error over runs of ICIL's return minus the baseline's.
    """
    if "icil" not in set(table["method"]) or len(set(table["method"])) < 2:
        return []
    lines = [
        "ICIL against the best baseline at each N (gap = ICIL - baseline; paired over runs, "
        "which share demonstrations and test environment):",
        "",
        "| N | best baseline | baseline | ICIL | paired gap | gap / s.e. |",
        "|---|---|---|---|---|---|",
    ]
    per_run = rows[rows["status"] == "ok"].pivot_table(
        index=["n_traj", "run"], columns="method", values="normalized_return"
    )
    for n_traj, part in table.groupby("n_traj", sort=True):
        icil = part[part["method"] == "icil"]
        baselines = part[(part["method"] != "icil") & ~part["method"].isin(REFERENCES)]
        if icil.empty or baselines.empty:
            continue
        icil_row = icil.iloc[0]
        best = baselines.loc[baselines["mean"].idxmax()]
        gaps = (per_run.loc[n_traj, "icil"] - per_run.loc[n_traj, best["method"]]).dropna()
        gap_sem = float(gaps.std() / np.sqrt(len(gaps))) if len(gaps) > 1 else 0.0
        ratio = f"{gaps.mean() / gap_sem:+.1f}" if gap_sem > 0 else "n/a"
        lines.append(
            f"| {n_traj} | {md_cell(display_name(best['method']))} | {best['mean']:.3f} ± {best['sem']:.3f} | "
            f"{icil_row['mean']:.3f} ± {icil_row['sem']:.3f} | {gaps.mean():+.3f} ± {gap_sem:.3f} | {ratio} |"
        )
    return [*lines, ""]

"""Table 2 in a report: ACC, AUC and APR per method and hospital (mean ± std over runs, and the
runs' bootstrap intervals), and its bar plot in the held-out hospital."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from icil.evaluation.metrics import INTERVAL_NAMES
from icil.experiments.report.plotting import display_name, method_order, save_tight_layout
from icil.experiments.report.report_tables import md_cell

METRICS = ("acc", "auc", "apr")


def draw_table2(suite: str, frame: pd.DataFrame, path: Path) -> str:
    """Table 2: ACC, AUC and APR (mean ± std over runs, and the mean bootstrap interval) per method
    and hospital, and a bar plot."""
    ok = frame[frame["status"] == "ok"]
    stats = ok.groupby(["method", "env"], sort=False)[list(METRICS)].agg(["mean", "std"])
    # each run's bootstrap bounds, averaged over runs (NaN where the runs have none)
    bounds = ok[["method", "env", *INTERVAL_NAMES]].groupby(["method", "env"], sort=False).mean()
    envs = list(dict.fromkeys(ok["env"]))
    test_env = sorted(envs)[-1]
    note = f"Held-out hospital: {test_env}; mean ± std over runs."
    if bounds.notna().to_numpy().any():
        note += " [lo, hi]: 95% bootstrap interval over the hospital's stays, the runs' bounds averaged."
    lines = [f"## Table 2: {suite}", "", note, ""]
    for env in [test_env, *[e for e in envs if e != test_env]]:
        lines += [f"### {env}", "", "| method | ACC | AUC | APR |", "|---|---|---|---|"]
        for method in method_order(ok["method"]):
            if (method, env) not in stats.index:
                continue
            row = stats.loc[(method, env)]
            cells = [
                f"{row[(m, 'mean')]:.3f} ± {np.nan_to_num(row[(m, 'std')]):.3f}"
                + _interval(bounds.loc[(method, env)], m)
                for m in METRICS
            ]
            lines.append(f"| {md_cell(display_name(method))} | " + " | ".join(cells) + " |")
        lines.append("")
    test = stats.xs(test_env, level="env")
    ceiling = test.loc["clinician"] if "clinician" in test.index else None
    learnt = test.drop(index="clinician", errors="ignore")
    learnt = learnt.loc[[m for m in method_order(ok["method"]) if m in learnt.index]]
    figure, axes = plt.subplots(1, 3, figsize=(12, 3.6), sharey=True)
    for axis, metric in zip(axes, METRICS, strict=True):
        axis.bar(
            range(len(learnt)), learnt[(metric, "mean")], yerr=learnt[(metric, "std")].fillna(0), capsize=3
        )
        if ceiling is not None:
            axis.axhline(
                ceiling[(metric, "mean")], color="black", linestyle="--", linewidth=1, label="clinicians"
            )
            axis.legend(fontsize=8)
        axis.set_xticks(range(len(learnt)), [display_name(m) for m in learnt.index], rotation=60, fontsize=8)
        axis.set_title(f"{metric.upper()} in {test_env}")
        axis.set_ylim(0, 1)
    save_tight_layout(figure, path)
    return "\n".join(lines)


def _interval(bounds: pd.Series, metric: str) -> str:
    """`` [lo, hi]`` of ``metric``'s bootstrap bounds, or nothing where the rows have none."""
    low, high = bounds[f"{metric}_lo"], bounds[f"{metric}_hi"]
    return "" if np.isnan(low) or np.isnan(high) else f" [{low:.3f}, {high:.3f}]"

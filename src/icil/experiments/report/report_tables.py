"""The Markdown of a report's tables: a cell escaped (``md_cell``), the mean ± standard error of the
normalized return over runs (``summarize``) and its pivot as a Markdown table (``markdown_table``)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from icil.experiments.report.plotting import in_method_order


def md_cell(value: object) -> str:
    """``value`` as one Markdown table cell: a '|' or a line break would split the row."""
    return str(value).replace("\\", "\\\\").replace("|", "\\|").replace("\r", " ").replace("\n", " ")


def summarize(frame: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    """Mean, standard error and count of the normalized return over runs (ok rows only); grouped
    by method, the methods come in registry order."""
    ok = frame[frame["status"] == "ok"]
    grouped = ok.groupby(by, sort=False)["normalized_return"]
    table = grouped.agg(mean="mean", std="std", runs="count").reset_index()
    table["sem"] = table["std"].fillna(0.0) / np.sqrt(table["runs"])
    return in_method_order(table) if "method" in by else table


def markdown_table(table: pd.DataFrame, rows: str, columns: str) -> list[str]:
    table = table.assign(
        cell=[f"{m:.3f} ± {s:.3f}" for m, s in zip(table["mean"], table["sem"], strict=True)]
    )
    pivot = table.pivot(index=rows, columns=columns, values="cell")
    pivot = pivot.reindex(index=list(dict.fromkeys(table[rows])))
    header = [rows, *pivot.columns]
    lines = ["| " + " | ".join(md_cell(h) for h in header) + " |", "|" + "---|" * len(header)]
    for index, values in pivot.iterrows():
        cells = [index, *[v if isinstance(v, str) else "" for v in values]]
        lines.append("| " + " | ".join(md_cell(c) for c in cells) + " |")
    return lines

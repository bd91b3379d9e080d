"""Learning-curve figures: ``learning_curves_<suite>_N<n>_k<k>.png``, one per (suite, N, k) of a
results table whose cells recorded curves (``curves/<config_hash>.csv``, see ``curves``).

Per method (or ablation) a block of panels, only the metrics that method logs: its accuracies in one
panel (the training mini-batch, the whole training split and the held-out split, where a held-out
split was scored), the held-out log-likelihood, then each loss term, then its penalty weights. Each
run is a thin line, the median over runs a bold one. The x axis counts policy updates: an earlier
phase (ICIL's energy model) lies below 0, shaded and labelled. A metric logged at a single chunk (the
energy model trains for one) is given as numbers beside the panels. A panel's y-limits cover the runs
but their outliers (``plotting.robust_limits``), so one diverged run does not set the scale: the
points off the scale are drawn at its edge as triangles and counted in the panel's title; a panel
whose values span more than ``LOG_DECADES`` decades has a log scale.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.ticker import FuncFormatter, MaxNLocator

from icil.experiments.report.curves import policy_steps, read_curves
from icil.experiments.report.plotting import (
    display_name,
    method_order,
    padded,
    robust_limits,
    save_figure,
    series_style,
)
from icil.io import check_name, resolve_inside

CELL_COLUMNS = ("suite", "method", "n_traj", "n_spurious", "ablation")
NOT_METRICS = frozenset(
    {"config_id", "selected", "phase", "step", "run", "seed", "updates", "series", "run_id", *CELL_COLUMNS}
)
ACCURACIES = {
    "accuracy": ("training batch", "C0"),
    "train_accuracy": ("training split", "C2"),
    "heldout_accuracy": ("held-out split", "C3"),
}
"""The policy's accuracies, drawn in one panel: each chunk's mini-batches, and at each chunk's end the
whole training split and the held-out split (``curves.SCORE_NAMES``)."""
HELDOUT_SCORE = "val_loglik"
WEIGHT = re.compile(r"(^|_)weights?(_|$)")
"""Penalty weights and their schedules (irm_weight, vrex_weight, groupdro_weight_0, ...)."""
PHASE_LABELS = {"energy": "energy model"}
LOG_DECADES = 2.0
MAX_COLUMNS = 7
PANEL_SIZE = (2.7, 2.05)
LEFT, TOP, BOTTOM = 0.6, 0.5, 0.45
"""Margins in inches: tick labels on the left, the title above, the x labels below."""
RUN_LINE = {"linewidth": 0.6, "alpha": 0.35}
MEDIAN_LINE = {"linewidth": 2.0}


@dataclass(frozen=True)
class Panel:
    """One panel of a method's block: ``metrics`` drawn together under ``title``; a ``text`` panel
    lists single-chunk metrics as numbers."""

    title: str
    metrics: tuple[str, ...]
    text: bool = False


def learning_curves(frame: pd.DataFrame, folder: Path) -> pd.DataFrame | None:
    """The curves of the table's ok cells (each run's evaluated config), with ``updates`` (counted
    from the start of the policy phase: ``curves.policy_steps``) and the cell's suite, method, N, k
    and ablation; None where no cell recorded curves (an older table)."""
    ok = frame[frame["status"] == "ok"].drop_duplicates("config_hash")
    parts = []
    for row in ok.to_dict("records"):
        curves = read_curves(folder, str(row["config_hash"]))
        if curves is None or curves.empty:
            continue
        curves = curves.assign(updates=policy_steps(curves), **{c: row[c] for c in CELL_COLUMNS})
        parts.append(curves[curves["selected"].astype(bool)])
    return pd.concat(parts, ignore_index=True) if parts else None


def draw_learning_curves(frame: pd.DataFrame, out_dir: Path, root: Path | None = None) -> list[Path]:
    """One learning-curve figure per (suite, N, k) of ``frame`` from ``out_dir/curves``, written
    inside ``root`` (default ``out_dir``); none (an empty list) where no cell recorded curves."""
    out_dir = Path(out_dir)
    root = out_dir if root is None else Path(root)
    inside = out_dir.absolute().relative_to(root.absolute())
    curves = learning_curves(frame, out_dir)
    if curves is None:
        return []
    written = []
    for (suite, n_traj, n_spurious), part in curves.groupby(["suite", "n_traj", "n_spurious"], sort=True):
        name = check_name(f"learning_curves_{suite}_N{n_traj}_k{n_spurious}.png", "figure file")
        path = resolve_inside(root, inside, name)
        figure = curve_figure(part, f"{suite}, N={n_traj}, k={n_spurious}")
        save_figure(figure, path, dpi=100, bbox=None)  # laid out by hand: one draw
        written.append(path)
    return written


def with_series(curves: pd.DataFrame) -> pd.DataFrame:
    """``curves`` with ``series`` (the method, or an ICIL ablation's name) and ``run_id`` (one per
    trained run: a searched cell's runs may come from different configs)."""
    ablation = curves["ablation"] if "ablation" in curves else pd.Series("full", index=curves.index)
    series = np.where(ablation == "full", curves["method"], ablation)
    config = curves["config_id"] if "config_id" in curves else pd.Series(-1, index=curves.index)
    run_id = config.astype(str) + ":" + curves["run"].astype(str)
    return curves.assign(series=series, run_id=run_id)


def method_panels(part: pd.DataFrame) -> list[Panel]:
    """The panels of one method's block, from the metrics its curves hold."""
    logged = [c for c in part.columns if c not in NOT_METRICS and np.isfinite(part[c]).any()]
    single = [m for m in logged if part.loc[np.isfinite(part[m]), "updates"].nunique() == 1]
    curves = [m for m in logged if m not in single]
    panels = []
    accuracies = tuple(m for m in ACCURACIES if m in curves)
    if accuracies:
        panels.append(Panel("accuracy", accuracies))
    if HELDOUT_SCORE in curves:
        panels.append(Panel("held-out log π(a|x)", (HELDOUT_SCORE,)))
    weights = tuple(sorted(m for m in curves if WEIGHT.search(m)))
    terms = [m for m in curves if m not in ACCURACIES and m != HELDOUT_SCORE and m not in weights]
    panels += [Panel(m, (m,)) for m in sorted(terms, key=lambda m: (m != "loss", m))]
    if weights:
        panels.append(Panel("penalty weight" if len(weights) == 1 else "penalty weights", weights))
    if single:
        panels.append(Panel("logged once", tuple(single), text=True))
    return panels


def curve_figure(curves: pd.DataFrame, title: str) -> plt.Figure:
    """The learning-curve figure of one (suite, N, k): a block of panels per method (see the module's
    docstring); an axis's ``get_title()`` is ``"<METHOD> · <panel title>"``."""
    curves = with_series(curves)
    by_series = dict(list(curves.groupby("series", sort=False)))
    methods = set(curves["method"])
    blocks = [(key, by_series[key], method_panels(by_series[key])) for key in method_order(curves["series"])]
    columns = min(MAX_COLUMNS, max(len(panels) for _, _, panels in blocks))
    rows = [math.ceil(len(panels) / columns) for _, _, panels in blocks]
    width, height = PANEL_SIZE
    total = sum(rows)
    size = (width * columns, height * total + TOP + BOTTOM)
    figure = plt.figure(figsize=size)
    grid = figure.add_gridspec(
        total,
        columns,
        left=LEFT / size[0],
        right=1 - 0.1 / size[0],
        bottom=BOTTOM / size[1],
        top=1 - TOP / size[1],
        hspace=0.9,
        wspace=0.35,
    )
    first_row = 0
    for index, ((key, part, panels), n_rows) in enumerate(zip(blocks, rows, strict=True)):
        colour = series_style(key, index)["color"]
        name = display_name(key) if key in methods else key  # an ablation by its own name
        spans = earlier_phases(part)
        for slot, panel in enumerate(panels):
            axis = figure.add_subplot(grid[first_row + slot // columns, slot % columns])
            if panel.text:
                heading = _draw_numbers(axis, part, panel, spans)
            else:
                heading = _draw_panel(axis, part, panel, colour, spans)
            axis.set_title(f"{name} · {heading}", fontsize=8, loc="left")
        first_row += n_rows
    figure.suptitle(
        f"Learning curves, {title}: a thin line per run, the median bold; x: policy updates"
        + ("; grey, below 0: an earlier phase (ICIL's energy model)" if _any_earlier(blocks) else ""),
        fontsize=10,
        y=1 - 0.15 / size[1],
    )
    return figure


def _any_earlier(blocks: Sequence[tuple[str, pd.DataFrame, list[Panel]]]) -> bool:
    return any(earlier_phases(part) for _, part, _ in blocks)


def earlier_phases(part: pd.DataFrame) -> list[tuple[str, float, float]]:
    """(phase, start, end) of each phase before the policy's on the ``updates`` axis (below 0), the
    longest any config trained it."""
    last = part.groupby("config_id", sort=False)["phase"].last() if "config_id" in part else None
    policy = set(last) if last is not None else {part["phase"].iloc[-1]}
    earlier = part[~part["phase"].isin(policy)]
    if earlier.empty:
        return []
    lengths = (
        earlier.groupby(["config_id", "phase"], sort=False)["step"].max().groupby("phase", sort=False).max()
    )
    spans, end = [], 0.0
    for phase, length in reversed(list(lengths.items())):
        spans.append((str(phase), end - float(length), end))
        end -= float(length)
    return spans[::-1]


def run_matrix(part: pd.DataFrame, metric: str) -> pd.DataFrame:
    """``metric`` as (updates, runs): a row per logged step, a column per run, NaN where a run has no
    value (a config that trained for fewer steps)."""
    rows = part[np.isfinite(part[metric])]
    return rows.pivot_table(index="updates", columns="run_id", values=metric, aggfunc="first", sort=True)


def _draw_panel(
    axis: plt.Axes, part: pd.DataFrame, panel: Panel, colour: str, spans: list[tuple[str, float, float]]
) -> str:
    """``panel``'s metrics against policy updates, the earlier phases shaded; its title."""
    matrices = {metric: run_matrix(part, metric) for metric in panel.metrics}
    log, (low, high) = panel_scale(list(matrices.values()))
    off = 0
    several = len(panel.metrics) > 1
    for index, (metric, matrix) in enumerate(matrices.items()):
        label, metric_colour = ACCURACIES.get(metric, (metric, f"C{index}")) if several else (metric, colour)
        off += _draw_runs(axis, matrix, metric_colour, (low, high), label if several else None)
    for phase, start, end in spans:
        axis.axvspan(start, end, color="0.85", zorder=0, linewidth=0)
        axis.text(
            (start + end) / 2,
            0.5,
            PHASE_LABELS.get(phase, f"{phase} phase"),
            transform=axis.get_xaxis_transform(),
            rotation=90,
            ha="center",
            va="center",
            fontsize=6,
            color="0.35",
        )
    if log:
        axis.set_yscale("log")
    axis.set_ylim(low, high)
    left = min([0.0, *[start for _, start, _ in spans]])
    axis.set_xlim(left=left)
    runs = max(matrix.shape[1] for matrix in matrices.values())
    axis.tick_params(labelsize=6.5)
    axis.xaxis.set_major_locator(MaxNLocator(5, steps=[1, 2, 5, 10]))
    axis.xaxis.set_major_formatter(FuncFormatter(_thousands))
    axis.set_xlabel("policy updates", fontsize=6.5)
    if several:
        axis.legend(fontsize=6, loc="best", handlelength=1.2, framealpha=0.7)
    return panel.title + (f"\n{off} of {runs} runs off the scale ▲▼" if off else "")


def _thousands(value: float, _position: int) -> str:
    return f"{value / 1000:g}k" if value else "0"


def panel_scale(matrices: Sequence[pd.DataFrame]) -> tuple[bool, tuple[float, float]]:
    """(log scale?, padded y-limits) of a panel's metrics: log where every value is positive and the
    robust range (``robust_limits``, taken on log10 values) spans more than ``LOG_DECADES`` decades."""
    values = [matrix.to_numpy(dtype=float) for matrix in matrices]
    positive = all((v[np.isfinite(v)] > 0).all() for v in values)
    if positive:
        logs = [robust_limits(np.log10(v)) for v in values]
        low, high = min(lo for lo, _ in logs), max(hi for _, hi in logs)
        if high - low > LOG_DECADES:
            low, high = padded(low, high)
            return True, (10**low, 10**high)
    limits = [robust_limits(v) for v in values]
    return False, padded(min(lo for lo, _ in limits), max(hi for _, hi in limits))


def _draw_runs(
    axis: plt.Axes, matrix: pd.DataFrame, colour: str, limits: tuple[float, float], label: str | None
) -> int:
    """Each run thin (clipped to ``limits``, the clipped points as triangles on the edge), the
    median over runs bold where at least half the runs have a value; the number of runs clipped."""
    low, high = limits
    x = matrix.index.to_numpy(dtype=float)
    values = matrix.to_numpy(dtype=float)
    clipped = 0
    for run in values.T:
        seen = np.isfinite(run)
        axis.plot(x[seen], np.clip(run[seen], low, high), color=colour, **RUN_LINE)
        above, below = seen & (run > high), seen & (run < low)
        if above.any() or below.any():
            clipped += 1
            axis.plot(x[above], np.full(above.sum(), high), "^", color=colour, markersize=4, clip_on=False)
            axis.plot(x[below], np.full(below.sum(), low), "v", color=colour, markersize=4, clip_on=False)
    counts = np.isfinite(values).sum(axis=1)
    enough = counts >= max(1, math.ceil(values.shape[1] / 2))
    median = np.nanmedian(np.where(enough[:, None], values, 0.0), axis=1)
    marker = "o" if enough.sum() <= 3 else None  # a phase of one or two chunks is a dot
    axis.plot(
        x[enough], median[enough], color=colour, marker=marker, markersize=3, label=label, **MEDIAN_LINE
    )
    return clipped


def _draw_numbers(
    axis: plt.Axes, part: pd.DataFrame, panel: Panel, spans: list[tuple[str, float, float]]
) -> str:
    """The single-chunk metrics as text, grouped by phase: median over runs and [min, max]; the
    panel's title."""
    lengths = {phase: end - start for phase, start, end in spans}
    lines = []
    for phase, rows in part.groupby("phase", sort=False):
        metrics = [m for m in panel.metrics if np.isfinite(rows[m]).any()]
        if not metrics:
            continue
        length = f", {lengths[phase]:.0f} updates" if phase in lengths else ""
        lines.append(f"{phase} phase{length}:")
        for metric in metrics:
            values = rows[metric][np.isfinite(rows[metric])]
            lines.append(f"  {metric} {values.median():.3g} [{values.min():.3g}, {values.max():.3g}]")
    runs = part["run_id"].nunique()
    axis.text(
        0.0,
        1.0,
        "\n".join(lines),
        transform=axis.transAxes,
        va="top",
        ha="left",
        fontsize=6.5,
        family="monospace",
    )
    axis.axis("off")
    return f"{panel.title}: median [min, max] of {runs} runs"

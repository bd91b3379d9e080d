"""What every figure of a report shares: method names as printed, a colour per method, what a
control-suite figure compares (``Layout``), robust axis limits and writing a PNG."""

from __future__ import annotations

from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from icil.io import atomic_write

DISPLAY = {
    "valuedice": "VDICE",
    "valuedice-irm": "VDICE-IRM",
    "bc-vrex": "BC-VREx",
    "bc-groupdro": "BC-GroupDRO",
    "bc-coral": "BC-CORAL",
    "clinician": "Clinicians (ceiling)",
    "covariates-only": "Covariates only (reference)",
    "spurious-only": "Spurious only (reference)",
    "causal-only": "Causal only (reference)",
}
REFERENCES = frozenset({"causal-only", "spurious-only", "covariates-only", "clinician"})
"""Reference rows (a column subset, the clinicians): tabled and drawn, never a baseline to beat."""
COLOURS = {
    "bc": "C0",
    "rcal": "C2",
    "edm": "C4",
    "valuedice": "C6",
    "bc-vrex": "C8",
    "bc-groupdro": "C9",
    "bc-coral": "C5",
    "causal-only": "C1",
    "spurious-only": "C3",
}
"""A method and its IRM variant share a colour; no two methods of the registry share one."""
TASK_LABELS = {"n_traj": "N", "n_spurious": "k"}
TASK_AXES = {
    "n_traj": "trajectories per training environment",
    "n_spurious": "number of spurious variables k",
}


def display_name(method: str) -> str:
    """A method's name as the figures and tables print it."""
    return DISPLAY.get(method, method.upper())


def method_order(methods: pd.Series) -> list[str]:
    """Registry order (the paper's), then anything else in order of appearance."""
    from icil.methods import METHODS

    present = list(dict.fromkeys(methods))
    return [m for m in METHODS if m in present] + [m for m in present if m not in METHODS]


def in_method_order(table: pd.DataFrame) -> pd.DataFrame:
    """``table``'s rows sorted by method in registry order (stable within a method)."""
    order = {method: i for i, method in enumerate(method_order(table["method"]))}
    return table.sort_values("method", key=lambda m: m.map(order), kind="stable")


def env_order(envs: pd.Series) -> list[str]:
    """The test environment first, then the other test laws, then the training environments."""
    return sorted(set(envs), key=lambda e: (0 if e == "test" else 1 if e.startswith("test") else 2, e))


def series_style(name: str, index: int) -> dict:
    """A method and its IRM variant share a colour (the variant dashed); full ICIL stands out;
    a reference row is dashed too (its colour is its own). ``index`` picks a colour for a name
    without one."""
    if name in ("icil", "full"):
        return {"color": "black", "linewidth": 2.4, "zorder": 5}
    base = name.removesuffix("-irm")
    colour = COLOURS.get(base, f"C{index % 10}")
    dashed = name.endswith("-irm") or name in REFERENCES
    return {"color": colour, "linestyle": "--" if dashed else "-", "linewidth": 1.4}


@dataclass(frozen=True)
class Layout:
    """What a control-suite figure compares: ``series`` (method or ablation) over ``task`` (N or k),
    and ``focus``, the series whose probability of improvement over the others is given."""

    series: str = "method"
    task: str = "n_traj"
    focus: str = "icil"

    @property
    def task_label(self) -> str:
        return TASK_LABELS.get(self.task, self.task)

    @property
    def task_axis(self) -> str:
        return TASK_AXES.get(self.task, self.task)

    def label(self, name: str) -> str:
        return display_name(name) if self.series == "method" else name


FENCE = 3.0
"""Tukey's far-out fence: a value more than 3 interquartile ranges beyond the runs' quartiles at
the same step is an outlier."""
MIN_RUNS_FOR_FENCE = 4
"""Fewer runs at a step tell no outlier from the spread (the fences then hold every value anyway)."""
OUTLIER_REACH = 0.5
"""Outliers are left off the scale only where they reach beyond the fences by more than this share
of the fenced range: a scale is not cut for a run a little above the others."""


def robust_limits(values: np.ndarray) -> tuple[float, float]:
    """(low, high) covering every run at every step but far outliers. ``values``: (steps, runs),
    NaN where a run has no value at a step. At each step with at least ``MIN_RUNS_FOR_FENCE`` runs,
    a value beyond the runs' quartiles by more than ``FENCE`` interquartile ranges is an outlier (a
    diverged run, a spike); where the outliers reach beyond the widest of the steps' fences by more
    than ``OUTLIER_REACH`` of the fenced range, that side of the limits is the fence, so one diverged
    run does not set the scale. No finite value: (nan, nan)."""
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return float("nan"), float("nan")
    low, high = float(finite.min()), float(finite.max())
    counts = np.isfinite(values).sum(axis=1)
    fenced = values[counts >= MIN_RUNS_FOR_FENCE]
    if fenced.size == 0:
        return low, high
    q25, q75 = np.nanquantile(fenced, [0.25, 0.75], axis=1)
    spread = q75 - q25
    below, above = float(np.min(q25 - FENCE * spread)), float(np.max(q75 + FENCE * spread))
    loose = values[(counts > 0) & (counts < MIN_RUNS_FOR_FENCE)]  # too few runs to fence: all kept
    if loose.size:
        below, above = min(below, float(np.nanmin(loose))), max(above, float(np.nanmax(loose)))
    inner_low, inner_high = max(low, below), min(high, above)
    reach = OUTLIER_REACH * (inner_high - inner_low)
    return (
        inner_low if inner_low - low > reach else low,
        inner_high if high - inner_high > reach else high,
    )


def padded(low: float, high: float, fraction: float = 0.06) -> tuple[float, float]:
    """``[low, high]`` widened by ``fraction`` of its span each side (a flat line gets a span)."""
    span = high - low
    if not span > 0:
        span = max(abs(high), 1.0) * 0.2
    return low - fraction * span, high + fraction * span


def save_figure(figure: plt.Figure, path: Path, dpi: int = 130, bbox: str | None = "tight") -> None:
    """``figure`` as a PNG at ``path`` (atomically), then closed; ``bbox="tight"`` crops it to
    what is drawn (a legend outside the axes included)."""
    buffer = BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi, bbox_inches=bbox)
    plt.close(figure)
    atomic_write(path, buffer.getvalue())


def save_tight_layout(figure: plt.Figure, path: Path) -> None:
    """``figure`` laid out by matplotlib's ``tight_layout``, then written as ``save_figure`` writes it
    (not cropped)."""
    figure.tight_layout()
    save_figure(figure, path, bbox=None)

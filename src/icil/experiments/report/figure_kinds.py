"""Which figure an experiment draws: its kind (``figure3-selected`` draws figure 3's), the figure's
file name and what its series and tasks are (``LAYOUTS``)."""

from __future__ import annotations

from icil.experiments.report.plotting import Layout

FIGURE_NAMES = {
    "figure3": "figure3",
    "ablations": "figure5",
    "train-test": "figure6",
    "noise": "figure7",
    "table2": "table2",
}
SELECTED_SUFFIX = "-selected"
LAYOUTS = {"ablations": Layout(series="ablation", focus="full"), "noise": Layout(task="n_spurious")}


def figure_kind(experiment: str) -> str:
    """Which figure an experiment draws: ``figure3-selected`` draws figure 3's, and every
    ``table2-*`` (paper reading, 25 actions, calibration) table 2's."""
    if experiment.startswith("table2-"):
        return "table2"
    return experiment.removesuffix(SELECTED_SUFFIX)

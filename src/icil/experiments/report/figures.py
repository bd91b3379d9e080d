"""The paper's figures and a Markdown report, drawn from a ``results.csv`` alone.

figure3: normalized return against N per method, a panel per evaluation environment, with the IQM
and its 95% stratified-bootstrap interval and the mean ± standard error over runs
(``return_figures``); figure5 (ablations): the same for ICIL with loss terms removed; figure6
(train-test): ICIL and BC in a training and the test environment; figure7 (noise): normalized
return against the number of spurious variables k, as figure 3.

A table with model-selection rows (``selection`` train-val or oracle) gets one figure and section
per selection; the paper-default rows of ``<experiment>`` are drawn beside ``<experiment>-selected``
when both tables are under the folder reported.

Learning curves (from the table's ``curves/``, where its cells recorded them):
``learning_curves_<suite>_N<n>_k<k>.png``, per method the metrics it logs against policy updates
(``curve_figures``).

Each figure family's section is written by its own module: figures 3, 5, 6 and 7 by
``control_report``, their rliable statistics by ``statistics_report``, table 2 by ``table2_report``.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from pathlib import Path

import pandas as pd

from icil.errors import IcilError
from icil.experiments.report.control_report import control_section
from icil.experiments.report.curve_figures import draw_learning_curves
from icil.experiments.report.figure_kinds import FIGURE_NAMES, SELECTED_SUFFIX, figure_kind
from icil.experiments.report.plotting import in_method_order
from icil.experiments.report.report_tables import md_cell
from icil.experiments.report.statistics_report import statistics_section
from icil.experiments.report.table2_report import draw_table2
from icil.experiments.results.results_table import read_results
from icil.experiments.spec.search_space import LABELS
from icil.io import atomic_write, check_name, resolve_inside

SELECTION_TITLES = {
    "paper": "",
    "train-val": " (selected by train-domain validation)",
    "oracle": " (test-env oracle, upper bound)",
}


def load_results(path: Path) -> pd.DataFrame:
    """A results table with at least one row (checked: its suite and experiment name files)."""
    path = Path(path)
    if not path.is_file():
        raise IcilError(f"{path}: results table not found")
    frame = read_results(path)
    if frame.empty:
        raise IcilError(f"{path}: the table holds no rows; nothing to report")
    return frame


def draw(
    frame: pd.DataFrame,
    out_dir: Path,
    root: Path | None = None,
    beside: pd.DataFrame | None = None,
    curve_figures: Sequence[Path] = (),
) -> list[Path]:
    """Draw the figure of each experiment in ``frame`` and write ``report.md``; returns the files.

    Every file is written inside ``root`` (default ``out_dir``): the names come from the table.
    ``beside`` (paper-default rows from another table) is drawn with ``frame`` but not counted in
    its failed cells or timings; ``curve_figures`` (learning curves already drawn) are listed.
    """
    out_dir = Path(out_dir)
    root = out_dir if root is None else Path(root)
    inside = out_dir.absolute().relative_to(Path(root).absolute())
    written = []
    sections = []
    drawn = frame if beside is None else pd.concat([beside, frame], ignore_index=True)
    for (experiment, suite), part in drawn.groupby(["experiment", "suite"], sort=False):
        figure_name = FIGURE_NAMES.get(experiment, experiment)
        for selection in [label for label in LABELS if label in set(part["selection"])]:
            suffix = "" if selection == "paper" else f"_{selection}"
            name = check_name(f"{figure_name}_{suite}{suffix}.png", "figure file")
            path = resolve_inside(root, inside, name)
            rows = part[part["selection"] == selection]
            sections.append(
                _draw_one(figure_kind(experiment), suite, rows, path, SELECTION_TITLES[selection])
            )
            written.append(path)
            place = partial(_figure_path, root, inside, suffix)
            section, figures = statistics_section(
                figure_kind(experiment), suite, rows, SELECTION_TITLES[selection], place
            )
            sections += [section] if section else []
            written += figures
    failed = frame[frame["status"] == "failed"]
    report = ["# Results", ""]
    if any(figure_kind(e) != "table2" for e in set(frame["experiment"])):
        report += ["Normalized return: 1 = expert, 0 = random policy; mean ± standard error over runs.", ""]
    report += sections
    if curve_figures:
        report += [
            "## Learning curves",
            "",
            "Per method the metrics it logs against policy updates, a thin line per run and the median bold "
            "(a searched cell: each run's selected config).",
            "",
            *[f"- [{md_cell(path.name)}]({path.name})" for path in curve_figures],
            "",
        ]
    if not failed.empty:
        report += [
            "## Failed cells",
            "",
            "| suite | method | N | k | ablation | error |",
            "|---|---|---|---|---|---|",
        ]
        for row in failed.to_dict("records"):
            cells = [row[c] for c in ("suite", "method", "n_traj", "n_spurious", "ablation")]
            report.append("| " + " | ".join(md_cell(c) for c in [*cells, str(row["error"])[:200]]) + " |")
        report.append("")
    timing = frame[frame["status"] == "ok"].drop_duplicates(
        ["experiment", "suite", "method", "n_traj", "n_spurious", "ablation"]
    )
    if "train_s" in timing and not timing.empty:
        report += [
            "## Where the time went",
            "",
            "| method | cells | training s | evaluation s |",
            "|---|---|---|---|",
        ]
        for method, part in in_method_order(timing).groupby("method", sort=False):
            report.append(
                f"| {md_cell(method)} | {len(part)} | {part['train_s'].sum():.0f} | {part['eval_s'].sum():.0f} |"
            )
        report += [
            "",
            f"Total: training {timing['train_s'].sum():.0f} s, evaluation {timing['eval_s'].sum():.0f} s.",
            "",
        ]
    report_path = resolve_inside(root, inside, "report.md")
    atomic_write(report_path, "\n".join(report).encode())
    return [*written, report_path]


def _draw_one(experiment: str, suite: str, frame: pd.DataFrame, path: Path, title: str = "") -> str:
    """One figure and its report section; ``title`` names the selection (empty: paper defaults)."""
    if experiment == "table2":
        return draw_table2(suite, frame, path)
    return control_section(experiment, suite, frame, path, title)


def report_directory(directory: Path) -> list[Path]:
    """Redraw every figure and report under ``directory`` from its ``results.csv`` files."""
    directory = Path(directory)
    tables = sorted(directory.rglob("results.csv"))
    if not tables:
        raise IcilError(f"{directory}: no results.csv found")
    written = []
    for table in tables:
        frame = load_results(table)
        curves = draw_learning_curves(frame, table.parent, root=directory)
        beside = _paper_rows_beside(frame, table, directory)
        written += [*curves, *draw(frame, table.parent, root=directory, beside=beside, curve_figures=curves)]
    return written


def _figure_path(root: Path, inside: Path, suffix: str, stem: str) -> Path:
    return resolve_inside(root, inside, check_name(f"{stem}{suffix}.png", "figure file"))


def _paper_rows_beside(frame: pd.DataFrame, table: Path, root: Path) -> pd.DataFrame | None:
    """For a table of ``<experiment>-selected`` alone, the ok paper-default rows of the same suites
    from ``<experiment>``'s table in the same results root (renamed, to be drawn with it), if any."""
    names = set(frame["experiment"])
    if (
        len(names) != 1
        or "paper" in set(frame["selection"])
        or not next(iter(names)).endswith(SELECTED_SUFFIX)
    ):
        return None
    (name,) = names
    suite_folder = table.parent
    sibling = suite_folder.parent.parent / figure_kind(name) / suite_folder.name / "results.csv"
    if not sibling.is_file() or not sibling.resolve().is_relative_to(Path(root).resolve()):
        return None
    paper = read_results(sibling)
    keep = (
        (paper["selection"] == "paper") & (paper["status"] == "ok") & paper["suite"].isin(set(frame["suite"]))
    )
    return paper[keep].assign(experiment=name) if keep.any() else None

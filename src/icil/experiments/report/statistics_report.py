"""The rliable section of a control-suite figure in a report: per evaluation environment the IQM of
the normalized return with 95% stratified-bootstrap intervals, the focus's probability of
improvement over each other series with a verdict per comparison, and in a test environment the
figures of ``statistics_figures``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pandas as pd

from icil.experiments.report import statistics
from icil.experiments.report.figure_kinds import FIGURE_NAMES, LAYOUTS
from icil.experiments.report.plotting import REFERENCES, Layout, env_order
from icil.experiments.report.report_tables import md_cell
from icil.experiments.report.score_intervals import ALL, TaskScores, improvement, iqm_intervals, task_scores
from icil.experiments.report.statistics_figures import draw_iqm, draw_profile

SIDES = {1: "the interval lies above 0.5: {f} better", -1: "the interval lies below 0.5: {f} worse"}


SIDES_PER_TASK = {1: "better", -1: "worse", 0: "not distinguishable"}


def statistics_section(
    kind: str, suite: str, rows: pd.DataFrame, title: str, place: Callable[[str], Path]
) -> tuple[str, list[Path]]:
    """The rliable section of a control-suite figure (``kind`` as ``figure_kind`` names it) and the
    figures it wrote: per evaluation environment, the IQM of the normalized return with 95%
    stratified-bootstrap intervals, ICIL's probability of improvement over each other method and,
    in a test environment, a performance profile and an IQM figure (at ``place(stem)``). Nothing
    for table 2 or rows without a normalized return. A failed cell's row (no environment, no
    return) is left out."""
    rows = rows[rows["status"] == "ok"]
    if kind == "table2" or not pd.to_numeric(rows["normalized_return"], errors="coerce").notna().any():
        return "", []
    layout = LAYOUTS.get(kind, Layout())
    number = FIGURE_NAMES.get(kind, kind).replace("figure", "Figure ")
    lines = [
        f"## {number}: {suite}{title}, IQM and probability of improvement",
        "",
        _statistics_intro(layout),
        "",
    ]
    written = []
    for env in env_order(rows["env"]):
        scores = task_scores(rows[rows["env"] == env], layout)
        if scores:
            env_lines, figures = _env_statistics(env, scores, layout, (suite, title), place)
            lines += env_lines
            written += figures
    return "\n".join(lines), written


def _statistics_intro(layout: Layout) -> str:
    t = layout.task_label
    return (
        "Following rliable (Agarwal et al., NeurIPS 2021). IQM: the interquartile mean of the normalized "
        "return, the mean of the middle 50% of runs (scipy's trim_mean: a quarter of the runs, rounded down, "
        f"cut from each end). [lo, hi]: the 95% percentile interval of a stratified bootstrap "
        f"({statistics.REPS} resamples, seed {statistics.SEED}), runs drawn with replacement within each {t}. "
        f"Column 'all {t}': the runs of every {t} together, each {t} a task (stratum); the other columns: "
        f"the runs at that {t}."
    )


def _env_statistics(
    env: str, scores: TaskScores, layout: Layout, named: tuple[str, str], place: Callable[[str], Path]
) -> tuple[list[str], list[Path]]:
    """One environment's IQM table and comparisons; in a test environment, its two figures.
    ``named``: the suite and the selection's title."""
    tasks = sorted({task for by_task in scores.values() for task in by_task})
    intervals = {name: iqm_intervals(by_task) for name, by_task in scores.items()}
    lines = [
        f"### {env}",
        "",
        f"IQM [95% interval] of the normalized return in {env}:",
        "",
        *_interval_table(intervals, tasks, layout, digits=3),
        "",
        *_improvement_lines(scores, tasks, layout, intervals),
    ]
    if not env.startswith("test"):
        return lines, []
    suite, title = named
    caption = f"{suite}{title}"
    figures = [
        draw_profile(
            scores, layout, f"Performance profile, {caption}, {env}", place(f"profile_{suite}_{env}")
        ),
        draw_iqm(intervals, tasks, layout, f"IQM, {caption}, {env}", place(f"iqm_{suite}_{env}")),
    ]
    lines += [
        f"Performance profile (the fraction of runs with a normalized return above τ, every {layout.task_label} "
        "a task, 95% bootstrap bands) and IQM against "
        f"{layout.task_label}: "
        + ", ".join(f"[{md_cell(path.name)}]({path.name})" for path in figures)
        + ".",
        "",
    ]
    return lines, figures


def _interval_cell(interval: statistics.Interval, digits: int) -> str:
    return f"{interval.point:.{digits}f} [{interval.low:.{digits}f}, {interval.high:.{digits}f}]"


def _interval_table(
    intervals: dict[str, dict[object, statistics.Interval]], tasks: list, layout: Layout, digits: int
) -> list[str]:
    head = [layout.series, *tasks, f"all {layout.task_label}"]
    lines = ["| " + " | ".join(md_cell(h) for h in head) + " |", "|" + "---|" * len(head)]
    for name, by_task in intervals.items():
        cells = [_interval_cell(by_task[key], digits) if key in by_task else "" for key in [*tasks, ALL]]
        lines.append("| " + " | ".join([md_cell(layout.label(name)), *cells]) + " |")
    return lines


def _improvement_lines(
    scores: TaskScores, tasks: list, layout: Layout, intervals: dict[str, dict[object, statistics.Interval]]
) -> list[str]:
    """The focus's probability of improvement over each other series (reference rows left out),
    its table and a sentence per comparison; nothing where the focus or the others are missing."""
    focus, t = layout.focus, layout.task_label
    if focus not in scores:
        return []
    others = [name for name in scores if name != focus and name not in REFERENCES]
    poi = {name: improvement(scores[focus], scores[name], tasks) for name in others}
    poi = {name: by_task for name, by_task in poi.items() if by_task}
    if not poi:
        return []
    f = layout.label(focus)
    best = max(poi, key=lambda name: intervals[name][ALL].point)
    intro = (
        f"Probability of improvement P({f} > {layout.series}) [95% interval]: the chance that a run of {f} "
        f"scores above a run of the {layout.series} at the same {t} (ties count half), averaged over {t} in "
        f"'all {t}'; the runs of each resampled independently within each {t}. "
        f"Best {'baseline' if layout.series == 'method' else layout.series} by IQM over all {t}: "
        f"{layout.label(best)}."
    )
    lines = [intro, "", *_interval_table(poi, tasks, layout, digits=2), ""]
    return [*lines, *[_verdict(layout, name, by_task) for name, by_task in poi.items()], ""]


def _verdict(layout: Layout, other: str, poi: dict[object, statistics.Interval]) -> str:
    """Whether the intervals support a difference: over every task, and at which tasks."""
    f, o, t = layout.label(layout.focus), layout.label(other), layout.task_label
    overall = poi[ALL]
    side = SIDES.get(overall.side_of(0.5), "the interval holds 0.5: not distinguishable").format(f=f)
    per_task: dict[str, list[str]] = {}
    for task, interval in poi.items():
        if task != ALL:
            per_task.setdefault(SIDES_PER_TASK[interval.side_of(0.5)], []).append(str(task))
    at = "; ".join(
        f"{word} at {t} = {', '.join(per_task[word])}" for word in SIDES_PER_TASK.values() if word in per_task
    )
    return f"- {f} vs {o}: P({f} > {o}) = {_interval_cell(overall, 2)} over all {t}, {side}; per {t}: {at}."

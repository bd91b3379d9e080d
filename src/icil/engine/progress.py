"""Progress display, in one place for the library and the command line: a rich progress bar for
training chunks and for sweep cells in a terminal, plain log lines otherwise (a log file, CI)."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from icil.data.transitions import Transitions
from icil.engine.checkpoint import TrainingCheckpoint
from icil.engine.training import FitResult, HistoryHook, StateHook, fit
from icil.methods.method import Method

CHUNK_STEPS = 500
LOG_EVERY_S = 30.0  # without a terminal: a line per phase at most this often, and at its end


def _bar_columns(text_field: str) -> tuple:
    """Description, bar, done/total, time left and a text field of the task."""
    return (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        TextColumn(f"{{task.fields[{text_field}]}}"),
    )


def _metrics_text(metrics: dict[str, float]) -> str:
    return " ".join(f"{k}={v:.3g}" for k, v in list(metrics.items())[:4])


def fit_with_progress(
    learner: Method,
    datasets: Sequence[Transitions],
    seeds: Sequence[int],
    console: Console | None = None,
    on_state: StateHook | None = None,
    on_history: HistoryHook | None = None,
    checkpoint: TrainingCheckpoint | None = None,
) -> FitResult:
    """``icil.methods.fit`` with a progress bar per phase and the last chunk's metrics
    (``on_state``, ``on_history`` and ``checkpoint`` are passed on to ``fit``)."""
    console = console or Console()
    with Progress(
        *_bar_columns("metrics"),
        console=console,
        transient=True,
        disable=not console.is_terminal,
    ) as progress:
        tasks: dict[str, Any] = {}
        logged: dict[str, float] = {}

        def on_chunk(phase: str, done: int, total: int, metrics: dict[str, float]) -> None:
            description = f"{learner.name} {phase}"
            if console.is_terminal:
                if phase not in tasks:
                    tasks[phase] = progress.add_task(description, total=total, metrics="")
                progress.update(tasks[phase], completed=done, metrics=_metrics_text(metrics))
            elif done == total or time.monotonic() - logged.get(phase, 0.0) > LOG_EVERY_S:
                logged[phase] = time.monotonic()
                console.print(f"{description}: {done}/{total} {_metrics_text(metrics)}", highlight=False)

        return fit(
            learner,
            datasets,
            seeds,
            chunk_steps=CHUNK_STEPS,
            on_chunk=on_chunk,
            on_state=on_state,
            on_history=on_history,
            checkpoint=checkpoint,
        )


class _CellReporter:
    """The ``on_cell`` hook of ``run_grid``: moves the bar and prints a line per finished cell."""

    def __init__(self, progress: Progress, task: Any) -> None:
        self.progress, self.task = progress, task
        self.cell_seconds: list[float] = []

    def __call__(self, cell: Any, rows: list[dict[str, Any]], done: int, total: int) -> None:
        self.progress.update(self.task, total=total, completed=done, description=cell.label())
        if not rows:
            return
        self.cell_seconds.append(rows[0]["wall_s"])
        left = (total - done) * sum(self.cell_seconds) / len(self.cell_seconds) / 60
        counts = f"[{done}/{total} cells, ~{left:.0f} min left]"
        console = self.progress.console
        if rows[0]["status"] == "failed":
            console.print(
                f"[red]failed[/] {cell.label()}: {rows[0]['error'][:200]} {counts}", highlight=False
            )
            return
        test = [r["normalized_return"] for r in rows if r["env"] == "test"]
        shown = f"test {sum(test) / len(test):.3f}" if test else ""
        console.print(
            f"{escape(cell.label())}: {shown} ({rows[0]['wall_s']:.0f} s) {counts}", highlight=False
        )


@contextlib.contextmanager
def sweep_progress(title: str, console: Console | None = None) -> Iterator[_CellReporter]:
    """A cell bar for a sweep (drawn in a terminal only); yields the ``on_cell`` hook."""
    console = console or Console()
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("cells"),
        TimeElapsedColumn(),
        TextColumn("left"),
        TimeRemainingColumn(),
        console=console,
        disable=not console.is_terminal,
    ) as progress:
        yield _CellReporter(progress, progress.add_task(title, total=None))


@contextlib.contextmanager
def progress_bar(
    title: str, total: int, console: Console | None = None
) -> Iterator[Callable[[int, str], None]]:
    """A bar of ``total`` units in a terminal, a log line every ``LOG_EVERY_S`` otherwise; yields
    ``advance(done, text)``, which sets the units done so far and a status text."""
    console = console or Console()
    with Progress(
        *_bar_columns("status"),
        console=console,
        disable=not console.is_terminal,
    ) as progress:
        task = progress.add_task(title, total=total, status="")
        logged = [time.perf_counter()]

        def advance(done: int, text: str) -> None:
            progress.update(task, completed=done, status=escape(text))
            if not console.is_terminal and time.perf_counter() - logged[0] > LOG_EVERY_S:
                console.print(f"{escape(title)}: {done:,}/{total:,} {escape(text)}", highlight=False)
                logged[0] = time.perf_counter()

        yield advance

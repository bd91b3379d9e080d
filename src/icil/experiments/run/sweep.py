"""A sweep: an experiment's grid run into a results root (``run_grid``), then finished: each
table's figures and ``report.md`` drawn and, for a calibration experiment, the pre-registered
choice of its variant written (``choice.json``, ``rule.md``, ``calibration.md``), which the grids
that use the chosen variant read.

``run_grid`` runs cells only; ``finish_sweep`` is the rest, so that ``icil reproduce``,
``icil.reproduce`` and a Python caller of ``run_grid`` write the same files.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from icil.errors import IcilError
from icil.experiments.report.figures import report_directory
from icil.experiments.run.calibration import CALIBRATION, CHOICE_FILE, read_choice_line, write_calibration
from icil.experiments.run.control_calibration import write_calibration as write_control_calibration
from icil.experiments.run.runner import CellHook, run_grid
from icil.experiments.run.sweep_state import sweep_plan
from icil.experiments.spec.cell import Cell
from icil.experiments.spec.grid import CONTROL_CALIBRATIONS, Grid, experiment_folder
from icil.io import check_output_directory, output_lock, resolve_inside

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class SweepOutputs:
    """The files a finished sweep holds, and the calibration's choice where it made one."""

    tables: tuple[Path, ...]
    """The results tables (``OUT/EXPERIMENT/SUITE/results.csv``)."""
    written: tuple[Path, ...]
    """The figures and reports drawn from them, then the calibration's files."""
    choices: tuple[str, ...]
    """One line per calibration: the chosen variant and why, or why none qualifies."""


def finish_sweep(grid: Grid, out: Path, tables: Sequence[Path]) -> SweepOutputs:
    """Draw the figures and report of every table of ``grid`` (run into ``out``) and, for a
    calibration grid, write its choice of variant.

    Args:
        grid: The grid that was run.
        out: The results root it was run into.
        tables: The tables ``run_grid`` returned.

    Returns:
        The tables, the files written and the calibration's choice lines.
    """
    written: list[Path] = []
    for table in tables:
        written += report_directory(table.parent)
    choices = []
    if grid.experiment == CALIBRATION:  # the pre-registered choice of table 2's variant
        root = resolve_inside(out, *experiment_folder(CALIBRATION))
        written += write_calibration(root)
        choices.append(read_choice_line(root / CHOICE_FILE))
    if grid.experiment in CONTROL_CALIBRATIONS:  # the pre-registered choice of a control suite's variant
        root = resolve_inside(out, *experiment_folder(grid.experiment))
        written += write_control_calibration(root)
        choices.append(read_choice_line(root / CHOICE_FILE).replace("table 2", root.name))
    return SweepOutputs(tuple(tables), tuple(written), tuple(choices))


def check_sweep_options(out: Path, jobs: int | None, backend: str, n_configs: int | None) -> None:
    """Refuse, before the grid is read, options a sweep cannot run with."""
    check_output_directory(out)
    if jobs is not None and jobs < 1:
        raise IcilError(f"--jobs must be at least 1, got {jobs}")
    if backend not in BACKENDS:
        raise IcilError(f"unknown --backend '{backend}'; choose {' or '.join(BACKENDS)}")
    if n_configs is not None and n_configs < 1:
        raise IcilError(f"--n-configs must be at least 1, got {n_configs}")


@dataclass(frozen=True)
class Sweep:
    """A checked grid and how to run it into ``out``: a sweep in steps, for a caller that shows
    what is left to run first (``icil reproduce --plan``)."""

    grid: Grid
    out: Path
    backend: str = "local"
    address: str | None = None
    retry_failed: bool = False
    jobs: int | None = None
    """Cells in flight at once, each in its own process (None: one per core)."""
    wait: bool = False

    def pending(self) -> list[tuple[Cell, float | None]]:
        """The cells not yet in the tables, each with an estimate of its seconds (None: none)."""
        return sweep_plan(self.grid, self.out, self.retry_failed)

    def run_cells(self, on_cell: CellHook | None = None) -> list[Path]:
        """Run the pending cells into their tables (resumable); returns the tables."""
        from icil.runtime.backend import available_cores

        with output_lock(self.out, wait=self.wait):
            return run_grid(
                self.grid,
                self.out,
                backend=self.backend,
                address=self.address,
                retry_failed=self.retry_failed,
                on_cell=on_cell,
                jobs=available_cores() if self.jobs is None else self.jobs,
            )

    def finish(self, tables: Sequence[Path]) -> SweepOutputs:
        """``finish_sweep`` of the tables."""
        return finish_sweep(self.grid, self.out, tables)

    def run(self, on_cell: CellHook | None = None) -> SweepOutputs:
        """``run_cells``, then ``finish``."""
        return self.finish(self.run_cells(on_cell))

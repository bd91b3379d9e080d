"""``icil.reproduce``: one of the paper's experiments run (resumably) into its tables, figures and
reports; ``prepare_sweep`` gives the same sweep in steps."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from icil.runtime.backend import use_all_cores

if TYPE_CHECKING:
    from collections.abc import Sequence

    from icil.experiments.run.runner import CellHook
    from icil.experiments.run.sweep import Sweep, SweepOutputs


def prepare_sweep(
    experiment: str,
    suite: str | Sequence[str] | None = None,
    quick: bool = False,
    out: str | Path = "results",
    *,
    grid_file: str | Path | None = None,
    select: str | None = None,
    n_configs: int | None = None,
    oracle: bool | None = None,
    backend: str = "local",
    address: str | None = None,
    retry_failed: bool = False,
    jobs: int | None = None,
    wait: bool = False,
    **grid_overrides: Any,
) -> Sweep:
    """The sweep of an experiment, its grid read and checked, nothing run yet: ``reproduce`` in
    steps (``pending()``, then ``run()``, or ``run_cells()`` and ``finish()``).

    Args:
        experiment: ``figure3``, ``figure3-selected``, ``ablations``, ``train-test``, ``noise``,
            ``table2-calibration``, ``table2``, ``table2-paper``, ``table2-25``, ``calibration``
            (with a control suite) or ``calibrated``.
        suite: A suite or suites (default: the grid's).
        quick: The grid's reduced version.
        out: The results root: tables go to ``OUT/EXPERIMENT/SUITE/results.csv``; cells already
            there are not run again.
        grid_file: A TOML grid instead of the built-in one.
        select: ``"train-val"`` selects each method's config on held-out training trajectories;
            ``"paper"`` keeps the paper's configs.
        n_configs: Configs searched per method (with ``select``).
        oracle: Also report the test-environment oracle of a selection.
        backend: ``"local"`` (worker processes) or ``"ray"``.
        address: An existing Ray cluster's address.
        retry_failed: Run failed cells again.
        jobs: Cells in flight at once, each in its own process (default: one per core).
        wait: Wait for another sweep writing into ``out`` instead of refusing.
        **grid_overrides: Grid fields to change: ``methods``, ``n_traj``, ``n_spurious``,
            ``ablations``, ``runs``, ``steps``, ``episodes``, ``eval_envs``.

    Returns:
        The sweep (``icil.experiments.run.sweep.Sweep``).
    """
    from icil.experiments.run.calibration import choice_reader
    from icil.experiments.run.sweep import Sweep, check_sweep_options
    from icil.experiments.spec.grid import load_grid
    from icil.experiments.spec.known import check_known

    out = Path(out)
    check_sweep_options(out, jobs, backend, n_configs)
    grid = load_grid(
        experiment,
        quick=quick,
        file=None if grid_file is None else Path(grid_file),
        select=select,
        n_configs=n_configs,
        oracle=oracle,
        chosen_variant=choice_reader(out),
        suites=[suite] if isinstance(suite, str) else None if suite is None else list(suite),
        **grid_overrides,
    )
    check_known(grid)
    return Sweep(grid, out, backend, address, retry_failed, jobs, wait)


def reproduce(
    experiment: str,
    suite: str | Sequence[str] | None = None,
    quick: bool = False,
    out: str | Path = "results",
    *,
    on_cell: CellHook | None = None,
    **options: Any,
) -> SweepOutputs:
    """Run one of the paper's experiments (resumably), then draw its figures and reports and, for a
    calibration, write the pre-registered choice of its variant: every file ``icil reproduce`` writes.

    Args:
        experiment: The experiment (see ``prepare_sweep``).
        suite: A suite or suites (default: the grid's).
        quick: The grid's reduced version.
        out: The results root (``OUT/EXPERIMENT/SUITE/results.csv``); cells already there are kept.
        on_cell: Called as each cell finishes with (cell, its rows, cells done, cells to run).
        **options: ``prepare_sweep``'s options (``grid_file``, ``select``, ``jobs``, ...) and grid
            fields (``methods``, ``n_traj``, ``runs``, ``steps``, ``episodes``, ...).

    Returns:
        The tables, the figures and reports written, and the calibration's choice lines.
    """
    use_all_cores()
    return prepare_sweep(experiment, suite, quick, out, **options).run(on_cell)

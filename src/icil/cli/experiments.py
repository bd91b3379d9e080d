"""``icil reproduce``, ``report`` and ``diagnose``: the paper's experiments as resumable sweeps, their
figures and reports, and the decomposition report."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from icil import api
from icil.cli.console import console
from icil.cli.help_texts import GRID_SUITES, METHOD_NAMES
from icil.cli.values import check_at_least, check_runs, int_list, str_list
from icil.errors import IcilError

if TYPE_CHECKING:
    from icil.experiments.spec.grid import Grid


def reproduce(
    experiment: Annotated[
        str,
        typer.Argument(
            help="figure3, figure3-selected, ablations, train-test, noise, table2-calibration, table2 "
            "(on the calibration's chosen variant), table2-paper, table2-25, calibration --suite S (a "
            "control suite's spurious variants) or calibrated --suite S (the benchmark on its chosen variant)"
        ),
    ],
    suite: Annotated[
        str | None, typer.Option(help=f"comma-separated suites: {GRID_SUITES} (default: the grid's)")
    ] = None,
    quick: Annotated[
        bool,
        typer.Option(
            help="the grid's reduced version (control suites: 2 runs, N in {1, 10}, 2000 updates, 50 "
            "episodes; beamrider: BC, EDM, ICIL, 3 runs, N in {1, 5, 20}, 2000 updates, 30 games)"
        ),
    ] = False,
    methods: Annotated[
        str | None, typer.Option(help=f"comma-separated methods: {METHOD_NAMES} (default: the grid's)")
    ] = None,
    n_traj: Annotated[str | None, typer.Option(help="comma-separated N")] = None,
    n_spurious: Annotated[str | None, typer.Option(help="comma-separated k")] = None,
    ablations: Annotated[str | None, typer.Option(help="comma-separated ablations (ICIL)")] = None,
    runs: int | None = None,
    steps: int | None = None,
    episodes: int | None = None,
    eval_envs: Annotated[str | None, typer.Option(help="comma-separated evaluation environments")] = None,
    grid_file: Annotated[Path | None, typer.Option(help="a TOML grid instead of the built-in one")] = None,
    select: Annotated[
        str | None,
        typer.Option(
            help="train-val: select each method's config on held-out training trajectories (the grid's "
            "\\[selection] search spaces, or figure3-selected's); paper: the paper's configs"
        ),
    ] = None,
    n_configs: Annotated[int | None, typer.Option(help="configs searched per method (with --select)")] = None,
    oracle: Annotated[
        bool | None,
        typer.Option("--oracle/--no-oracle", help="also report the test-env oracle (rolls out every config)"),
    ] = None,
    out: Annotated[Path, typer.Option(help="results root: OUT/EXPERIMENT/SUITE/results.csv")] = Path(
        "results"
    ),
    backend: Annotated[str, typer.Option(help="local (in-process) or ray")] = "local",
    address: Annotated[str | None, typer.Option(help="address of an existing Ray cluster")] = None,
    retry_failed: Annotated[bool, typer.Option(help="run failed cells again")] = False,
    jobs: Annotated[
        int | None,
        typer.Option(help="cells in flight at once, each in its own process (default: one per core)"),
    ] = None,
    wait: Annotated[
        bool, typer.Option(help="wait for another sweep writing into OUT instead of refusing")
    ] = False,
    plan: Annotated[
        bool,
        typer.Option(help="list the cells still to run, each with an estimate of its time, and stop"),
    ] = False,
) -> None:
    """Run one of the paper's experiments (resumable), then draw its figures and report."""
    from icil.engine.progress import sweep_progress
    from icil.experiments.run.sweep import check_sweep_options
    from icil.io import output_lock

    check_sweep_options(out, jobs, backend, n_configs)
    sweep = api.prepare_sweep(
        experiment,
        str_list(suite),
        quick,
        out,
        grid_file=grid_file,
        select=select,
        n_configs=n_configs,
        oracle=oracle,
        backend=backend,
        address=address,
        retry_failed=retry_failed,
        jobs=jobs,
        wait=wait,
        methods=str_list(methods),
        n_traj=int_list(n_traj, "--n-traj"),
        n_spurious=int_list(n_spurious, "--n-spurious"),
        ablations=str_list(ablations),
        runs=runs,
        steps=steps,
        episodes=episodes,
        eval_envs=str_list(eval_envs),
    )
    _describe_sweep(sweep.grid, out)
    _describe_pending(sweep.grid, out, retry_failed, plan)
    if plan:
        return
    with output_lock(out, wait=wait), sweep_progress(sweep.grid.experiment, console) as on_cell:
        tables = sweep.run_cells(on_cell)
    outputs = sweep.finish(tables)
    for line in outputs.choices:  # the pre-registered choice of a calibration's variant
        console.print(line, highlight=False)
    console.print("tables: " + ", ".join(str(t) for t in outputs.tables))
    console.print("figures and reports: " + ", ".join(str(w) for w in outputs.written))


def _describe_sweep(grid: Grid, out: Path) -> None:
    """What a sweep will run, before it starts: its cells, runs, updates and selection protocol."""
    rollouts = "" if grid.experiment.startswith("table2") else f", {grid.episodes} episodes per environment"
    console.print(
        f"{grid.experiment}: {len(grid.cells())} cells x {grid.runs} runs, {grid.steps} updates{rollouts}; "
        f"results under {out}"
    )
    if grid.selection is not None:
        selection = grid.selection
        console.print(
            f"model selection {selection.rule}: {selection.n_configs} configs per method, "
            f"{selection.holdout:.0%} of each training environment's trajectories held out"
            + (", test-env oracle reported (every config rolled out)" if selection.oracle else "")
        )


def _describe_pending(grid: Grid, out: Path, retry_failed: bool, plan: bool) -> None:
    """What is already in the sweep's tables and what the rest may take (each cell, with ``plan``)."""
    from icil.experiments.run.sweep_state import saved_configs, saved_training, sweep_plan

    pending = sweep_plan(grid, out, retry_failed)
    if plan:
        for cell, seconds in pending:
            about = "no recorded time" if seconds is None else f"about {seconds / 60:.0f} min"
            saved = saved_configs(out, cell) if cell.selection is not None else 0
            if saved:
                about += f"; {saved} of {cell.selection.n_configs} configs kept from a stopped sweep"
            training = saved_training(out, cell)
            if training is not None:
                where, phase, step = training
                where = "" if where == "." else f" of {where}"
                about += f"; the training{where} resumes from update {step} of phase {phase + 1}"
            console.print(f"  to run: {cell.label()} ({about})", highlight=False)
    known = [seconds for _, seconds in pending if seconds is not None]
    line = f"{len(grid.cells()) - len(pending)} of {len(grid.cells())} cells already in the tables, {len(pending)} to run"
    if known:
        line += (
            f"; about {sum(known) / 3600:.1f} h of cell time for {len(known)} of them (per cell, the"
            " median time of its method's cells in its table, on the machines that ran them)"
        )
    console.print(line, highlight=False)


def report(directory: Annotated[Path, typer.Argument(help="a folder holding results.csv files")]) -> None:
    """Redraw the figures and report.md of every results.csv under DIRECTORY."""
    from icil.experiments.report.figures import report_directory

    if not directory.is_dir():
        raise IcilError(f"{directory}: not a directory (give the folder that holds results.csv files)")

    for path in report_directory(directory):
        console.print(f"wrote {path}")


def diagnose(
    suite: Annotated[
        str | None, typer.Option(help="comma-separated control suites (default: all three)")
    ] = None,
    methods: Annotated[str | None, typer.Option(help="comma-separated: bc, edm, icil, icil-official")] = None,
    n_traj: Annotated[int, typer.Option(help="trajectories per training environment")] = 10,
    runs: int = 10,
    steps: Annotated[int, typer.Option(help="updates per method")] = 10_000,
    episodes: Annotated[int, typer.Option(help="episodes per evaluation environment")] = 100,
    out: Annotated[Path, typer.Option(help="output directory (resumable)")] = Path("results/diagnosis"),
    wait: Annotated[bool, typer.Option(help="wait for another run writing into OUT")] = False,
) -> None:
    """The decomposition report: BC, EDM, ICIL and official-code ICIL with and without the identifier,
    with the paper's and the official test factors; says per suite whether methods can be told apart."""
    from icil.engine.progress import sweep_progress
    from icil.experiments.run.diagnosis import METHODS, SUITES, DiagnosisSettings, run_diagnosis

    for value, flag in ((n_traj, "--n-traj"), (runs, "--runs"), (steps, "--steps"), (episodes, "--episodes")):
        check_at_least(value, flag)
    check_runs(runs, "--runs")
    settings = DiagnosisSettings(n_traj=n_traj, runs=runs, steps=steps, episodes=episodes)
    with sweep_progress("diagnosis", console) as on_cell:
        run_diagnosis(
            out,
            suites=str_list(suite) or SUITES,
            methods=str_list(methods) or tuple(METHODS),
            settings=settings,
            on_cell=on_cell,
            wait=wait,
        )
    for name in ("report.md", "damage.csv", "decomposition.png"):
        console.print(f"wrote {out / name}")

"""The ``icil`` command: experts, collect, train, evaluate, demo."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from icil.errors import IcilError

app = typer.Typer(
    help="Invariant Causal Imitation Learning: learn from several environments, act well in a new one.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
experts_app = typer.Typer(help="Train, export and evaluate the expert policies.", no_args_is_help=True)
app.add_typer(experts_app, name="experts")
console = Console()
err_console = Console(stderr=True)


def parse_seeds(text: str) -> list[int]:
    """``3`` means seeds 0, 1, 2; ``4,7`` means seeds 4 and 7."""
    try:
        if "," in text:
            return [int(s) for s in text.split(",") if s.strip()]
        count = int(text)
    except ValueError:
        raise IcilError(f"--seeds must be a count (3) or a list (0,4,7), got {text!r}") from None
    if count < 1:
        raise IcilError(f"--seeds must be at least 1, got {count}")
    return list(range(count))


def parse_overrides(pairs: list[str]) -> dict[str, str]:
    overrides = {}
    for pair in pairs:
        if "=" not in pair:
            raise IcilError(f"--set expects key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        overrides[key.strip()] = value.strip()
    return overrides


# --------------------------------------------------------------------------- experts


@experts_app.command("train")
def experts_train(
    task: Annotated[str, typer.Argument(help="cartpole, acrobot or lunarlander")],
    algo: Annotated[str, typer.Option(help="ppo or dqn (rl-zoo3 hyperparameters)")] = "ppo",
    seed: int = 0,
    timesteps: Annotated[int | None, typer.Option(help="override rl-zoo3's n_timesteps")] = None,
    out: Annotated[Path | None, typer.Option(help="directory (default: the shipped expert's)")] = None,
) -> None:
    """Train an expert (needs the 'experts' extra), export it and record its return."""
    from icil.experts import train_expert

    directory = train_expert(task, algo=algo, seed=seed, out=out, timesteps=timesteps)
    console.print(f"expert written to {directory}")


@experts_app.command("evaluate")
def experts_evaluate(
    task: Annotated[str, typer.Argument(help="cartpole, acrobot or lunarlander")],
    episodes: int = 100,
    seed: int = 0,
) -> None:
    """Mean return of the shipped expert on the raw task (numpy only); the last line is the mean."""
    from icil.experts import evaluate_expert

    result = evaluate_expert(task, episodes=episodes, seed=seed)
    console.print(
        f"{task}: {episodes} episodes, return {result.returns.mean():.2f} ± {result.returns.std():.2f}"
    )
    print(f"{result.returns.mean():.4f}")


# --------------------------------------------------------------------------- collect


@app.command()
def collect(
    out: Annotated[Path, typer.Option(help="new dataset directory")],
    suite: Annotated[str | None, typer.Option(help="cartpole, acrobot or lunarlander")] = None,
    n_traj: Annotated[int | None, typer.Option(help="trajectories from each training environment")] = None,
    seed: int = 0,
    n_spurious: Annotated[int, typer.Option(help="number of spurious variables k")] = 3,
    env_id: Annotated[
        bool, typer.Option("--env-id/--no-env-id", help="append the environment identifier")
    ] = True,
    stride: Annotated[int | None, typer.Option(help="next observation x_{t+stride}")] = None,
    protocol: Annotated[
        str, typer.Option(help="paper, or official (the official code's CartPole set-up)")
    ] = "paper",
    from_table: Annotated[
        Path | None, typer.Option(help="your own long table (CSV or Parquet) instead of a suite")
    ] = None,
    site_column: Annotated[str, typer.Option(help="table: the site (hospital) column")] = "site",
    stay_column: Annotated[str, typer.Option(help="table: the stay (patient episode) column")] = "stay_id",
    hour_column: Annotated[str, typer.Option(help="table: the hour column")] = "hour",
    action_column: Annotated[str, typer.Option(help="table: the action column (integers from 0)")] = "action",
    covariates: Annotated[str | None, typer.Option(help="table: comma-separated covariate columns")] = None,
    covariate_prefix: Annotated[
        str | None, typer.Option(help="table: covariate columns start with this")
    ] = None,
    current_prefix: Annotated[
        str | None,
        typer.Option(help="table: columns used at the current hour only (not stacked over history)"),
    ] = None,
    history: Annotated[int, typer.Option(help="table: hours of covariates per observation")] = 4,
    test_site: Annotated[
        str | None, typer.Option(help="table: the held-out site, written to OUT/test")
    ] = None,
    n_actions: Annotated[
        int | None, typer.Option(help="table: number of actions (default: max action + 1)")
    ] = None,
) -> None:
    """Record expert demonstrations in a suite's training environments, or read your own table."""
    from icil.collect import collect_to_dir
    from icil.data import load_dataset
    from icil.suites import get_suite

    if from_table is not None:
        _collect_table(
            from_table,
            out,
            dict(
                site_column=site_column,
                stay_column=stay_column,
                hour_column=hour_column,
                action_column=action_column,
                covariates=_str_list(covariates),
                covariate_prefix=covariate_prefix,
                current_prefix=current_prefix,
                history=history,
                test_site=test_site,
                n_actions=n_actions,
            ),
        )
        return
    if suite is None or n_traj is None:
        raise IcilError("give --suite and --n-traj (or --from-table FILE for your own data)")
    if n_traj < 1:
        raise IcilError(f"--n-traj must be at least 1, got {n_traj}")
    chosen = get_suite(suite, n_spurious=n_spurious, include_id=env_id, stride=stride, protocol=protocol)
    with console.status(f"collecting {n_traj} trajectories per training environment of {suite}"):
        path = collect_to_dir(chosen, n_traj, seed, out)
    counts = load_dataset(path).manifest["counts"]
    console.print(
        f"dataset written to {path}: " + ", ".join(f"{k} {v} transitions" for k, v in counts.items())
    )


def _collect_table(source: Path, out: Path, options: dict) -> None:
    """Training sites to OUT (or OUT/train with a test site), the held-out site to OUT/test."""
    from icil.collect import package_versions
    from icil.data import save_dataset
    from icil.tabular import transitions_from_table

    if not source.is_file():
        raise IcilError(f"{source}: file not found")
    train_data, test_data, summary = transitions_from_table(source, **options)
    manifest = {"source": str(source), "table": summary.to_json(), "versions": package_versions()}
    train_dir = out / "train" if test_data is not None else out
    for path in [train_dir] + ([out / "test"] if test_data is not None else []):
        if path.exists() and any(path.iterdir()):
            raise IcilError(f"{path}: directory is not empty; choose a new --out or remove it first")
    save_dataset(train_dir, train_data, manifest)
    if test_data is not None:
        save_dataset(out / "test", test_data, manifest)
    for line in summary.lines():
        console.print(line, highlight=False)
    console.print(
        f"training sites written to {train_dir}" + (f", test site to {out / 'test'}" if test_data else "")
    )


# --------------------------------------------------------------------------- train


@app.command()
def train(
    method: Annotated[str, typer.Option(help="imitation method, e.g. bc or icil")],
    data: Annotated[Path, typer.Option(help="dataset directory made by 'icil collect'")],
    out: Annotated[Path, typer.Option(help="new policy directory")],
    seeds: Annotated[str, typer.Option(help="a count (3 = seeds 0,1,2) or a list (0,4,7)")] = "1",
    steps: Annotated[int | None, typer.Option(help="updates (default: the method's, 10k)")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="config override key=value")] = None,
) -> None:
    """Train a method on a dataset, all seeds together, and save the policy."""
    from icil.algorithms import build_method
    from icil.algorithms.base import DataSpec
    from icil.data import load_dataset
    from icil.policy import from_fit

    dataset = load_dataset(data)
    overrides = parse_overrides(set_ or [])
    if steps is not None:
        overrides["steps"] = steps
    learner = build_method(method, DataSpec.of(dataset.transitions), overrides)
    run_seeds = parse_seeds(seeds)
    result = fit_with_progress(learner, [dataset.transitions], run_seeds)
    info = {"data": str(data), "suite": dataset.manifest.get("suite"), "seconds": result.seconds}
    path = from_fit(learner, result.state, tuple(run_seeds), info).save(out)
    console.print(
        f"policy of {len(run_seeds)} run(s) written to {path} ({sum(result.seconds.values()):.1f} s)"
    )


def fit_with_progress(learner, datasets, seeds):
    """``fit`` with a progress bar per phase and the last chunk's metrics."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from icil.algorithms import fit

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[metrics]}"),
        console=console,
        transient=True,
    ) as progress:
        tasks: dict[str, int] = {}

        def on_chunk(phase: str, done: int, total: int, metrics: dict[str, float]) -> None:
            if phase not in tasks:
                tasks[phase] = progress.add_task(f"{learner.name} {phase}", total=total, metrics="")
            shown = " ".join(f"{k}={v:.3g}" for k, v in list(metrics.items())[:4])
            progress.update(tasks[phase], completed=done, metrics=shown)

        return fit(learner, datasets, seeds, chunk_steps=500, on_chunk=on_chunk)


# --------------------------------------------------------------------------- evaluate


@app.command()
def evaluate(
    policy: Annotated[Path, typer.Option(help="policy directory made by 'icil train'")],
    suite: Annotated[
        str | None, typer.Option(help="suite (default: the one the policy was trained on)")
    ] = None,
    episodes: int = 300,
    envs: Annotated[str, typer.Option(help="comma-separated environments")] = "train0,test",
    out: Annotated[Path | None, typer.Option(help="CSV file (default: POLICY/evaluation.csv)")] = None,
    data: Annotated[
        Path | None, typer.Option(help="a dataset: score action matching (ACC, AUC, APR) per site instead")
    ] = None,
) -> None:
    """Roll out a trained policy in suite environments (or match a dataset's actions); prints a table and writes a CSV."""
    from icil.evaluate import evaluate_policy
    from icil.io import write_csv
    from icil.policy import Policy
    from icil.suites import get_suite, suite_from_json

    loaded = Policy.load(policy)
    if data is not None:
        _evaluate_matching(loaded, data, out or policy / "action_matching.csv")
        return
    stored = loaded.info.get("suite")
    if stored:
        chosen = suite_from_json(stored)
        if suite is not None and suite != chosen.name:
            raise IcilError(f"{policy} was trained on suite {chosen.name}, not {suite}")
    elif suite is not None:
        chosen = get_suite(suite)
    else:
        raise IcilError(f"{policy} records no suite; pass --suite")
    if chosen.obs_dim != loaded.method.spec.obs_dim:
        raise IcilError(
            f"suite {chosen.name} gives {chosen.obs_dim}-dimensional observations, "
            f"the policy expects {loaded.method.spec.obs_dim}"
        )
    with console.status(f"evaluating {loaded.n_runs} run(s) x {episodes} episodes"):
        rows = evaluate_policy(loaded, chosen, envs=[e.strip() for e in envs.split(",")], episodes=episodes)
    target = out or policy / "evaluation.csv"
    write_csv(rows, target)
    formats = {"return": "{:.1f}", "normalized_return": "{:.3f}", "action_match": "{:.3f}"}
    print_rows(rows, f"{loaded.method.name} on {chosen.name}", formats)
    console.print(f"written to {target}")


def print_rows(rows, title: str, formats: dict[str, str]) -> None:
    """A table of run, seed, env and the formatted columns of ``rows``."""
    table = Table(title=title)
    for column in ("run", "seed", "env", *formats):
        table.add_column(column, justify="right")
    for row in rows.to_dict("records"):
        cells = [str(row["run"]), str(row["seed"]), row["env"]]
        table.add_row(*cells, *(fmt.format(row[column]) for column, fmt in formats.items()))
    console.print(table)


def _evaluate_matching(policy, data: Path, target: Path) -> None:
    from icil.data import load_dataset
    from icil.evaluate import action_match_table
    from icil.io import write_csv

    dataset = load_dataset(data)
    if dataset.transitions.obs_dim != policy.method.spec.obs_dim:
        raise IcilError(
            f"{data} has {dataset.transitions.obs_dim}-dimensional observations, "
            f"the policy expects {policy.method.spec.obs_dim}"
        )
    rows = action_match_table(policy, dataset.transitions)
    write_csv(rows, target)
    print_rows(
        rows,
        f"{policy.method.name}: action matching on {data}",
        dict.fromkeys(("acc", "auc", "apr"), "{:.3f}"),
    )
    console.print(f"written to {target}")


# --------------------------------------------------------------------------- experiments


def _int_list(text: str | None, option: str) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise IcilError(f"{option} must be comma-separated integers, got {text!r}") from None


def _str_list(text: str | None) -> list[str] | None:
    return None if text is None else [v.strip() for v in text.split(",") if v.strip()]


@app.command()
def reproduce(
    experiment: Annotated[str, typer.Argument(help="figure3, ablations, train-test or noise")],
    suite: Annotated[str | None, typer.Option(help="comma-separated suites (default: the grid's)")] = None,
    quick: Annotated[
        bool, typer.Option(help="reduced grid: 2 runs, N in {1, 10}, 2000 updates, 50 episodes")
    ] = False,
    methods: Annotated[str | None, typer.Option(help="comma-separated methods")] = None,
    n_traj: Annotated[str | None, typer.Option(help="comma-separated N")] = None,
    n_spurious: Annotated[str | None, typer.Option(help="comma-separated k")] = None,
    ablations: Annotated[str | None, typer.Option(help="comma-separated ablations (ICIL)")] = None,
    runs: int | None = None,
    steps: int | None = None,
    episodes: int | None = None,
    eval_envs: Annotated[str | None, typer.Option(help="comma-separated evaluation environments")] = None,
    grid_file: Annotated[Path | None, typer.Option(help="a TOML grid instead of the built-in one")] = None,
    out: Annotated[Path, typer.Option(help="results root: OUT/EXPERIMENT/SUITE/results.csv")] = Path(
        "results"
    ),
    backend: Annotated[str, typer.Option(help="local (in-process) or ray")] = "local",
    address: Annotated[str | None, typer.Option(help="address of an existing Ray cluster")] = None,
    retry_failed: Annotated[bool, typer.Option(help="run failed cells again")] = False,
) -> None:
    """Run one of the paper's experiments (resumable), then draw its figures and report."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from icil.experiments.figures import report_directory
    from icil.experiments.grid import load_grid
    from icil.experiments.runner import run_grid

    grid = load_grid(
        experiment,
        quick=quick,
        file=grid_file,
        suites=_str_list(suite),
        methods=_str_list(methods),
        n_traj=_int_list(n_traj, "--n-traj"),
        n_spurious=_int_list(n_spurious, "--n-spurious"),
        ablations=_str_list(ablations),
        runs=runs,
        steps=steps,
        episodes=episodes,
        eval_envs=_str_list(eval_envs),
    )
    cells = grid.cells()
    rollouts = "" if grid.experiment == "table2" else f", {grid.episodes} episodes per environment"
    console.print(
        f"{grid.experiment}: {len(cells)} cells x {grid.runs} runs, {grid.steps} updates{rollouts}; results under {out}"
    )
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("cells"),
        TimeElapsedColumn(),
        TextColumn("left"),
        TimeRemainingColumn(),
        console=console,
    ) as progress:
        task = progress.add_task(grid.experiment, total=None)
        cell_seconds: list[float] = []

        def on_cell(cell, rows, done, total):
            progress.update(task, total=total, completed=done, description=cell.label())
            if not rows:
                return
            cell_seconds.append(rows[0]["wall_s"])
            # the same line in a log file, where the progress bar is not drawn
            left = (total - done) * sum(cell_seconds) / len(cell_seconds) / 60
            counts = f"[{done}/{total} cells, ~{left:.0f} min left]"
            if rows[0]["status"] == "failed":
                progress.console.print(f"[red]failed[/] {cell.label()}: {rows[0]['error'][:200]} {counts}")
            else:
                test = [r["normalized_return"] for r in rows if r["env"] == "test"]
                shown = f"test {sum(test) / len(test):.3f}" if test else ""
                progress.console.print(f"{cell.label()}: {shown} ({rows[0]['wall_s']:.0f} s) {counts}")

        tables = run_grid(
            grid, out, backend=backend, address=address, retry_failed=retry_failed, on_cell=on_cell
        )
    written = []
    for table in tables:
        written += report_directory(table.parent)
    console.print("tables: " + ", ".join(str(t) for t in tables))
    console.print("figures and reports: " + ", ".join(str(w) for w in written))


@app.command()
def report(directory: Annotated[Path, typer.Argument(help="a folder holding results.csv files")]) -> None:
    """Redraw the figures and report.md of every results.csv under DIRECTORY."""
    from icil.experiments.figures import report_directory

    for path in report_directory(directory):
        console.print(f"wrote {path}")


# --------------------------------------------------------------------------- demo


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="output directory")] = Path("runs/demo"),
    n_traj: int = 10,
    seeds: int = 3,
    episodes: int = 300,
    steps: Annotated[int | None, typer.Option(help="updates per method (default 10k)")] = None,
) -> None:
    """BC and ICIL on CartPole: 10 trajectories per training environment, 3 runs."""
    from icil.demo import run_demo

    run_demo(out, n_traj=n_traj, seeds=seeds, episodes=episodes, steps=steps, console=console)


def main() -> None:
    try:
        app()
    except IcilError as error:
        err_console.print(f"[bold red]error:[/] {error}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)


if __name__ == "__main__":
    main()

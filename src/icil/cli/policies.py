"""``icil train``, ``evaluate``, ``predict`` and ``export-policy``: a policy trained on a dataset, then
scored, run on rows and exported."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from icil import api
from icil.api.training import check_training_output
from icil.cli.console import console
from icil.cli.help_texts import CONTROL_SUITES, METHOD_NAMES
from icil.cli.values import check_at_least, parse_overrides, parse_seeds, str_list
from icil.errors import IcilError

if TYPE_CHECKING:
    import pandas as pd


def train(
    method: Annotated[str, typer.Option(help=f"imitation method: {METHOD_NAMES}")],
    data: Annotated[Path, typer.Option(help="dataset directory made by 'icil collect'")],
    out: Annotated[Path, typer.Option(help="new policy directory")],
    seeds: Annotated[str, typer.Option(help="a count (3 = seeds 0,1,2) or a list (0,4,7)")] = "1",
    steps: Annotated[int | None, typer.Option(help="updates (default: the method's, 10k)")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="config override key=value")] = None,
    holdout: Annotated[
        float | None,
        typer.Option(help="hold out this fraction of each environment's trajectories; score it per chunk"),
    ] = None,
    tensorboard: Annotated[
        Path | None, typer.Option(help="also log the curves for TensorBoard here (the 'tensorboard' extra)")
    ] = None,
) -> None:
    """Train a method on a dataset, all seeds together, and save the policy and its training
    curves (history.csv: one row per chunk of updates and run). The training is checkpointed in
    OUT/training every 10 minutes: run the same command again to resume a stopped one."""
    from icil.experiments.report.curves import HISTORY_FILE

    check_training_output(out, tensorboard)
    run_seeds = parse_seeds(seeds)
    config: dict[str, str | int] = dict(parse_overrides(set_ or []))
    if steps is not None:
        config["steps"] = steps
    policy = api.train(
        data, method, run_seeds, config, out=out, holdout=holdout, tensorboard=tensorboard, console=console
    )
    console.print(
        f"policy of {len(run_seeds)} run(s) written to {out} ({sum(policy.info['seconds'].values()):.1f} s); "
        f"training curves in {out / HISTORY_FILE}"
    )


def evaluate(
    policy: Annotated[Path, typer.Option(help="policy directory made by 'icil train'")],
    suite: Annotated[
        str | None, typer.Option(help=f"{CONTROL_SUITES} (default: the one the policy was trained on)")
    ] = None,
    episodes: int = 300,
    envs: Annotated[str, typer.Option(help="comma-separated environments")] = "train0,test",
    out: Annotated[Path | None, typer.Option(help="CSV file (default: POLICY/evaluation.csv)")] = None,
    data: Annotated[
        Path | None, typer.Option(help="a dataset: score action matching (ACC, AUC, APR) per site instead")
    ] = None,
) -> None:
    """Roll out a trained policy in suite environments (or match a dataset's actions); prints a table and writes a CSV."""
    from icil.io import check_output_file

    if out is None and policy.exists() and not policy.is_dir():  # the default --out is inside POLICY
        raise IcilError(
            f"--policy {policy}: a file, not a policy directory; give the folder 'icil train' wrote"
        )
    target = check_output_file(out or policy / ("action_matching.csv" if data else "evaluation.csv"))
    check_at_least(episodes, "--episodes")
    env_names = str_list(envs)
    if not env_names:
        raise IcilError(f"--envs names no environment, got {envs!r}")
    evaluation = api.evaluate(policy, suite, env_names, episodes, data=data, out=target, console=console)
    if evaluation.kind == "action_matching":
        title, formats = (
            f"{evaluation.method}: action matching on {data}",
            dict.fromkeys(("acc", "auc", "apr"), "{:.3f}"),
        )
    else:
        title = f"{evaluation.method} on {evaluation.on}"
        formats = {"return": "{:.1f}", "normalized_return": "{:.3f}", "action_match": "{:.3f}"}
    print_rows(evaluation.rows, title, formats)
    console.print(f"written to {target}")


def print_rows(rows: pd.DataFrame, title: str, formats: dict[str, str]) -> None:
    """A table of run, seed, env and the formatted columns of ``rows``."""
    table = Table(title=title)
    for column in ("run", "seed", "env", *formats):
        table.add_column(column, justify="right")
    for row in rows.to_dict("records"):
        cells = [str(row["run"]), str(row["seed"]), row["env"]]
        table.add_row(*cells, *(fmt.format(row[column]) for column, fmt in formats.items()))
    console.print(table)


def predict(
    policy: Annotated[Path, typer.Option(help="policy directory made by 'icil train'")],
    out: Annotated[Path, typer.Option(help="predictions file, .csv or .parquet (replaced if it exists)")],
    data: Annotated[Path | None, typer.Option(help="a dataset directory made by 'icil collect'")] = None,
    table: Annotated[
        Path | None, typer.Option(help="a long table (CSV or Parquet) with the policy's covariates")
    ] = None,
    run: Annotated[int | None, typer.Option(help="one run (default: every run)")] = None,
    site_column: Annotated[str, typer.Option(help="table: the site (hospital) column")] = "site",
    stay_column: Annotated[str, typer.Option(help="table: the stay (patient episode) column")] = "stay_id",
    hour_column: Annotated[str, typer.Option(help="table: the hour column")] = "hour",
    action_column: Annotated[
        str, typer.Option(help="table: the logged action column (optional in the table)")
    ] = "action",
) -> None:
    """Action probabilities of each run for every row of a dataset or table, written to a file."""
    from icil.data.store import load_dataset
    from icil.policy.predict import check_prediction_file, predict_dataset, predict_table, write_predictions
    from icil.policy.trained import Policy

    target = check_prediction_file(out)
    if (data is None) == (table is None):
        raise IcilError("give one of --data DATASET_DIR or --table FILE")
    loaded = Policy.load(policy)
    if run is not None:
        loaded.check_run(run)
    if data is not None:
        rows = predict_dataset(loaded, load_dataset(data), runs=run)
    else:
        columns = dict(
            site_column=site_column,
            stay_column=stay_column,
            hour_column=hour_column,
            action_column=action_column,
        )
        rows = predict_table(loaded, table, runs=run, **columns)
    write_predictions(rows, target)
    runs = loaded.n_runs if run is None else 1
    console.print(f"{len(rows)} predictions ({runs} run(s) x {len(rows) // runs} rows) written to {target}")


def export_policy_command(
    policy: Annotated[Path, typer.Option(help="policy directory made by 'icil train'")],
    out: Annotated[Path, typer.Option(help="FILE.jaxexport; FILE.jaxexport.json describes it")],
    run: Annotated[int, typer.Option(help="the run to export")] = 0,
    platforms: Annotated[str, typer.Option(help="comma-separated: cpu, cuda, rocm, tpu")] = "cpu,cuda",
) -> None:
    """Export one run as a serialized JAX function (observations to action probabilities, any batch)."""
    from icil.policy.predict import check_export_file, check_platforms, export_policy, sidecar_path
    from icil.policy.trained import Policy

    target = check_export_file(out)
    chosen = check_platforms(str_list(platforms) or [])
    loaded = Policy.load(policy)
    loaded.check_run(run)
    export_policy(loaded, target, run=run, platforms=chosen)
    spec = loaded.method.spec
    console.print(
        f"run {run} of {policy} exported to {target} (float32 ({spec.obs_dim},) observations in a batch, "
        f"{spec.n_actions} action probabilities out, {', '.join(chosen)}); described in {sidecar_path(target)}"
    )

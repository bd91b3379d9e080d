"""``icil collect`` and ``icil export``: datasets recorded in a suite, read from a table or Minari,
and written out to Minari."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from icil import api
from icil.api.arguments import check_new_directory, check_seed
from icil.cli.console import console
from icil.cli.help_texts import CONTROL_SUITES
from icil.cli.values import check_at_least, str_list
from icil.errors import IcilError
from icil.suites.suite import suite_family


def collect(
    out: Annotated[Path, typer.Option(help="new dataset directory")],
    suite: Annotated[str | None, typer.Option(help=f"{CONTROL_SUITES}, or beamrider (pixels)")] = None,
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
    from_minari: Annotated[
        str | None,
        typer.Option(help="comma-separated Minari dataset ids instead of a suite, one environment each"),
    ] = None,
    minari_root: Annotated[
        Path | None,
        typer.Option(help="Minari's datasets folder (default: $MINARI_DATASETS_PATH or ~/.minari/datasets)"),
    ] = None,
) -> None:
    """Record expert demonstrations in a suite's training environments, or read your own table or Minari datasets."""
    from icil.io import check_output_directory

    check_output_directory(out)
    check_seed(seed)
    if from_table is not None and from_minari is not None:
        raise IcilError("give --from-table or --from-minari, not both")
    if from_minari is not None:
        _collect_minari(str_list(from_minari) or [], out, minari_root)
        return
    if from_table is not None:
        _collect_table(
            from_table,
            out,
            dict(
                site_column=site_column,
                stay_column=stay_column,
                hour_column=hour_column,
                action_column=action_column,
                covariates=str_list(covariates),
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
    check_at_least(n_traj, "--n-traj")
    check_new_directory(out)
    if suite_family(suite) == "pixels":
        demos = api.collect(suite, n_traj, seed, out=out, console=console).transitions
        counts = ", ".join(f"{n}: {c}" for n, c in zip(demos.env_names, demos.env_counts(), strict=True))
        console.print(
            f"{len(demos)} transitions ({counts}), {len(demos.frames) - 1} frames, written to {out}"
        )
        return
    options = dict(n_spurious=n_spurious, include_id=env_id, stride=stride, protocol=protocol)
    counts = api.collect(suite, n_traj, seed, out=out, console=console, **options).manifest["counts"]
    console.print(
        f"dataset written to {out}: " + ", ".join(f"{k} {v} transitions" for k, v in counts.items())
    )


def _collect_table(source: Path, out: Path, options: dict) -> None:
    """Training sites to OUT (or OUT/train with a test site), the held-out site to OUT/test."""
    from icil.data.store import save_dataset
    from icil.data.tabular.from_table import transitions_from_table
    from icil.io import staged_output
    from icil.suites.collect import package_versions

    if not source.is_file():
        raise IcilError(f"{source}: file not found")
    check_new_directory(out)
    train_data, test_data, summary = transitions_from_table(source, **options)
    manifest = {"source": str(source), "table": summary.to_json(), "versions": package_versions()}
    train_dir = out / "train" if test_data is not None else out
    with staged_output(out) as staging:  # both datasets, or neither
        save_dataset(staging / "train" if test_data is not None else staging, train_data, manifest)
        if test_data is not None:
            save_dataset(staging / "test", test_data, manifest)
    for line in summary.lines():
        console.print(line, highlight=False)
    console.print(
        f"training sites written to {train_dir}" + (f", test site to {out / 'test'}" if test_data else "")
    )


def _collect_minari(ids: list[str], out: Path, root: Path | None) -> None:
    """Minari datasets, one environment each, saved as the icil dataset OUT."""
    from icil.data.frames import load_any_dataset
    from icil.minari_io.from_minari import import_minari_to_dir

    check_new_directory(out)
    path = import_minari_to_dir(ids, out, root)
    counts = load_any_dataset(path).manifest["counts"]
    console.print(
        f"dataset written to {path}: " + ", ".join(f"{k} {v} transitions" for k, v in counts.items())
    )


def export(
    dataset: Annotated[Path, typer.Argument(help="dataset directory made by 'icil collect'")],
    name: Annotated[str, typer.Argument(help="Minari name: environment ENV becomes NAME-ENV/expert-v0")],
    to: Annotated[str, typer.Option(help="the format to write: minari")],
    minari_root: Annotated[
        Path | None,
        typer.Option(help="Minari's datasets folder (default: $MINARI_DATASETS_PATH or ~/.minari/datasets)"),
    ] = None,
    run_seed: Annotated[
        int, typer.Option(help="the training run (icil train's seed) whose test environment is eval_env_spec")
    ] = 0,
) -> None:
    """Write a dataset in another format: each environment as one Minari dataset, with its gymnasium environments."""
    from icil.minari_io.store import default_root
    from icil.minari_io.to_minari import export_to_minari

    if to != "minari":
        raise IcilError(f"--to {to!r} is not a format icil writes; choose minari")
    check_seed(run_seed, "--run-seed")
    exported = export_to_minari(dataset, name, minari_root, run_seed)
    console.print(f"Minari datasets written under {minari_root or default_root()}: {', '.join(exported.ids)}")
    console.print(exported.note, highlight=False, soft_wrap=True)  # one line, however wide

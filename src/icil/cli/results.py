"""``icil results migrate``: a results root's folders moved once to this icil's results schema."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from icil.cli.console import console


def migrate(
    directory: Annotated[Path, typer.Argument(help="a results root (or one results folder), e.g. results")],
    dry_run: Annotated[bool, typer.Option(help="say what would be migrated, and write nothing")] = False,
) -> None:
    """Migrate the results folders under DIRECTORY to this icil's results schema (once; a migrated
    folder is left as it is): config hashes, every column, schema.json. No number changes."""
    from icil.experiments.results.results_migration import migrate_results
    from icil.experiments.results.results_schema import RESULTS_SCHEMA_VERSION

    reports = migrate_results(directory, write=not dry_run)
    for report in reports:
        console.print(report.line(directory), highlight=False, soft_wrap=True)
    done = sum(report.state == "migrated" for report in reports)
    verb = "would be migrated" if dry_run else "migrated"
    console.print(
        f"{done} of {len(reports)} results folders {verb} to results schema {RESULTS_SCHEMA_VERSION}",
        highlight=False,
    )

"""A grid checked against the registries before any work: its suites, environments, methods,
selection and method configs exist (``load_grid`` checks only form: a cell with an unknown method
would otherwise become a failed row after the others trained)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from icil.errors import IcilError
from icil.experiments.run.suites import suite_kind
from icil.experiments.spec.grid import Grid
from icil.experiments.spec.grid_fields import check_config_values
from icil.methods import METHODS, get_method
from icil.suites.suite import make_suite, suite_family


def check_known(grid: Grid) -> None:
    """Refuse, in one line, a suite, method, environment or method config of ``grid`` that no
    registry knows."""
    for suite in grid.suites:
        _check_suite(grid, suite)
    if grid.selection is not None:
        _check_selection(grid, [s for s in grid.suites if not suite_kind(s).supports_selection])
    _check_configs(grid)


def _check_suite(grid: Grid, suite: str) -> None:
    """The grid's evaluation environments and methods exist in ``suite``."""
    envs = _suite_env_names(suite, grid.n_spurious, grid.n_traj, grid.option_sets())
    unknown = [e for e in grid.eval_envs if e not in envs]
    if unknown:
        raise IcilError(
            f"suite {suite} has no environment {', '.join(unknown)}; choose from {', '.join(envs)}"
        )
    references = suite_kind(suite).reference_methods
    for method in grid.methods:
        if method not in METHODS and method not in references:
            raise IcilError(
                f"unknown method '{method}' for suite {suite}; choose from {', '.join([*METHODS, *references])}"
            )
        if suite_kind(suite).kind == "pixels" and not get_method(method).runs_on_frames:
            on_frames = [name for name in METHODS if get_method(name).runs_on_frames]
            raise IcilError(
                f"method {method} does not run on frame stacks (pixels) yet, so it cannot run on "
                f"suite {suite}; choose from {', '.join(on_frames)}"
            )


def _check_selection(grid: Grid, unsupported: Sequence[str]) -> None:
    if unsupported:
        raise IcilError(
            f"model selection (--select, [selection]) is not available for suite {unsupported[0]}"
        )
    no_oracle = [s for s in grid.suites if not suite_kind(s).supports_oracle]
    if grid.selection.oracle and no_oracle:
        raise IcilError(
            f"the test-environment oracle rolls out policies in a control suite's test environment; "
            f"suite {no_oracle[0]} has none: set oracle = false (or --no-oracle)"
        )
    if grid.selection.oracle and "test" not in grid.eval_envs:
        raise IcilError(
            "the test-environment oracle needs 'test' in eval_envs; add it, or --no-oracle (oracle = false)"
        )


def _check_configs(grid: Grid) -> None:
    """Every learnt method's config, and each config its selection searches, is valid."""
    for cell in {c.method: c for c in grid.cells() if c.learner in METHODS}.values():
        searched = cell.selection.configs(cell.learner) if cell.selection else [{}]
        for index, config in enumerate(searched):
            try:
                values = {**cell.method_overrides(), **config}
                check_config_values(get_method(cell.learner).Config, values)
                get_method(cell.learner).Config.from_dict(values)
            except IcilError as error:
                which = f", searched config {index} {config}" if index else ""
                raise IcilError(f"grid config of method {cell.method}{which}: {error}") from None


def _suite_env_names(
    suite: str, n_spurious: Sequence[int], n_traj: Sequence[int], option_sets: Sequence[dict[str, Any]]
) -> tuple[str, ...]:
    """The environments of ``suite`` (building it with every k, N and set of suite options checks
    those too); every variant must have the same ones."""
    family = suite_family(suite)
    sizes: list[dict[str, int]] = [{}] if family == "pixels" else [{"n_spurious": k} for k in n_spurious]
    if family == "clinical":
        sizes = [{**size, "n_patients": n} for size in sizes for n in n_traj]
    built = [make_suite(suite, **size, **options) for options in option_sets for size in sizes]
    names = {s.env_names for s in built}
    if len(names) > 1:
        raise IcilError(f"the variants of suite {suite} have different environments: {sorted(names)}")
    return next(iter(names))

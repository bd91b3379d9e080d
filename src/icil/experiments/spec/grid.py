"""Experiment grids: suite x method x N x (k, ablation), each cell trained over all its runs at once.

A grid comes from a TOML file in ``icil/experiments/configs`` (the paper's values) and any field can
be overridden; ``quick`` applies the file's ``[quick]`` table (a reduced grid for a laptop check).
A ``[selection]`` table (see ``icil.experiments.spec.search_space``) makes every cell a model selection
over its method's search space; ``select="train-val"`` applies it to any grid, with the search
spaces of ``configs/figure3-selected.toml`` where the grid file has none.

Suite options beyond N and k: ``[suite_options]`` sets them for every cell, and ``[[variants]]``
(tables with a ``name`` and suite options) makes each variant a grid axis: a variant's cells with k
spurious features have a results table of their own, ``<experiment>/<name>-k<k>/<suite>/``.
``variant_from`` reads the one variant from a calibration's ``choice.json`` (a path inside the
results root), with the grid's own ``[suite_options]`` over it.

A grid's cells (and their config hashes) are ``icil.experiments.spec.cell``'s; the form of each field
is checked by ``icil.experiments.spec.grid_fields``.
"""

from __future__ import annotations

import dataclasses
import itertools
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from icil.errors import IcilError
from icil.experiments.spec.cell import ABLATIONS, Cell, Options, learner_of
from icil.experiments.spec.grid_fields import INT_LISTS, MAXIMA, NAME_LISTS, check_field, check_whole, frozen
from icil.experiments.spec.search_space import Selection, parse_selection
from icil.io import check_name

EXPERIMENTS = (
    "figure3",
    "figure3-selected",
    "ablations",
    "train-test",
    "noise",
    "table2",
    "table2-paper",
    "table2-25",
    "table2-calibration",
    "calibration",
    "calibrated",
)
CONTROL_CALIBRATIONS = {f"calibration-{suite}": suite for suite in ("cartpole", "acrobot", "lunarlander")}
"""The calibration grid of each control suite (``icil reproduce calibration --suite S``)."""
EXPERIMENT_FOLDERS = {
    **{grid: ("calibration", suite) for grid, suite in CONTROL_CALIBRATIONS.items()},
    "table2-calibration": ("table2", "calibration"),
    "table2-paper": ("table2", "paper"),
    "table2-25": ("table2", "25-actions"),
}
"""Where an experiment's tables sit inside the results root when not in a folder of its own name:
every table of table 2 (calibration, headline, paper reading, 25 actions) is under ``table2/``."""


def experiment_folder(experiment: str) -> tuple[str, ...]:
    """The folders of ``experiment``'s tables inside the results root."""
    return EXPERIMENT_FOLDERS.get(experiment, (experiment,))


SUITE_GRIDS = ("figure3-beamrider", *CONTROL_CALIBRATIONS)
"""Built-in grids reached through an experiment's ``[suite_grids]`` (``figure3 --suite beamrider``)."""
DEFAULT_SPACES = "figure3-selected"
"""The grid file whose ``[selection]`` search spaces ``select="train-val"`` uses for a grid without one."""
SELECT_CHOICES = ("paper", "train-val")
ChosenVariant = tuple[str, int, dict[str, Any]]
"""A calibration's chosen variant: its name, its k and its suite options."""


@dataclass(frozen=True)
class Grid:
    experiment: str
    suites: tuple[str, ...]
    methods: tuple[str, ...]
    n_traj: tuple[int, ...]
    n_spurious: tuple[int, ...]
    ablations: tuple[str, ...]
    runs: int
    steps: int
    eval_envs: tuple[str, ...]
    episodes: int = 300
    overrides: tuple[tuple[str, Any], ...] = ()
    method_overrides: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    selection: Selection | None = None
    suite_options: Options = ()
    variants: tuple[tuple[str, Options], ...] = ()
    """(name, suite options) of each variant; empty: the grid's cells have no variant."""

    def __post_init__(self) -> None:
        check_name(self.experiment, "grid field 'experiment'")
        names = [name for name, _ in self.variants]
        for name in names:
            check_name(name, "grid field 'variants': name")
        if len(set(names)) != len(names):
            raise IcilError(f"grid field 'variants' names a variant twice: {names}")
        for name in NAME_LISTS:
            for value in getattr(self, name):
                check_name(value, f"grid field '{name}'")
        for name in ("runs", "episodes", "steps"):
            check_whole(f"grid field '{name}'", getattr(self, name), 1, MAXIMA.get(name))
        unknown = [a for a in self.ablations if a not in ABLATIONS]
        if unknown:
            raise IcilError(f"unknown ablation(s) {unknown}; choose from {', '.join(ABLATIONS)}")
        if any(a != "full" for a in self.ablations) and any(m != "icil" for m in self.methods):
            raise IcilError("ablations switch ICIL's loss terms off; use them with --methods icil only")

    def option_sets(self) -> list[dict[str, Any]]:
        """The suite options of each variant (one set, the grid's, without variants)."""
        variants = self.variants or (("", ()),)
        return [{**dict(self.suite_options), **_without_k(options)} for _, options in variants]

    def variant_ks(self, options: Options) -> tuple[int, ...]:
        """The k values of a variant's cells: its own ``n_spurious``, or the grid's."""
        own = dict(options).get("n_spurious")
        return self.n_spurious if own is None else (own,)

    def cells(self) -> list[Cell]:
        variants = self.variants or (("", ()),)
        return [
            Cell(
                self.experiment,
                suite,
                method,
                n_traj,
                k,
                ablation,
                self.runs,
                self.steps,
                self.episodes,
                self.eval_envs,
                self._method_overrides(method),
                self.selection.for_method(learner_of(method)) if self.selection else None,
                variant,
                tuple(sorted({**dict(self.suite_options), **_without_k(options)}.items())),
            )
            for suite, (variant, options) in itertools.product(self.suites, variants)
            for k, n_traj, method, ablation in itertools.product(
                self.variant_ks(options), self.n_traj, self.methods, self.ablations
            )
        ]

    def _method_overrides(self, method: str) -> Options:
        """The grid's overrides and ``method``'s own (BC's for a column-subset reference row)."""
        own = dict(dict(self.method_overrides).get(learner_of(method), ()))
        return tuple(sorted({**dict(self.overrides), **own}.items()))


def _without_k(options: Options) -> dict[str, Any]:
    """A variant's suite options without its own k (a grid axis, not an option of the suite)."""
    return {key: value for key, value in dict(options).items() if key != "n_spurious"}


def load_grid(
    experiment: str,
    quick: bool = False,
    file: Path | None = None,
    select: str | None = None,
    n_configs: int | None = None,
    oracle: bool | None = None,
    chosen_variant: Callable[[str], ChosenVariant] | None = None,
    **changes: Any,
) -> Grid:
    """The grid of ``experiment`` (or of a TOML ``file``), with ``changes`` (None = keep).

    ``select`` "train-val" makes it a model selection (the file's ``[selection]``, or the default
    search spaces), "paper" drops a file's selection; ``n_configs`` and ``oracle`` change it.
    ``chosen_variant`` reads the variant that a grid's ``variant_from`` names (a path inside the
    results root; ``icil.experiments.run.calibration.choice_reader``), where the grid has one.
    """
    path, values = _read_grid_file(experiment, file)
    own_grid = _suites_own_grid(
        path, values.pop("suite_grids", {}), changes.get("suites"), values.get("suites", ())
    )
    if own_grid is not None:  # e.g. figure3 --suite beamrider: the pixel suite's methods and sizes
        return load_grid(own_grid, quick, None, select, n_configs, oracle, chosen_variant, **changes)
    quick_values = values.pop("quick", {})
    if not isinstance(quick_values, dict):
        raise IcilError(f"{path}: 'quick' must be a table ([quick])")
    tables = (values.pop("selection", None), quick_values.pop("selection", None))
    if quick:
        values.update(quick_values)
    selection, source = _selection(path, tables, quick, select, n_configs, oracle)
    changes = {k: v for k, v in changes.items() if v is not None}
    _check_fields(path, values, changes)
    if "variant_from" in values:
        suites = changes.get("suites") or values.get("suites") or ()
        _use_chosen_variant(path, values, chosen_variant, suites)
        if "variants" in values:
            check_field("variants", values["variants"], f"{path}: the variant of 'variant_from'")
    values.update(changes)
    _freeze_fields(values)
    if selection is not None:
        _check_spaces(selection, values.get("methods", ()), source)
    _check_complete(path, values)
    return Grid(**values, selection=selection)


def _check_fields(path: Path, values: dict[str, Any], changes: dict[str, Any]) -> None:
    """The grid file's fields and the command's ``changes``: known fields, each in its form."""
    # selection: a table of its own, read above; variant_from: read into variants below
    known = {f.name for f in dataclasses.fields(Grid)} - {"selection"} | {"variant_from"}
    unknown = sorted((set(values) | set(changes)) - known)
    if unknown:
        raise IcilError(f"{path}: unknown grid field(s) {', '.join(unknown)}")
    for name, value in values.items():
        check_field(name, value, f"{path}: grid field '{name}'")
    for name, value in changes.items():  # the command's options, named as its flags
        check_field(name, value, "--" + {"suites": "suite"}.get(name, name).replace("_", "-"))


def _freeze_fields(values: dict[str, Any]) -> None:
    """The grid's lists as tuples and its tables as sorted pairs, in place (a grid is hashable)."""
    for name in (*NAME_LISTS, *INT_LISTS):
        if name in values:
            values[name] = tuple(values[name])
    values["overrides"] = tuple(sorted(dict(values.get("overrides", ())).items()))
    values["method_overrides"] = tuple(
        sorted(
            (method, tuple(sorted(fields.items())))
            for method, fields in dict(values.get("method_overrides", ())).items()
        )
    )
    values["suite_options"] = frozen(values.get("suite_options", {}))
    values["variants"] = tuple(
        (v["name"], frozen({k: o for k, o in v.items() if k != "name"})) for v in values.get("variants", ())
    )


def _check_complete(path: Path, values: dict[str, Any]) -> None:
    """Every field a grid needs is set."""
    required = [f.name for f in dataclasses.fields(Grid) if f.default is dataclasses.MISSING]
    missing = [name for name in required if name not in values]
    if missing:
        raise IcilError(
            f"{path}: incomplete grid: field(s) {', '.join(missing)} missing (a grid sets {', '.join(required)})"
        )


def _suites_own_grid(
    path: Path, suite_grids: Any, suites: Sequence[str] | None, listed: Sequence[str] = ()
) -> str | None:
    """The built-in grid that ``suites`` (the --suite option) have in place of this one (a grid's
    ``[suite_grids]`` table: suite -> grid name), or None where they run in this grid. A grid whose
    ``listed`` suites all have grids of their own (the calibration) needs --suite."""
    if not isinstance(suite_grids, dict):
        raise IcilError(f"{path}: 'suite_grids' must be a table of suite = grid name")
    if not suites and listed and set(suite_grids) >= set(listed):
        raise IcilError(
            f"{path}: every suite runs in a grid of its own; give one with --suite ({', '.join(suite_grids)})"
        )
    if not suites or not any(suite in suite_grids for suite in suites):
        return None
    grids = {suite_grids.get(suite) for suite in suites}
    if len(grids) > 1:
        own = ", ".join(f"{suite} ({suite_grids[suite]})" for suite in suites if suite in suite_grids)
        raise IcilError(f"{path}: {own} run in a grid of their own; give them to --suite alone")
    return grids.pop()


def _use_chosen_variant(
    path: Path,
    values: dict[str, Any],
    chosen_variant: Callable[[str], ChosenVariant] | None,
    suites: Sequence[str],
) -> None:
    """Replace ``variant_from`` in a grid's ``values`` by the variant (and its k) that the
    calibration's choice file names; the grid's own ``[suite_options]`` override the variant's
    (``table2-25`` takes the chosen variant with the 25 actions).

    A ``variant_from`` with ``{suite}`` in it reads the choice of the grid's one suite (each control
    suite has its own calibration) into the grid's suite options: the table stays
    ``<experiment>/<suite>/``, the variant's options recorded with every cell."""
    given = [name for name in ("variants", "n_spurious") if name in values]
    if given:
        raise IcilError(f"{path}: '{given[0]}' and 'variant_from' exclude each other (the choice sets both)")
    source = values.pop("variant_from")
    per_suite = "{suite}" in source
    if per_suite:
        if len(suites) != 1:
            raise IcilError(
                f"{path}: each suite has its own calibrated variant; run one suite at a time "
                f"(--suite {' or --suite '.join(suites) or 'cartpole'})"
            )
        source = source.replace("{suite}", suites[0])
    if chosen_variant is None:
        raise IcilError(f"{path}: 'variant_from' needs a reader of the calibration's choice (chosen_variant)")
    name, n_spurious, options = chosen_variant(source)
    if per_suite:
        values["suite_options"] = {**options, **values.get("suite_options", {})}
    else:
        values["variants"] = [{"name": name, **options, **values.get("suite_options", {})}]
    values["n_spurious"] = [n_spurious]


def _read_grid_file(experiment: str, file: Path | None) -> tuple[Path, dict[str, Any]]:
    """The path to name in messages and the parsed TOML of a grid file or a built-in grid."""
    if file is not None:
        path = Path(file)
        if not path.is_file():
            raise IcilError(f"{path}: grid file not found")
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            raise IcilError(f"{path}: not a text file (a grid is TOML)") from None
    else:
        if experiment not in (*EXPERIMENTS, *SUITE_GRIDS):
            raise IcilError(f"unknown experiment '{experiment}'; choose one of: {', '.join(EXPERIMENTS)}")
        path = Path(f"configs/{experiment}.toml")
        text = resources.files("icil.experiments").joinpath(f"configs/{experiment}.toml").read_text()
    try:
        return path, tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise IcilError(f"{path}: not valid TOML ({error})") from None


def _selection(
    path: Path,
    tables: tuple[Any, Any],
    quick: bool,
    select: str | None,
    n_configs: int | None,
    oracle: bool | None,
) -> tuple[Selection | None, Path]:
    """The grid's selection (None: paper defaults) and the file its search spaces come from."""
    if select is not None and select not in SELECT_CHOICES:
        raise IcilError(f"--select {select!r} is unknown; choose {' or '.join(SELECT_CHOICES)}")
    table, quick_table = tables
    if select == "paper" or (table is None and select is None):
        given = [
            flag for flag, value in (("--n-configs", n_configs), ("--oracle", oracle)) if value is not None
        ]
        if given:
            raise IcilError(f"{given[0]} applies to a model selection; add --select train-val")
        return None, path
    if table is None:  # --select on a grid without a search space: the default spaces
        path, defaults = _read_grid_file(DEFAULT_SPACES, None)
        table, quick_table = defaults["selection"], defaults.get("quick", {}).get("selection")
    for name, value in (("selection", table), ("quick.selection", quick_table)):
        if value is not None and not isinstance(value, dict):
            raise IcilError(f"{path}: '{name}' must be a table ([{name}])")
    if quick and quick_table:
        table = _with_quick(table, quick_table, path)
    changes = {"rule": select, "n_configs": n_configs, "oracle": oracle}
    table = {**table, **{k: v for k, v in changes.items() if v is not None}}
    return parse_selection(table, str(path)), path


def _with_quick(table: dict[str, Any], quick_table: dict[str, Any], path: Path) -> dict[str, Any]:
    """``[quick.selection]`` over ``[selection]``: its keys replace, its ``space.<method>`` tables
    replace single fields of that method's space."""
    spaces = {**table.get("space", {})}
    quick_spaces = quick_table.get("space", {})
    if not isinstance(spaces, dict) or not isinstance(quick_spaces, dict):
        raise IcilError(f"{path}: 'space' must hold one table per method, e.g. [selection.space.bc]")
    for method, fields in quick_spaces.items():
        if not isinstance(fields, dict) or not isinstance(spaces.get(method, {}), dict):
            raise IcilError(f"{path}: [quick.selection.space.{method}] must be a table of config fields")
        spaces[method] = {**spaces.get(method, {}), **fields}
    return {**table, **{k: v for k, v in quick_table.items() if k != "space"}, "space": spaces}


def _check_spaces(selection: Selection, methods: Sequence[str], source: Path) -> None:
    from icil.methods import METHODS

    learners = dict.fromkeys(learner_of(m) for m in methods)  # a reference row searches BC's space
    missing = [m for m in learners if m in METHODS and not selection.space(m)]
    if missing:
        raise IcilError(
            f"{source}: [selection] has no search space for {', '.join(missing)}; "
            f"add [selection.space.{missing[0]}]"
        )

"""The form of a grid's fields, as a grid file or a command's options give them: lists where lists
belong, whole numbers within their bounds, safe names, finite numbers, suite options that the grid
does not set with a field of its own; and suite options frozen into a hashable cell field."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

from icil.errors import MAX_RUNS, IcilError
from icil.experiments.spec.cell import Options
from icil.io import check_name

NAME_LISTS = ("suites", "methods", "ablations", "eval_envs")
INT_LISTS = {"n_traj": 1, "n_spurious": 0}  # field: smallest value
_COUNTS = ("runs", "steps", "episodes")
MAXIMA = {"runs": MAX_RUNS}  # a cell's runs are trained together, in memory
_GRID_AXES = {"name": "suites", "n_patients": "n_traj", "n_spurious": "n_spurious"}
"""Suite options a grid sets with its own fields, not in [suite_options] or [[variants]]."""


def check_whole(where: str, value: Any, minimum: int, maximum: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise IcilError(f"{where} must be a whole number, got {value!r}")
    if value < minimum:
        raise IcilError(f"{where} must be at least {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise IcilError(f"{where} must be a whole number from {minimum} to {maximum}, got {value}")


def check_field(name: str, value: Any, where: str) -> None:
    """The form of one grid field: lists where lists belong, whole numbers, safe names."""
    if name in NAME_LISTS or name in INT_LISTS:
        if not isinstance(value, list | tuple):
            raise IcilError(f"{where} must be a list, e.g. {name} = [{json.dumps(value, default=str)}]")
        if not value:
            raise IcilError(f"{where} must not be empty")
        for item in value:
            if name in INT_LISTS:
                check_whole(where, item, INT_LISTS[name])
            else:
                check_name(item, where)
        if len(set(value)) != len(value):
            raise IcilError(f"{where} lists a value twice: {list(value)}")
    elif name in _COUNTS:
        check_whole(where, value, 1, MAXIMA.get(name))
    elif name == "experiment":
        check_name(value, where)
    elif name == "overrides":
        if not isinstance(value, dict):
            raise IcilError(f"{where} must be a table of config fields, e.g. [overrides] batch_size = 32")
        _check_finite(where, value)
    elif name == "suite_options":
        _check_suite_options(value, where)
    elif name == "variants":
        if not isinstance(value, list) or not value or not all(isinstance(v, dict) for v in value):
            raise IcilError(f'{where} must be a list of tables, e.g. [[variants]] name = "shared"')
        for index, variant in enumerate(value):
            options = {k: v for k, v in variant.items() if k != "name"}
            if not isinstance(variant.get("name"), str):
                raise IcilError(f'{where}: variant {index + 1} needs a name, e.g. name = "shared"')
            check_name(variant["name"], f"{where}: variant {index + 1} name")
            own_k = {k: v for k, v in options.items() if k != "n_spurious"}
            if "n_spurious" in options:  # a variant may set its own k (its folder says it: <name>-k<k>)
                check_whole(f"{where}: variant {variant['name']} n_spurious", options["n_spurious"], 0)
            _check_suite_options(own_k, f"{where}: variant {variant['name']}")
    elif name == "variant_from":
        if not isinstance(value, str) or not value:
            raise IcilError(
                f'{where} must be a path inside the results root, e.g. "table2/calibration/choice.json"'
            )
    elif name == "method_overrides":
        if not isinstance(value, dict) or not all(isinstance(v, dict) for v in value.values()):
            raise IcilError(f"{where} must hold one table per method, e.g. [method_overrides.icil]")
        for method, fields in value.items():
            check_name(method, f"{where} method")
            _check_finite(f"{where} [{method}]", fields)


_CONFIG_FORMS = {tuple: "a list of numbers, e.g. [64, 64]", bool: "true or false", str: "a string"}


def check_config_values(config: type, values: dict[str, Any]) -> None:
    """Each value in the form of its config field: one number, string or switch where the field
    holds one, a list of numbers where it holds a list (a config compares its values: a list where
    a number belongs would fail there with Python's own words). Unknown fields are left to the
    config, which names them."""
    defaults = {f.name: f.default for f in dataclasses.fields(config)}
    for name, value in values.items():
        if name not in defaults:
            continue
        kind = type(defaults[name])
        if kind is tuple:
            fits = isinstance(value, str) or (
                isinstance(value, list | tuple) and all(isinstance(v, int | float | str) for v in value)
            )
        else:
            fits = isinstance(value, int | float | str | bool)
        if not fits:
            form = _CONFIG_FORMS.get(kind, "one number")
            raise IcilError(f"config field '{name}' must be {form}, got {json.dumps(value, default=str)}")


def _check_suite_options(value: Any, where: str) -> None:
    """A table of suite options: no option the grid sets with a field of its own, finite numbers."""
    if not isinstance(value, dict):
        raise IcilError(f"{where} must be a table of suite options, e.g. [suite_options] test_p = 0.8")
    for key in value:
        if key in _GRID_AXES:
            raise IcilError(f"{where}: '{key}' is set by the grid field '{_GRID_AXES[key]}'")
    _check_finite(where, value)
    for key, item in value.items():
        if isinstance(item, list):
            _check_finite(f"{where} {key}", dict(enumerate(item)))


def frozen(options: dict[str, Any]) -> Options:
    """Suite options as a sorted tuple, lists as tuples and tables as sorted pairs, at every depth
    (a cell is hashable)."""
    return tuple(sorted((k, _frozen_value(v)) for k, v in options.items()))


def _frozen_value(value: Any) -> Any:
    if isinstance(value, dict):
        return frozen(value)
    if isinstance(value, list):
        return tuple(_frozen_value(v) for v in value)
    return value


def _check_finite(where: str, fields: dict[str, Any]) -> None:
    """TOML allows inf and nan, which no hyperparameter should be."""
    for key, value in fields.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise IcilError(f"{where}: {key} = {value} is not a finite number")

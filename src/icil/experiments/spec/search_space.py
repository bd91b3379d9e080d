"""A grid's model selection as its file states it (the ``[selection]`` table): the rule, the budget
and each method's search space. ``icil.experiments.run.selection`` runs it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from icil.errors import IcilError

RULES = ("train-val",)
"""Selection rules a grid may name; ``paper`` (no search) is the absence of a rule."""
LABELS = ("paper", "train-val", "oracle")
"""Values of the results table's ``selection`` column."""
DISTRIBUTIONS = ("log_uniform", "uniform", "int_uniform", "choice")
_KEYS = {"rule": str, "n_configs": int, "holdout": float, "seed": int, "oracle": bool, "space": dict}


@dataclass(frozen=True)
class Distribution:
    """Where one config field is drawn from: ``kind`` in ``DISTRIBUTIONS`` and its bounds or choices."""

    kind: str
    values: tuple[Any, ...]

    def sample(self, rng: np.random.Generator) -> Any:
        if self.kind == "choice":
            return self.values[int(rng.integers(len(self.values)))]
        low, high = self.values
        if self.kind == "int_uniform":
            return int(rng.integers(low, high + 1))
        if self.kind == "log_uniform":
            value = math.exp(rng.uniform(math.log(low), math.log(high)))
        else:
            value = rng.uniform(low, high)
        return min(max(float(f"{value:.6g}"), low), high)  # 6 digits read well; rounding stays in bounds

    def to_json(self) -> dict[str, list[Any]]:
        return {self.kind: list(self.values)}


Space = tuple[tuple[str, Distribution], ...]


@dataclass(frozen=True)
class Selection:
    """A grid's model selection: the rule, its budget and every method's search space."""

    rule: str = "train-val"
    n_configs: int = 8
    holdout: float = 0.2
    seed: int = 0
    oracle: bool = False
    spaces: tuple[tuple[str, Space], ...] = ()

    def space(self, method: str) -> dict[str, Distribution]:
        return dict(dict(self.spaces).get(method, ()))

    def for_method(self, method: str) -> Selection:
        """This selection with ``method``'s space only (so that a cell's hash ignores the others)."""
        return dataclasses.replace(self, spaces=tuple((m, s) for m, s in self.spaces if m == method))

    def configs(self, method: str) -> list[dict[str, Any]]:
        """The config overrides searched for ``method``: config 0 is the paper's (no override),
        configs 1.. a random search seeded by the grid seed and the method name."""
        rng = np.random.default_rng(method_seed(self.seed, method))
        space = sorted(self.space(method).items())
        drawn = [{name: dist.sample(rng) for name, dist in space} for _ in range(self.n_configs - 1)]
        return [{}, *drawn]

    def search_space_json(self, method: str) -> dict[str, Any]:
        return {name: dist.to_json() for name, dist in sorted(self.space(method).items())}


def method_seed(seed: int, method: str) -> int:
    """A seed for ``method``'s random search from the grid's seed: a stable hash (Python's
    ``hash`` of a string changes between processes)."""
    return int.from_bytes(hashlib.sha256(f"{seed}/{method}".encode()).digest()[:8], "big")


# --------------------------------------------------------------------------- grid file


def parse_selection(table: Mapping[str, Any], source: str) -> Selection:
    """A ``[selection]`` table of the grid file ``source``, every key, method and config field checked."""
    from icil.methods import METHODS

    where = f"{source}: [selection]"
    unknown = sorted(set(table) - set(_KEYS))
    if unknown:
        raise IcilError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(_KEYS)}")
    for key, kind in _KEYS.items():
        value = table.get(key)
        if value is not None and not _is_kind(value, kind):
            raise IcilError(f"{where}: '{key}' must be {_KIND_NAMES[kind]}, got {value!r}")
    rule = table.get("rule", "train-val")
    if rule not in RULES:
        raise IcilError(f"{where}: rule {rule!r} is unknown; choose {', '.join(RULES)}")
    n_configs = table.get("n_configs", 8)
    holdout = float(table.get("holdout", 0.2))
    seed = table.get("seed", 0)
    if n_configs < 1:
        raise IcilError(f"{where}: 'n_configs' must be at least 1, got {n_configs}")
    if not 0 < holdout < 1:
        raise IcilError(f"{where}: 'holdout' must be a fraction between 0 and 1, got {holdout}")
    if not 0 <= seed < 2**32:
        raise IcilError(f"{where}: 'seed' must be a whole number from 0 to {2**32 - 1}, got {seed}")
    spaces = []
    for method, fields in sorted(table.get("space", {}).items()):
        if method not in METHODS:
            raise IcilError(
                f"{source}: [selection.space.{method}]: unknown method; choose from {', '.join(METHODS)}"
            )
        spaces.append((method, _parse_space(method, fields, f"{source}: [selection.space.{method}]")))
    return Selection(rule, n_configs, holdout, seed, bool(table.get("oracle", False)), tuple(spaces))


_KIND_NAMES = {
    str: "a string",
    int: "a whole number",
    float: "a number",
    bool: "true or false",
    dict: "a table",
}


def _is_kind(value: Any, kind: type) -> bool:
    if kind is float:
        return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, kind)


def _parse_space(method: str, fields: Any, where: str) -> Space:
    from icil.methods import get_method

    if not isinstance(fields, dict) or not fields:
        raise IcilError(
            f"{where}: must be a table of config fields, e.g. learning_rate = {{ log_uniform = [1e-4, 1e-2] }}"
        )
    config = get_method(method).Config
    known = {f.name for f in dataclasses.fields(config)}
    space = []
    for name, entry in sorted(fields.items()):
        if name not in known:
            raise IcilError(
                f"{where}: '{name}' is not a config field of {method} ({config.__name__}); "
                f"known fields: {', '.join(sorted(known))}"
            )
        space.append((name, _parse_distribution(entry, f"{where} {name}")))
    return tuple(space)


def _parse_distribution(entry: Any, where: str) -> Distribution:
    if not isinstance(entry, dict) or len(entry) != 1 or next(iter(entry)) not in DISTRIBUTIONS:
        raise IcilError(
            f"{where}: must be one distribution, e.g. {{ log_uniform = [1e-4, 1e-2] }}; "
            f"choose from {', '.join(DISTRIBUTIONS)}, got {entry!r}"
        )
    ((kind, values),) = entry.items()
    if not isinstance(values, list) or not values:
        raise IcilError(f"{where}: {kind} takes a non-empty list, got {values!r}")
    if kind == "choice":
        for value in values:
            if isinstance(value, float) and not math.isfinite(value):
                raise IcilError(f"{where}: choice {value} is not a finite number")
        return Distribution(kind, tuple(values))
    whole = kind == "int_uniform"
    if len(values) != 2 or not all(_is_kind(v, int if whole else float) for v in values):
        what = "two whole numbers" if whole else "two finite numbers"
        raise IcilError(f"{where}: {kind} takes {what} [low, high], got {values!r}")
    low, high = values
    if not low < high:
        raise IcilError(f"{where}: {kind} needs low < high, got [{low}, {high}]")
    if kind == "log_uniform" and low <= 0:
        raise IcilError(f"{where}: log_uniform needs a positive low bound, got {low}")
    return Distribution(kind, (low, high) if whole else (float(low), float(high)))

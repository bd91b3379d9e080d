"""Experiment grids: suite x method x N x (k, ablation), each cell trained over all its runs at once.

A grid comes from a TOML file in ``icil/experiments/configs`` (the paper's values) and any field can
be overridden; ``quick`` applies the file's ``[quick]`` table (a reduced grid for a laptop check).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from icil.errors import IcilError

ABLATIONS: dict[str, dict[str, bool]] = {
    "full": {},
    "no-inv": {"use_inv": False},
    "no-dyn": {"use_dyn": False},
    "no-mi": {"use_mi": False},
    "no-energy": {"use_energy": False},
    "only-pi": {"use_inv": False, "use_dyn": False, "use_mi": False, "use_energy": False},
}
EXPERIMENTS = ("figure3", "ablations", "train-test", "noise", "table2")


@dataclass(frozen=True)
class Cell:
    """One grid cell: a method trained on ``runs`` runs of one suite setting."""

    experiment: str
    suite: str
    method: str
    n_traj: int
    n_spurious: int
    ablation: str
    runs: int
    steps: int
    episodes: int
    eval_envs: tuple[str, ...]
    overrides: tuple[tuple[str, Any], ...] = ()

    @property
    def key(self) -> tuple:
        """What identifies a cell in a results table (with its config hash)."""
        return (self.experiment, self.suite, self.method, self.n_traj, self.n_spurious, self.ablation)

    def method_overrides(self) -> dict[str, Any]:
        return {"steps": self.steps, **ABLATIONS[self.ablation], **dict(self.overrides)}

    def method_config(self) -> dict[str, Any] | None:
        """The method's full config (defaults included); None for a reference row such as the
        clinicians', and for an invalid config (the cell then fails and its row holds the error)."""
        from icil.algorithms import METHODS, get_method

        if self.method not in METHODS:
            return None
        try:
            return get_method(self.method).Config.from_dict(self.method_overrides()).to_dict()
        except IcilError:
            return None

    def config_hash(self) -> str:
        """A hash of everything that determines the cell's numbers (not its wall time), including the
        method's resolved config, so that changing a default makes earlier rows stale."""
        content = {**dataclasses.asdict(self), "method_config": self.method_config()}
        content["overrides"] = sorted(self.method_overrides().items())
        return hashlib.sha256(json.dumps(content, sort_keys=True, default=str).encode()).hexdigest()[:12]

    def label(self) -> str:
        extra = f" k={self.n_spurious}" if self.n_spurious != 3 else ""
        extra += f" {self.ablation}" if self.ablation != "full" else ""
        return f"{self.suite} {self.method} N={self.n_traj}{extra}"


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

    def __post_init__(self) -> None:
        for name in ("runs", "episodes", "steps"):
            if getattr(self, name) < 1:
                raise IcilError(f"grid field '{name}' must be at least 1, got {getattr(self, name)}")
        unknown = [a for a in self.ablations if a not in ABLATIONS]
        if unknown:
            raise IcilError(f"unknown ablation(s) {unknown}; choose from {', '.join(ABLATIONS)}")
        if any(a != "full" for a in self.ablations) and any(m != "icil" for m in self.methods):
            raise IcilError("ablations switch ICIL's loss terms off; use them with --methods icil only")

    def cells(self) -> list[Cell]:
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
                tuple(
                    sorted(
                        {**dict(self.overrides), **dict(dict(self.method_overrides).get(method, ()))}.items()
                    )
                ),
            )
            for suite, k, n_traj, method, ablation in itertools.product(
                self.suites, self.n_spurious, self.n_traj, self.methods, self.ablations
            )
        ]


_LISTS = ("suites", "methods", "n_traj", "n_spurious", "ablations", "eval_envs")


def load_grid(experiment: str, quick: bool = False, file: Path | None = None, **changes: Any) -> Grid:
    """The grid of ``experiment`` (or of a TOML ``file``), with ``changes`` (None = keep)."""
    if file is not None:
        path = Path(file)
        if not path.is_file():
            raise IcilError(f"{path}: grid file not found")
        text = path.read_text()
    else:
        if experiment not in EXPERIMENTS:
            raise IcilError(f"unknown experiment '{experiment}'; choose one of: {', '.join(EXPERIMENTS)}")
        path = Path(f"configs/{experiment}.toml")
        text = resources.files("icil.experiments").joinpath(f"configs/{experiment}.toml").read_text()
    try:
        values = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise IcilError(f"{path}: not valid TOML ({error})") from None
    quick_values = values.pop("quick", {})
    if quick:
        values.update(quick_values)
    values.update({k: v for k, v in changes.items() if v is not None})
    known = {f.name for f in dataclasses.fields(Grid)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise IcilError(f"{path}: unknown grid field(s) {', '.join(unknown)}")
    for name in _LISTS:
        if name in values:
            values[name] = tuple(values[name])
    values["overrides"] = tuple(sorted(dict(values.get("overrides", ())).items()))
    values["method_overrides"] = tuple(
        sorted(
            (method, tuple(sorted(fields.items())))
            for method, fields in dict(values.get("method_overrides", ())).items()
        )
    )
    try:
        return Grid(**values)
    except TypeError as error:
        raise IcilError(f"{path}: incomplete grid ({error})") from None

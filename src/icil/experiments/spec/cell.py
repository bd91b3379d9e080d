"""A grid cell: one method trained over all its runs on one suite setting, and its config hash.

A cell's ``config_hash`` names its rows in a results table (and its curves and configs beside
it): a digest of every field of the cell and of its method's full resolved config (results schema
2, ``icil.experiments.results.results_schema``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from typing import Any

from icil.errors import IcilError
from icil.experiments.spec.search_space import Selection
from icil.suites.pixels import PIXEL_TASKS

ABLATIONS: dict[str, dict[str, bool]] = {
    "full": {},
    "no-inv": {"use_inv": False},
    "no-dyn": {"use_dyn": False},
    "no-mi": {"use_mi": False},
    "no-energy": {"use_energy": False},
    "only-pi": {"use_inv": False, "use_dyn": False, "use_mi": False, "use_energy": False},
}
COLUMN_REFERENCES = {"covariates-only": "covariates", "causal-only": "causal", "spurious-only": "spurious"}
"""Reference rows learnt by BC, with BC's config and search space, on a subset of the observation
columns: ``covariates-only`` (clinical) and ``causal-only`` (control: the state without the copies
and the identifier) ignore the spurious features perfectly, ``spurious-only`` sees nothing else."""
SUBSET_LEARNER = "bc"
Options = tuple[tuple[str, Any], ...]


def learner_of(method: str) -> str:
    """The method that trains ``method``'s cell: BC for a column-subset reference row, else itself."""
    return SUBSET_LEARNER if method in COLUMN_REFERENCES else method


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
    selection: Selection | None = None
    """With a selection, the cell searches its method's space (config 0 = the config above)."""
    variant: str = ""
    """The name of the grid's variant the cell belongs to (empty: the grid has no variants)."""
    suite_options: Options = ()
    """Options of the cell's suite beyond N and k (e.g. the clinical suite's spurious_mechanism)."""

    @property
    def learner(self) -> str:
        """The method trained in this cell: its own, or BC for a column-subset reference row."""
        return learner_of(self.method)

    @property
    def table_folder(self) -> tuple[str, ...]:
        """Folders between the experiment and the suite in the cell's results path."""
        return (f"{self.variant}-k{self.n_spurious}",) if self.variant else ()

    @property
    def key(self) -> tuple:
        """What identifies a cell in a results table (with its config hash)."""
        return (self.experiment, self.suite, self.method, self.n_traj, self.n_spurious, self.ablation)

    def method_overrides(self) -> dict[str, Any]:
        return {"steps": self.steps, **ABLATIONS[self.ablation], **dict(self.overrides)}

    def method_config(self) -> dict[str, Any] | None:
        """The learner's full config (defaults included); None for a reference row read off the data
        (the clinicians'), and for an invalid config (the cell then fails and its row holds the error)."""
        from icil.methods import METHODS, get_method

        if self.learner not in METHODS:
            return None
        try:
            return get_method(self.learner).Config.from_dict(self.method_overrides()).to_dict()
        except IcilError:
            return None

    def config_hash(self) -> str:
        """A hash of everything that determines the cell's numbers (not its wall time): every field
        of the cell and its method's resolved config, so that changing a default makes earlier rows
        stale."""
        content: dict[str, Any] = {"cell": self.as_json(), "method_config": self.method_config()}
        if self.suite in PIXEL_TASKS:  # the pixel expert is still training: new weights, new demonstrations
            from icil.experts.atari import weights_digest

            content["demonstrator"] = weights_digest(self.suite)
        return content_digest(content)

    def as_json(self) -> dict[str, Any]:
        """The cell's fields, every one (an empty ``selection``, ``variant`` or ``suite_options`` too)."""
        return dataclasses.asdict(self)

    def label(self) -> str:
        extra = f" {self.variant}" if self.variant else ""
        extra += f" k={self.n_spurious}" if self.n_spurious != 3 else ""
        extra += f" {self.ablation}" if self.ablation != "full" else ""
        extra += f" {self.selection.rule} x{self.selection.n_configs}" if self.selection else ""
        return f"{self.suite} {self.method} N={self.n_traj}{extra}"


def content_digest(content: dict[str, Any]) -> str:
    """The 12 hex digits that name ``content`` (JSON with sorted keys, SHA-256)."""
    return hashlib.sha256(json.dumps(content, sort_keys=True, default=str).encode()).hexdigest()[:12]

"""What a model-selection cell produced: each searched config's fit and scores, the choice per
run, and the records written beside the results table (``configs.json``, ``search.csv``, curves)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

if TYPE_CHECKING:
    from icil.experiments.spec.cell import Cell
    from icil.policy.trained import Policy


@dataclass
class ConfigFit:
    """One searched config trained on every run's training split."""

    config_id: int
    overrides: dict[str, Any]
    policy: Policy
    history: list[dict[str, Any]]
    val_loglik: np.ndarray  # (runs,)
    train_accuracy: np.ndarray
    heldout_accuracy: np.ndarray


@dataclass
class SearchOutcome:
    """What a selection cell produced: its result rows (evaluate_policy's columns plus
    ``selection``, ``config_id`` and ``val_loglik``), the searched configs and the choices."""

    rows: pd.DataFrame
    fits: list[ConfigFit]
    selected: np.ndarray
    oracle: np.ndarray | None
    test_return: np.ndarray | None  # (configs, runs) normalized test return, with the oracle
    heldout_counts: list[list[int]]
    train_s: float

    def record(self, cell: Cell) -> dict[str, Any]:
        """The search and the choice per run, for ``configs.json``."""
        selection = cell.selection
        return {
            "rule": selection.rule,
            "holdout": selection.holdout,
            "seed": selection.seed,
            "n_configs": selection.n_configs,
            "search_space": selection.search_space_json(cell.learner),
            "configs": [
                {
                    "config_id": fit.config_id,
                    "overrides": fit.overrides,
                    "method_config": fit.policy.method.config.to_dict(),
                }
                for fit in self.fits
            ],
            "heldout_transitions_per_env": self.heldout_counts,
            "val_loglik": [json_floats(fit.val_loglik) for fit in self.fits],
            "selected": self.selected.tolist(),
            "oracle": None if self.oracle is None else self.oracle.tolist(),
            "test_normalized_return": None
            if self.test_return is None
            else [json_floats(r) for r in self.test_return],
        }

    def search_rows(self) -> list[dict[str, Any]]:
        """One row per (config, run) for ``search.csv``."""
        return [
            {
                "config_id": fit.config_id,
                "run": run,
                "val_loglik": fit.val_loglik[run],
                "train_accuracy": fit.train_accuracy[run],
                "heldout_accuracy": fit.heldout_accuracy[run],
                "selected": bool(self.selected[run] == fit.config_id),
                "test_normalized_return": np.nan
                if self.test_return is None
                else self.test_return[fit.config_id, run],
            }
            for fit in self.fits
            for run in range(len(self.selected))
        ]

    def curves(self) -> list[dict[str, Any]]:
        """Each config's training curves (per chunk, per run) and its final held-out scores."""
        return [
            {
                "config_id": fit.config_id,
                "overrides": fit.overrides,
                "history": fit.history,
                "final": {
                    "train_accuracy": json_floats(fit.train_accuracy),
                    "heldout_accuracy": json_floats(fit.heldout_accuracy),
                    "val_loglik": json_floats(fit.val_loglik),
                },
            }
            for fit in self.fits
        ]


def json_floats(values: np.ndarray) -> list[float | None]:
    """Numbers for JSON: a non-finite one (a diverged config) becomes null."""
    return [float(v) if np.isfinite(v) else None for v in np.asarray(values, dtype=np.float64)]

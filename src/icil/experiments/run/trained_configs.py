"""The configs a model-selection cell has trained, kept on disk as each finishes, so that a
stopped cell resumes from the next config with the same numbers."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from icil.errors import IcilError
from icil.experiments.run.search_outcome import ConfigFit
from icil.io import atomic_write

if TYPE_CHECKING:
    from icil.experiments.spec.cell import Cell

FIT_FILE = "fit.json"
"""In a saved config's folder, beside its policy: its scores and curves; written last, so a
folder without it is an unfinished save."""
POLICY_FOLDER = "policy"
TRAINING_FOLDER = "training"
"""In a config's folder while it trains: its training checkpoint; gone once the config is saved."""


def config_folder(saved: Path, config_id: int) -> Path:
    """Where ``fit_search`` keeps config ``config_id`` of a cell whose configs go in ``saved``."""
    return saved / f"config_{config_id}"


def kept_configs(saved: Path) -> int:
    """How many configs ``fit_search`` has finished saving in ``saved``."""
    return sum(1 for _ in saved.glob(f"config_*/{FIT_FILE}")) if saved.is_dir() else 0


def save_config_fit(folder: Path, cell: Cell, fit: ConfigFit) -> None:
    """Keep one trained config in ``folder``: its policy, then its scores and curves. A diverged
    config (non-finite parameters, which a policy file refuses) is not kept: it trains again."""
    if folder.exists():
        shutil.rmtree(folder)  # an unfinished save of this config
    try:
        fit.policy.save(folder / POLICY_FOLDER)
    except IcilError:
        shutil.rmtree(folder, ignore_errors=True)
        return
    record = {
        "config_hash": cell.config_hash(),
        "config_id": fit.config_id,
        "overrides": fit.overrides,
        "history": fit.history,
        "val_loglik": fit.val_loglik.tolist(),
        "train_accuracy": fit.train_accuracy.tolist(),
        "heldout_accuracy": fit.heldout_accuracy.tolist(),
    }
    # Python's json writes and reads NaN, so a restored config is the trained one to the bit
    atomic_write(folder / FIT_FILE, (json.dumps(record, sort_keys=True) + "\n").encode())


def load_config_fit(
    folder: Path | None, cell: Cell, config_id: int, overrides: dict[str, Any]
) -> ConfigFit | None:
    """The config saved in ``folder`` by ``save_config_fit``; None where there is none, where the
    save is unfinished, or where it is another cell's or config's (then it is trained again)."""
    from icil.policy.trained import Policy

    if folder is None or not (folder / FIT_FILE).is_file():
        return None
    try:
        record = json.loads((folder / FIT_FILE).read_text())
        saved_as = (record["config_hash"], record["config_id"], record["overrides"])
        if saved_as != (cell.config_hash(), config_id, overrides):
            return None
        policy = Policy.load(folder / POLICY_FOLDER)
        scores = [
            np.asarray(record[k], dtype=np.float64)
            for k in ("val_loglik", "train_accuracy", "heldout_accuracy")
        ]
        history = record["history"]
    except (OSError, ValueError, KeyError, TypeError, IcilError):
        return None  # unreadable: trained again, and saved over
    val_loglik, train_accuracy, heldout_accuracy = scores
    return ConfigFit(config_id, overrides, policy, history, val_loglik, train_accuracy, heldout_accuracy)

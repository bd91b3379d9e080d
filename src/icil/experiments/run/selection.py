"""Model selection on the training environments only ("training-domain validation", DomainBed,
Gulrajani & Lopez-Paz 2021): the same budget and the same rule for every method.

Each run holds out a fraction of its trajectories from each training environment; every method has
a search space (a grid file's ``[selection.space.<method>]`` tables, read by
``icil.experiments.spec.search_space``) from which ``n_configs`` configs are drawn, config 0 being the
paper's; every config trains on the rest of the data, and each run keeps the config with the
highest held-out action log-likelihood (the mean of log pi(a | x) over each training environment's
held-out transitions, averaged over environments).
The test environment is never read for that choice. The test-environment oracle (per run, the
config with the best test return) is an upper bound, reported only when asked for.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import pandas as pd

from icil.data.transitions import Transitions
from icil.engine.checkpoint import TrainingCheckpoint
from icil.errors import IcilError
from icil.experiments.run.holdout import action_scores, pick, split_holdout
from icil.experiments.run.search_outcome import ConfigFit, SearchOutcome, json_floats
from icil.experiments.run.trained_configs import (
    TRAINING_FOLDER,
    config_folder,
    load_config_fit,
    save_config_fit,
)
from icil.experiments.spec.search_space import LABELS

if TYPE_CHECKING:
    from icil.experiments.spec.cell import Cell
    from icil.policy.trained import Policy
    from icil.suites.control import ControlSuite

TEST_ENV = "test"


class SearchFits(NamedTuple):
    """Every searched config trained on each run's training split, and each run's choice."""

    fits: list[ConfigFit]
    selected: np.ndarray
    heldout_counts: list[list[int]]
    train_s: float


def fit_search(
    cell: Cell, suite: Any, datasets: Sequence[Transitions], saved: Path | None = None
) -> SearchFits:
    """Train ``cell``'s searched configs on each run's training split and select per run on the
    held-out split (never on a test environment). ``datasets[r]`` is run ``r``'s training data;
    ``suite`` (its ``to_json``) is recorded in each policy.

    With ``saved`` (a folder of this cell's alone), each trained config is kept there as it
    finishes and a config found there is read back instead of trained: a cell stopped after
    some of its configs (an hour's work for ICIL) resumes from the next one, with the same numbers.
    The config in training keeps a training checkpoint there too, so it resumes from its last
    save (``icil.engine.checkpoint``) rather than from its first update.
    """
    started = time.perf_counter()
    selection = cell.selection
    # The split depends on the grid seed and the run alone: every method holds out the same trajectories.
    splits = [split_holdout(d, selection.holdout, (selection.seed, r)) for r, d in enumerate(datasets)]
    train, heldout = [s[0] for s in splits], [s[1] for s in splits]
    configs = selection.configs(cell.learner)
    fits = []
    for index, overrides in enumerate(configs):
        folder = None if saved is None else config_folder(saved, index)
        restored = load_config_fit(folder, cell, index, overrides)
        if restored is not None:
            fits.append(restored)
            _report_config(cell, restored, len(configs), f"restored from {folder}")
            continue
        config_started = time.perf_counter()
        checkpoint = None if folder is None else TrainingCheckpoint(folder / TRAINING_FOLDER)
        fits.append(train_config(cell, index, overrides, train, heldout, suite, checkpoint))
        if folder is not None:
            save_config_fit(folder, cell, fits[-1])
        _report_config(
            cell, fits[-1], len(configs), f"trained in {time.perf_counter() - config_started:.0f} s"
        )
    selected = pick(np.stack([f.val_loglik for f in fits]))
    counts = [d.env_counts().tolist() for d in heldout]
    return SearchFits(fits, selected, counts, time.perf_counter() - started)


def _report_config(cell: Cell, fit: ConfigFit, n_configs: int, how: str) -> None:
    """A line per config: a selection cell trains ``n_configs`` of them and can take an hour.
    Printed to stdout, which a sweep's progress bar (or a worker's inherited log) shows as it comes."""
    print(
        f"  {cell.label()}: config {fit.config_id + 1}/{n_configs} {how}, "
        f"held-out log-lik {np.mean(fit.val_loglik):.3f}, accuracy {np.mean(fit.heldout_accuracy):.3f}",
        flush=True,
    )


def search_cell(
    cell: Cell, suite: ControlSuite, datasets: Sequence[Transitions], saved: Path | None = None
) -> SearchOutcome:
    """Train ``cell``'s searched configs on each run's training split, select per run on the held-out
    split, and evaluate the selected policies (and, with ``oracle``, every config) in the cell's
    evaluation environments. ``datasets[r]`` is run ``r``'s demonstrations; ``saved`` as in
    ``fit_search``."""
    if cell.selection.oracle and TEST_ENV not in cell.eval_envs:
        raise IcilError(
            f"the test-environment oracle needs '{TEST_ENV}' in eval_envs; add it, or oracle = false"
        )
    fits, selected, counts, train_s = fit_search(cell, suite, datasets, saved)
    rows, oracle, test_return = evaluate_search(cell, suite, fits, selected)
    return SearchOutcome(rows, fits, selected, oracle, test_return, counts, train_s)


def train_config(
    cell: Cell,
    config_id: int,
    overrides: dict[str, Any],
    train: Sequence[Transitions],
    heldout: Sequence[Transitions],
    suite: Any,
    checkpoint: TrainingCheckpoint | None = None,
) -> ConfigFit:
    """One config, all runs in one ``fit``, scored on the training and held-out splits only;
    ``checkpoint`` as in ``fit``."""
    from icil.engine.training import fit
    from icil.methods import build_method
    from icil.methods.method import DataSpec
    from icil.policy.trained import from_fit

    seeds = list(range(cell.runs))
    learner = build_method(cell.learner, DataSpec.of(train[0]), {**cell.method_overrides(), **overrides})
    policy_phase = learner.phases()[-1].name

    def score_chunk(phase: str, step: int, state: Any) -> dict[str, list[float | None]] | None:
        """Held-out log-likelihood and accuracy, and training accuracy, after each policy chunk."""
        if phase != policy_phase:
            return None
        chunk_policy = from_fit(learner, state, tuple(seeds), {})
        loglik, heldout_accuracy = action_scores(chunk_policy, heldout)
        _, train_accuracy = action_scores(chunk_policy, train)
        scores = (loglik, heldout_accuracy, train_accuracy)
        return dict(zip(CHUNK_SCORES, map(json_floats, scores), strict=True))

    result = fit(learner, train, seeds, on_state=score_chunk, checkpoint=checkpoint)
    # the last chunk's scores are those of the final state
    val_loglik, heldout_accuracy, train_accuracy = (
        np.asarray(result.history[-1][name], dtype=np.float64) for name in CHUNK_SCORES
    )
    policy = from_fit(learner, result.state, tuple(seeds), {"suite": suite.to_json()})
    return ConfigFit(
        config_id, overrides, policy, result.history, val_loglik, train_accuracy, heldout_accuracy
    )


CHUNK_SCORES = ("val_loglik", "heldout_accuracy", "train_accuracy")
"""The scores ``train_config`` adds to each policy chunk of a config's history."""


def evaluate_search(
    cell: Cell, suite: ControlSuite, fits: Sequence[ConfigFit], selected: np.ndarray
) -> tuple[pd.DataFrame, np.ndarray | None, np.ndarray | None]:
    """The ``train-val`` rows (and with ``oracle`` the ``oracle`` rows), the oracle's choice and
    every config's normalized test return (configs x runs; None without the oracle).

    Without the oracle only the selected policy of each run is rolled out; with it every config
    is rolled out in every evaluation environment (the oracle needs each config's test return).
    """
    from icil.evaluation.control import evaluate_policy

    def evaluate(fit: ConfigFit, runs: Sequence[int]) -> pd.DataFrame:
        frame = evaluate_policy(
            _runs_of(fit.policy, runs), suite, envs=cell.eval_envs, episodes=cell.episodes
        )
        return frame.assign(run=[runs[i] for i in frame["run"]], config_id=fit.config_id)

    def chosen(frames: Mapping[int, pd.DataFrame], choice: np.ndarray, label: str) -> pd.DataFrame:
        parts = [frames[c][frames[c]["run"] == run] for run, c in enumerate(choice.tolist())]
        rows = pd.concat(parts, ignore_index=True)
        loglik = [fits[c].val_loglik[r] for c, r in zip(rows["config_id"], rows["run"], strict=True)]
        return rows.assign(selection=label, val_loglik=loglik)

    all_runs = list(range(cell.runs))
    if not cell.selection.oracle:
        frames = {
            c: evaluate(fits[c], [r for r in all_runs if selected[r] == c])
            for c in sorted(set(selected.tolist()))
        }
        return _in_run_order(chosen(frames, selected, "train-val")), None, None
    frames = {fit.config_id: evaluate(fit, all_runs) for fit in fits}
    test_return = np.stack(
        [
            frames[f.config_id][frames[f.config_id]["env"] == TEST_ENV]
            .sort_values("run")["normalized_return"]
            .to_numpy()
            for f in fits
        ]
    )
    oracle = pick(test_return)
    rows = pd.concat(
        [chosen(frames, selected, "train-val"), chosen(frames, oracle, "oracle")], ignore_index=True
    )
    return _in_run_order(rows), oracle, test_return


def _in_run_order(rows: pd.DataFrame) -> pd.DataFrame:
    """Rows by selection, environment and run (as an ordinary cell's: environment, then run)."""
    labels = rows["selection"].map({label: i for i, label in enumerate(LABELS)})
    envs = rows["env"].map({env: i for i, env in enumerate(dict.fromkeys(rows["env"]))})
    return rows.iloc[np.lexsort((rows["run"].to_numpy(), envs.to_numpy(), labels.to_numpy()))].reset_index(
        drop=True
    )


def _runs_of(policy: Policy, runs: Sequence[int]) -> Policy:
    """The policy of ``runs`` only (their parameters and seeds, so each meets its own test env)."""
    import jax

    from icil.policy.trained import Policy

    index = np.asarray(runs)
    params = jax.tree.map(lambda x: x[index], policy.params)
    return Policy(policy.method, params, tuple(policy.seeds[r] for r in runs), policy.info, policy.source)

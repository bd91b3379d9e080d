"""Training curves: ``FitResult.history`` as a table with one row per (chunk, run).

The engine logs, for each chunk of updates and each run, the mean over the chunk's updates of
every metric a method's phase returns: its loss terms and, in a policy phase, ``accuracy`` (the
mini-batch training accuracy). Where a held-out split exists (a model-selection cell, or
``icil train --holdout``) the state at the end of each policy chunk is also scored:
``train_accuracy`` and ``heldout_accuracy`` on the whole training and held-out splits, and
``val_loglik``, the held-out mean log pi(a | x) (see ``holdout.action_scores``).

``icil train`` writes ``history.csv`` beside ``policy.json``; a sweep writes
``curves/<config_hash>.csv`` beside its results table, next to ``curves/<config_hash>.json``
(the same curves with the cell's config); ``icil train --tensorboard DIR`` also logs the scalars
for TensorBoard as the chunks finish.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import pandas as pd

from icil.errors import IcilError
from icil.experiments.run.holdout import action_scores, split_holdout
from icil.io import check_name, resolve_inside, write_csv

if TYPE_CHECKING:  # `icil report` reads curves without loading jax
    from icil.data.transitions import Transitions
    from icil.methods.method import Method, State

HISTORY_FILE = "history.csv"
CURVES_FOLDER = "curves"
SEARCH_FILE = "search.csv"
CHUNK_COLUMNS = ("phase", "step")
SCORE_NAMES = ("val_loglik", "heldout_accuracy", "train_accuracy")
TENSORBOARD_HINT = "pip install 'icil[tensorboard]' (tensorboardX)"


def history_frame(history: Sequence[Mapping[str, Any]], seeds: Sequence[int] | None = None) -> pd.DataFrame:
    """One row per (chunk, run): phase, step, run (and its seed, given ``seeds``), then every metric
    of the history in order of first appearance (empty where a phase does not log it)."""
    rows = []
    for entry in history:
        metrics = {name: values for name, values in entry.items() if name not in CHUNK_COLUMNS}
        n_runs = max((len(values) for values in metrics.values()), default=0)
        for run in range(n_runs):
            ids = {"phase": entry["phase"], "step": entry["step"], "run": run}
            if seeds is not None:
                ids["seed"] = seeds[run]
            rows.append({**ids, **{name: values[run] for name, values in metrics.items()}})
    frame = pd.DataFrame(rows)
    ids = [c for c in frame.columns if c in ("phase", "step", "run", "seed")]
    return frame.astype({c: float for c in frame.columns if c not in ids})  # a null of JSON is NaN


def write_history(directory: Path, history: Sequence[Mapping[str, Any]], seeds: Sequence[int]) -> Path:
    """``directory/history.csv`` (atomically): ``history_frame`` with each run's seed."""
    path = resolve_inside(directory, HISTORY_FILE)
    write_csv(history_frame(history, seeds), path)
    return path


def curves_frame(
    fits: Sequence[Mapping[str, Any]], search_rows: Sequence[Mapping[str, Any]] | None = None
) -> pd.DataFrame:
    """A sweep cell's curves (``CellOutput.curves``) as one table: each trained config's
    ``history_frame`` after its ``config_id`` and ``selected``, true where the run's evaluated
    policy is this config's (per ``search_rows``, a selection cell's; always true without them)."""
    chosen = (
        None if search_rows is None else {(r["config_id"], r["run"]) for r in search_rows if r["selected"]}
    )
    parts = []
    for fit in fits:
        frame = history_frame(fit["history"])
        frame.insert(0, "config_id", fit["config_id"])
        selected = (
            [True] * len(frame) if chosen is None else [(fit["config_id"], r) in chosen for r in frame["run"]]
        )
        frame.insert(1, "selected", selected)
        parts.append(frame)
    return pd.concat(parts, ignore_index=True)


def write_curves_csv(
    folder: Path,
    config_hash: str,
    fits: Sequence[Mapping[str, Any]],
    search_rows: Sequence[Mapping[str, Any]] | None = None,
) -> Path:
    """``folder/curves/<config_hash>.csv`` (atomically, inside ``folder``): ``curves_frame``."""
    path = resolve_inside(folder, CURVES_FOLDER, f"{config_hash}.csv")
    write_csv(curves_frame(fits, search_rows), path)
    return path


def read_curves(folder: Path, config_hash: str) -> pd.DataFrame | None:
    """A cell's curves from ``folder/curves``: its CSV, or for results from before the CSV, the
    JSON (with ``selected`` from ``search.csv``); None if the cell has neither."""
    try:
        check_name(config_hash, "config hash")
    except IcilError:
        return None  # no sweep writes that file (a hash that a CSV reader took for a number, say)
    csv = resolve_inside(folder, CURVES_FOLDER, f"{config_hash}.csv")
    if csv.is_file():
        try:
            return pd.read_csv(csv)
        except (UnicodeDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError) as error:
            raise IcilError(f"{csv}: not a readable curves table ({error}); remove it to skip it") from None
    path = csv.with_suffix(".json")
    if not path.is_file():
        return None
    try:
        fits = json.loads(path.read_text(encoding="utf-8"))["fits"]
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as error:
        raise IcilError(f"{path}: not a readable curves file ({error}); remove it to skip it") from None
    return curves_frame(fits, _search_rows(folder, config_hash) if len(fits) > 1 else None)


def _search_rows(folder: Path, config_hash: str) -> list[dict[str, Any]] | None:
    path = resolve_inside(folder, SEARCH_FILE)
    if not path.is_file():
        return None
    search = pd.read_csv(path, dtype={"config_hash": str})
    return search[search["config_hash"] == config_hash].to_dict("records") or None


def policy_steps(frame: pd.DataFrame) -> pd.Series:
    """Each row's updates counted from the start of the policy phase (a method's last): a policy
    row its step; a row of an earlier phase (ICIL's energy model) at or below 0, its step less the
    updates of that phase and the later ones before the policy's. Every config's policy then starts
    at 0, however long its earlier phases trained."""
    configs = frame.groupby("config_id", sort=False) if "config_id" in frame else [(None, frame)]
    parts = []
    for _, part in configs:
        ends = part.groupby("phase", sort=False)["step"].max()
        before_policy = ends.iloc[:-1].sum()
        parts.append(part["step"] + part["phase"].map(ends.cumsum().shift(fill_value=0)) - before_policy)
    return pd.concat(parts).reindex(frame.index)


# --------------------------------------------------------------------------- recording a fit


class CurveRecorder:
    """The hooks of one ``fit`` that add to its curves: with a held-out split, each policy
    chunk's scores (``on_state``, which ``fit`` adds to the chunk's history); with a TensorBoard
    directory, every run's scalars as each chunk ends (``on_history``), in ``DIR/seed<seed>`` (one
    TensorBoard run per seed) as ``<phase>/<metric>`` against the updates since the start of training.

    Use it as a context manager: it closes the TensorBoard files."""

    def __init__(
        self,
        learner: Method,
        seeds: Sequence[int],
        split: tuple[Transitions, Transitions] | None = None,
        tensorboard: Path | None = None,
    ) -> None:
        self.learner, self.seeds, self.split = learner, tuple(seeds), split
        self.policy_phase = learner.phases()[-1].name
        self.writers = _tensorboard_writers(tensorboard, self.seeds) if tensorboard is not None else []
        self.phase_ends: dict[str, int] = {}

    def on_state(self, phase: str, step: int, state: State) -> dict[str, list[float]] | None:
        """The policy of ``state`` scored on every run's training and held-out splits."""
        if self.split is None or phase != self.policy_phase:
            return None
        from icil.policy.trained import from_fit

        train, heldout = self.split
        policy = from_fit(self.learner, state, self.seeds, {})
        loglik, heldout_accuracy = action_scores(policy, [heldout] * len(self.seeds))
        _, train_accuracy = action_scores(policy, [train] * len(self.seeds))
        values = (loglik, heldout_accuracy, train_accuracy)
        return {n: v.tolist() for n, v in zip(SCORE_NAMES, values, strict=True)}

    def on_history(self, entry: Mapping[str, Any]) -> None:
        """Write the chunk's scalars (and its held-out scores) for TensorBoard."""
        if not self.writers:
            return
        self.phase_ends[entry["phase"]] = entry["step"]
        done = entry["step"] + sum(end for phase, end in self.phase_ends.items() if phase != entry["phase"])
        for run, writer in enumerate(self.writers):
            for name, values in entry.items():
                if name not in CHUNK_COLUMNS:
                    writer.add_scalar(f"{entry['phase']}/{name}", float(values[run]), done)
            writer.flush()

    def __enter__(self) -> CurveRecorder:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        for writer in self.writers:
            writer.close()


def _tensorboard_writers(directory: Path, seeds: Sequence[int]) -> list[Any]:
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise IcilError(f"--tensorboard needs the 'tensorboard' extra: {TENSORBOARD_HINT}") from None
    return [SummaryWriter(str(resolve_inside(directory, f"seed{seed}"))) for seed in seeds]


def split_for_training(
    data: Transitions, fraction: float | None
) -> tuple[Transitions, tuple[Transitions, Transitions] | None]:
    """(the transitions to train on, the (training, held-out) split or None): ``fraction`` of each
    environment's trajectories held out by ``holdout.split_holdout`` with seed 0, the same
    trajectories for every run and method."""
    if fraction is None:
        return data, None
    if not 0 < fraction < 1:
        raise IcilError(f"--holdout must be a fraction between 0 and 1, got {fraction}")
    train, heldout = split_holdout(data, fraction, (0,))
    return train, (train, heldout)

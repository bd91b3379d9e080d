"""``icil.evaluate``: a policy's runs rolled out in a suite's environments, or scored on logged
actions, as a frozen ``Evaluation``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from icil.api.arguments import check_at_least, loaded_policy
from icil.api.console import status
from icil.errors import IcilError
from icil.runtime.backend import use_all_cores

if TYPE_CHECKING:
    from collections.abc import Sequence

    import pandas as pd
    from rich.console import Console

    from icil.data.store import Dataset
    from icil.policy.trained import Policy
    from icil.suites.suite import Suite


@dataclass(frozen=True)
class Evaluation:
    """What ``evaluate`` measured: one row per (run, environment)."""

    rows: pd.DataFrame
    """Returns: ``run, seed, env, episodes, return, return_std, normalized_return, action_match,
    factors`` (the environment's spurious factors). Action matching: ``run, seed, env, acc, auc,
    apr``."""
    method: str
    """The policy's method."""
    on: str
    """The suite rolled out in, or the dataset whose actions were matched."""
    kind: Literal["returns", "action_matching"]
    """``"returns"`` (rollouts in a suite) or ``"action_matching"`` (a dataset's logged actions)."""

    def summary(self) -> pd.DataFrame:
        """Per environment, mean, standard deviation, count and standard error over runs of the
        normalized return (returns) or of the accuracy ``acc`` (action matching)."""
        from icil.evaluation.control import summarize

        return summarize(self.rows, value="normalized_return" if self.kind == "returns" else "acc")


def evaluate(
    policy: Policy | str | Path,
    suite: str | Suite | None = None,
    envs: Sequence[str] = ("train0", "test"),
    episodes: int = 300,
    *,
    data: Dataset | str | Path | None = None,
    out: str | Path | None = None,
    console: Console | None = None,
) -> Evaluation:
    """Roll out every run of a policy in a suite's environments, or score it on logged actions.

    Run ``i`` meets its own test environment (drawn from its seed) and its own episodes, so the
    numbers are those of ``icil evaluate`` and of a sweep's tables for the same policy.

    Args:
        policy: A policy (``train``'s) or a policy directory made by ``icil train``.
        suite: A suite name or object; default: the suite the policy was trained on (a name must
            be that suite's).
        envs: The environments: ``train0``, ``train1``, ``test`` (and ``test-<law>`` of a suite
            with named test laws; a pixel suite's cameras).
        episodes: Episodes (games) per environment and run.
        data: Score action matching (ACC, AUC, APR per environment) on this dataset instead of
            rolling out.
        out: A CSV file to write the rows to, as ``icil evaluate --out`` writes them.
        console: Where a status line shows while the episodes run (default: nothing shown).

    Returns:
        The rows with the method, what was evaluated and the kind of evaluation.
    """
    use_all_cores()
    from icil.io import check_output_file, write_csv

    target = None if out is None else check_output_file(Path(out))
    check_at_least(episodes, "--episodes")
    env_names = list(envs)
    if not env_names:
        raise IcilError(f"--envs names no environment, got {envs!r}")
    loaded = loaded_policy(policy)
    if data is not None:
        evaluation = _action_matching(loaded, data)
    else:
        evaluation = _returns(loaded, suite, env_names, episodes, console)
    if target is not None:
        write_csv(evaluation.rows, target)
    return evaluation


def _returns(
    policy: Policy, suite: str | Suite | None, env_names: list[str], episodes: int, console: Console | None
) -> Evaluation:
    from icil.evaluation.rollouts import evaluate_returns

    chosen = _evaluation_suite(policy, suite)
    if chosen.family == "control":
        policy.check_suite(chosen)  # a pixel suite's description holds only its name and game length
    what = "games per camera" if chosen.family == "pixels" else "episodes"
    with status(console, f"evaluating {policy.n_runs} run(s) x {episodes} {what}"):
        rows = evaluate_returns(policy, chosen, env_names, episodes)
    return Evaluation(rows, policy.method.name, chosen.name, "returns")


def _evaluation_suite(policy: Policy, suite: str | Suite | None) -> Suite:
    """The suite the policy was trained on (``suite`` must agree), or ``suite`` where none is recorded."""
    from icil.suites.suite import make_suite, suite_from_json

    if suite is not None and not isinstance(suite, str):
        return suite  # its options are checked against the recorded ones by check_suite
    stored = policy.info.get("suite")
    if stored:
        chosen = suite_from_json(stored)
        if suite is not None and suite != chosen.name:
            raise IcilError(f"{policy.source} was trained on suite {chosen.name}, not {suite}")
        return chosen
    if suite is not None:
        return make_suite(suite)
    raise IcilError(f"{policy.source} records no suite; pass --suite")


def _action_matching(policy: Policy, data: Dataset | str | Path) -> Evaluation:
    from icil.data.store import Dataset, load_dataset
    from icil.evaluation.control import action_match_table

    dataset = data if isinstance(data, Dataset) else load_dataset(Path(data))
    policy.check_dataset(dataset)
    rows = action_match_table(policy, dataset.transitions)
    return Evaluation(rows, policy.method.name, str(dataset.path), "action_matching")

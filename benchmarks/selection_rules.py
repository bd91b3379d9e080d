"""What does training-domain validation choose, and why? (issue 10: every gap explained)

Reads the committed model-selection sweeps (``results/figure3-selected/<suite>/search.csv`` and
``configs.json``) and, per suite, N and method, sets the rule the protocol uses (the highest held-out
action log-likelihood) beside what explains its choices:

- how the held-out log-likelihood follows the learning rate: the within-run correlation of
  log(learning rate) with held-out log-likelihood over the 8 configs, and the mean rank of the chosen
  config's learning rate (1 = the lowest of the 8);
- whether the held-out score points towards the test environment at all: the within-run
  correlation of held-out log-likelihood with test return over the 8 configs (where the sweep
  rolled every config out). Negative: the configs that fit the training environments best
  transfer worst;
- the same held-out split scored by accuracy instead (the config with the highest held-out accuracy,
  ties broken by log-likelihood). This rule is a diagnostic, computed after the test returns were
  seen: it is reported to show where the two scores of the same split disagree, never to select.

Beside them the test-environment oracle (the upper bound) where the sweep rolled every config out.
Nothing is trained; it takes a second.

    python benchmarks/selection_rules.py --out results/diagnosis  # writes selection_rules.csv and .md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from icil.io import atomic_write, resolve_inside, write_csv
from icil.runtime.backend import use_all_cores

use_all_cores()  # one XLA CPU device per core, before JAX starts

SEARCH_COLUMNS = {
    "method",
    "n_traj",
    "config_hash",
    "config_id",
    "run",
    "val_loglik",
    "heldout_accuracy",
    "train_accuracy",
    "selected",
}


def learning_rates(configs_path: Path) -> dict[tuple[str, int], float]:
    """(config hash, config_id) -> the config's learning rate, from a sweep's ``configs.json``."""
    rates = {}
    for config_hash, entry in json.loads(configs_path.read_text()).items():
        search = entry.get("selection")
        if not search:
            continue  # a paper-default cell
        for config in search["configs"]:
            rate = config["method_config"].get("learning_rate")
            if rate is None:
                raise ValueError(
                    f"{configs_path}: cell {config_hash} config {config['config_id']} has no learning_rate"
                )
            rates[(config_hash, config["config_id"])] = float(rate)
    return rates


def _choices(rows: pd.DataFrame) -> set[tuple[int, float]]:
    return set(zip(rows["run"], rows["val_loglik"].round(9), strict=True))


def current_search(search: pd.DataFrame, results: pd.DataFrame, path: Path) -> pd.DataFrame:
    """The rows of each cell's search whose choices are the table's train-val rows.

    ``search.csv`` keeps the searches of earlier configs of a cell (their rows moved to
    ``superseded.csv``), under other config hashes: the one kept per (method, N) is the search whose
    selected (run, held-out log-likelihood) pairs are those of ``results.csv``."""
    chosen = results[(results["selection"] == "train-val") & (results["env"] == "train0")]
    kept = []
    for (method, n_traj), cell in search.groupby(["method", "n_traj"]):
        rows = chosen[(chosen["method"] == method) & (chosen["n_traj"] == n_traj)]
        matches = [
            part
            for _, part in cell.groupby("config_hash")
            if _choices(part[part["selected"]]) == _choices(rows)
        ]
        if len(matches) != 1:
            raise ValueError(
                f"{path}: {method} N={n_traj}: {len(matches)} searches match the table's choices, not 1"
            )
        kept.append(matches[0])
    return pd.concat(kept, ignore_index=True)


def read_search(root: Path) -> pd.DataFrame:
    """A sweep's current searches (``search.csv``) with each config's learning rate joined on."""
    path = root / "search.csv"
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: not found; run `icil reproduce figure3-selected --suite {root.name}` first"
        )
    search = pd.read_csv(path, dtype={"config_hash": str})
    missing = SEARCH_COLUMNS - set(search.columns)
    if missing:
        raise ValueError(f"{path}: missing columns {sorted(missing)}")
    search = current_search(search, pd.read_csv(root / "results.csv", dtype={"config_hash": str}), path)
    rates = learning_rates(root / "configs.json")
    keys = zip(search["config_hash"], search["config_id"], strict=True)
    search["learning_rate"] = [rates.get(key, np.nan) for key in keys]
    return search


def _within_run_correlation(runs, x: str, y: str) -> float:
    """Mean over runs of the correlation of ``x`` and ``y`` over the configs (NaN where one is constant)."""
    values = [
        np.corrcoef(run[x], run[y])[0, 1] for _, run in runs if run[x].nunique() > 1 and run[y].nunique() > 1
    ]
    return float(np.mean(values)) if values else np.nan


def cell_summary(cell: pd.DataFrame) -> dict[str, float]:
    """One (suite, N, method) cell: the protocol's choice, the accuracy diagnostic and the oracle."""
    cell = cell.assign(log_learning_rate=np.log(cell["learning_rate"]))
    runs = cell.groupby("run")
    by_loglik = cell.loc[runs["val_loglik"].idxmax()]
    by_accuracy = cell.sort_values(["heldout_accuracy", "val_loglik"], ascending=False).groupby("run").head(1)
    lr_rank = runs["learning_rate"].rank(method="min")
    test = "test_normalized_return"
    has_test = test in cell and cell[test].notna().all()
    return {
        "runs": runs.ngroups,
        "test_train_val": by_loglik[test].mean() if has_test else np.nan,
        "test_heldout_accuracy_rule": by_accuracy[test].mean() if has_test else np.nan,
        "test_oracle": runs[test].max().mean() if has_test else np.nan,
        "selected_lr_rank": lr_rank.loc[by_loglik.index].mean(),
        "selected_heldout_accuracy": by_loglik["heldout_accuracy"].mean(),
        "best_heldout_accuracy": runs["heldout_accuracy"].max().mean(),
        "corr_log_lr_val_loglik": _within_run_correlation(runs, "log_learning_rate", "val_loglik"),
        "corr_val_loglik_test": _within_run_correlation(runs, "val_loglik", test) if has_test else np.nan,
        "val_loglik_min": cell["val_loglik"].min(),
        "val_loglik_max": cell["val_loglik"].max(),
        "train_minus_heldout_accuracy": (cell["train_accuracy"] - cell["heldout_accuracy"]).mean(),
    }


def summarise(results: Path, suites: list[str]) -> pd.DataFrame:
    rows = []
    for suite in suites:
        search = read_search(results / suite)
        for (n_traj, method), cell in search.groupby(["n_traj", "method"]):
            rows.append({"suite": suite, "n_traj": n_traj, "method": method, **cell_summary(cell)})
    return pd.DataFrame(rows)


def _score(value: float) -> str:
    return "-" if np.isnan(value) else f"{value:.3f}"


def _signed(value: float) -> str:
    return "-" if np.isnan(value) else f"{value:+.2f}"


def report(table: pd.DataFrame) -> str:
    lines = [
        "# What training-domain validation chooses",
        "",
        "Per cell of `results/figure3-selected`: mean over runs. test: normalized test return of the config "
        "chosen by the protocol's rule (held-out log-likelihood, `train-val`), by held-out accuracy on the "
        "same split (a diagnostic computed after the fact, never used to select) and by the test-environment "
        "oracle (upper bound). lr rank: the chosen config's learning rate among the 8 (1 = lowest). "
        "corr lr: within-run correlation of log(learning rate) and held-out log-likelihood; corr test: of "
        "held-out log-likelihood and test return. acc: held-out "
        "accuracy of the chosen config and the best held-out accuracy among the 8. "
        "Written by `python benchmarks/selection_rules.py`.",
        "",
        "| suite | N | method | test: train-val | test: accuracy rule | test: oracle | corr test | lr rank | corr lr | "
        "acc chosen / best | held-out log-lik range | train - held-out acc |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in table.itertuples():
        lines.append(
            f"| {row.suite} | {row.n_traj} | {row.method} | {_score(row.test_train_val)} | "
            f"{_score(row.test_heldout_accuracy_rule)} | {_score(row.test_oracle)} | {_signed(row.corr_val_loglik_test)} | "
            f"{row.selected_lr_rank:.1f} | "
            f"{_signed(row.corr_log_lr_val_loglik)} | {row.selected_heldout_accuracy:.3f} / "
            f"{row.best_heldout_accuracy:.3f} | {row.val_loglik_min:.2f} to {row.val_loglik_max:.2f} | "
            f"{row.train_minus_heldout_accuracy:.3f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=Path("results/figure3-selected"))
    parser.add_argument("--suites", default="cartpole,acrobot,lunarlander")
    parser.add_argument("--out", type=Path, default=Path("results/diagnosis"))
    args = parser.parse_args()
    table = summarise(args.results, args.suites.split(","))
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(table, resolve_inside(args.out, "selection_rules.csv"))
    atomic_write(resolve_inside(args.out, "selection_rules.md"), report(table).encode())
    print(report(table))


if __name__ == "__main__":
    main()

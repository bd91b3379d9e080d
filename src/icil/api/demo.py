"""The main job: imitation on the CartPole suite, evaluated in a training and the test environment.

Each run ``r`` (seed ``r``) gets its own demonstrations (10 trajectories per training environment)
and its own test environment; all runs of a method train together. Writes ``results.csv``
(one row per method, run and environment) and ``demo.png`` under the output directory.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pandas as pd
from rich.console import Console
from rich.table import Table

from icil.engine.progress import fit_with_progress
from icil.errors import IcilError
from icil.evaluation.control import evaluate_policy, summarize
from icil.io import atomic_write, check_output_directory, resolve_inside, write_csv
from icil.methods import build_method, get_method
from icil.methods.method import DataSpec
from icil.policy.trained import from_fit
from icil.suites.control import get_suite

DEMO_METHODS = ("bc", "icil")
EVAL_ENVS = ("train0", "test")


def run_demo(
    out: Path,
    n_traj: int = 10,
    seeds: int = 3,
    episodes: int = 300,
    steps: int | None = None,
    methods: Sequence[str] = DEMO_METHODS,
    console: Console | None = None,
) -> pd.DataFrame:
    """Train and evaluate ``methods``; returns the per-run rows that it also writes to CSV."""
    out = check_output_directory(out)
    for name, value in (("n_traj", n_traj), ("seeds", seeds), ("episodes", episodes), ("steps", steps)):
        if value is not None and value < 1:
            raise IcilError(f"--{name.replace('_', '-')} must be at least 1, got {value}")
    for name in methods:
        get_method(name)
    console = console or Console()
    started = time.perf_counter()
    suite = get_suite("cartpole")
    run_seeds = list(range(seeds))
    with console.status(f"collecting {n_traj} expert trajectories per training environment for {seeds} runs"):
        datasets = [suite.demonstrations(n_traj, seed) for seed in run_seeds]
    console.print(
        f"demonstrations: {len(datasets[0])} transitions per run ({time.perf_counter() - started:.1f} s)"
    )
    frames = []
    for name in methods:
        overrides = {"steps": steps} if steps is not None else {}
        learner = build_method(name, DataSpec.of(datasets[0]), overrides)
        result = fit_with_progress(learner, datasets, run_seeds, console)
        policy = from_fit(learner, result.state, tuple(run_seeds), {"suite": suite.to_json()})
        with console.status(
            f"evaluating {name}: {seeds} runs x {episodes} episodes in {', '.join(EVAL_ENVS)}"
        ):
            rows = evaluate_policy(policy, suite, envs=EVAL_ENVS, episodes=episodes)
        rows.insert(0, "method", name)
        rows["train_s"] = sum(result.seconds.values())
        frames.append(rows)
        console.print(f"{name}: trained in {rows['train_s'].iloc[0]:.1f} s")
    results = pd.concat(frames, ignore_index=True)
    out.mkdir(parents=True, exist_ok=True)
    table, figure = resolve_inside(out, "results.csv"), resolve_inside(out, "demo.png")
    write_csv(results, table)
    summary = summarize(results, by=("method", "env"))
    _print_table(console, summary, n_traj, seeds, episodes)
    _plot(results, summary, figure, n_traj)
    console.print(f"wrote {table} and {figure} ({time.perf_counter() - started:.0f} s in all)")
    return results


def _print_table(console: Console, summary: pd.DataFrame, n_traj: int, seeds: int, episodes: int) -> None:
    table = Table(
        title="CartPole: normalized return (1 = expert, 0 = random)",
        caption=f"{n_traj} trajectories per training environment; mean ± std over {seeds} runs "
        f"of {episodes} episodes each",
    )
    table.add_column("method")
    envs = list(dict.fromkeys(summary["env"]))
    for env in envs:
        table.add_column(env, justify="right")
    for method, group in summary.groupby("method", sort=False):
        cells = {row["env"]: f"{row['mean']:.3f} ± {row['std']:.3f}" for row in group.to_dict("records")}
        table.add_row(method, *(cells.get(env, "") for env in envs))
    console.print(table)


def _plot(results: pd.DataFrame, summary: pd.DataFrame, path: Path, n_traj: int) -> None:
    methods = list(dict.fromkeys(summary["method"]))
    envs = list(dict.fromkeys(summary["env"]))
    width = 0.8 / len(envs)
    figure, axis = plt.subplots(figsize=(max(5.5, 1.8 + 1.6 * len(methods)), 3.8))
    for j, env in enumerate(envs):
        part = summary[summary["env"] == env].set_index("method").loc[methods]
        positions = [i + (j - (len(envs) - 1) / 2) * width for i in range(len(methods))]
        axis.bar(positions, part["mean"], width, yerr=part["sem"], capsize=3, label=env, alpha=0.8)
        for position, method in zip(positions, methods, strict=True):
            runs = results[(results["method"] == method) & (results["env"] == env)]["normalized_return"]
            axis.scatter([position] * len(runs), runs, color="black", s=8, zorder=3)
    axis.axhline(1.0, color="grey", linestyle="--", linewidth=0.8)
    axis.set_xticks(range(len(methods)), methods)
    axis.set_ylabel("normalized return")
    axis.set_title(
        f"CartPole, {n_traj} trajectories per training env (bars: mean ± s.e.; dots: runs)", fontsize=9
    )
    axis.legend(fontsize=8)
    figure.tight_layout()
    from io import BytesIO

    buffer = BytesIO()
    figure.savefig(buffer, format="png", dpi=120)
    plt.close(figure)
    atomic_write(path, buffer.getvalue())

"""Where does ICIL lose to BC when the spurious features do not hurt BC? (issue 10, item 4)

The test environment differs from training environment 0 in two ways: its spurious factors
(m ~ U(-1, 1)^3 instead of m = 1) and its identifier (2, never seen, instead of 0). For expert states
observed three ways (as train0 records them; train0's factors with the test identifier; the test
factors with train0's identifier), this measures the fraction of states where each run's greedy
action differs from its action on the train0 observation: ``id_only`` and ``factors_only`` split
the test shift (``both``) into its two parts. Beside it: train0 and test returns, the environment
classifier's final accuracy (ICIL), and the same for ICIL variants that change one thing:
``dyn_scale="standardized"`` (L_dyn per dimension in units of its batch variance) and no L_dyn.

    python benchmarks/icil_deficit.py --out results/diagnosis   # writes deficit.csv and deficit.md

Nothing here looks at the test environment to choose anything: every variant is reported.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from icil.engine.training import fit
from icil.envs.rollout import record_episodes
from icil.envs.spurious import SpuriousFeatures
from icil.evaluation.control import evaluate_policy
from icil.experiments.run.suites import demonstrations
from icil.experts import load_expert
from icil.io import atomic_write, resolve_inside, write_csv
from icil.methods import build_method
from icil.methods.method import DataSpec
from icil.policy.trained import Policy, from_fit
from icil.runtime.backend import use_all_cores
from icil.suites.control import get_suite

use_all_cores()  # one XLA CPU device per core, before JAX starts

VARIANTS: dict[str, tuple[str, dict]] = {
    "bc": ("bc", {}),
    "icil": ("icil", {}),
    "icil dyn standardized": ("icil", {"dyn_scale": "standardized"}),
    "icil no L_dyn": ("icil", {"use_dyn": False}),
}
PROBE_SEED = 20_000_000  # apart from the demonstration and evaluation episodes
PROBE_STATES = 2000


def probe_states(suite_name: str) -> np.ndarray:
    """Raw expert states from 10 episodes of the task (the first PROBE_STATES of them)."""
    suite = get_suite(suite_name)
    trajectories = record_episodes(suite.gym_id, load_expert(suite_name).act, 10, PROBE_SEED)
    states = np.concatenate([t.states[:-1] for t in trajectories])
    return states[:PROBE_STATES]


def observed(features: SpuriousFeatures, states: np.ndarray, id_value: float, run: int) -> np.ndarray:
    obs = features.observe(states, np.random.default_rng([PROBE_SEED, run]))
    obs[:, -1] = id_value
    return obs


def flips(policy: Policy, suite, states: np.ndarray) -> pd.DataFrame:
    """Per run: the fraction of probe states whose greedy action changes under each part of the test shift."""
    train0 = suite.env("train0", 0)
    rows = []
    for run, seed in enumerate(policy.seeds):
        test = suite.test_env(seed)
        views = {
            "train0": observed(train0, states, train0.id_value, run),
            "id_only": observed(train0, states, test.id_value, run),
            "factors_only": observed(test, states, train0.id_value, run),
            "both": observed(test, states, test.id_value, run),
        }
        actions = {name: policy.run(run).act(obs[None])[0] for name, obs in views.items()}
        rows.append(
            {
                "run": run,
                **{
                    f"flip_{n}": float((actions[n] != actions["train0"]).mean())
                    for n in views
                    if n != "train0"
                },
            }
        )
    return pd.DataFrame(rows)


def run_variant(suite_name: str, variant: str, args: argparse.Namespace, states: np.ndarray) -> pd.DataFrame:
    suite = get_suite(suite_name)
    method, overrides = VARIANTS[variant]
    seeds = list(range(args.runs))
    datasets = [demonstrations(suite, args.n_traj, run) for run in seeds]
    learner = build_method(method, DataSpec.of(datasets[0]), {"steps": args.steps, **overrides})
    started = time.perf_counter()
    result = fit(learner, datasets, seeds)
    train_s = time.perf_counter() - started
    policy = from_fit(learner, result.state, tuple(seeds), {"suite": suite.to_json()})
    returns = evaluate_policy(policy, suite, envs=("train0", "test"), episodes=args.episodes)
    wide = returns.pivot(index="run", columns="env", values="normalized_return").reset_index()
    table = wide.merge(flips(policy, suite, states), on="run")
    last = result.history[-1] if result.history else {}
    table["env_accuracy"] = last.get("env_accuracy", np.nan)
    table.insert(0, "variant", variant)
    table.insert(0, "suite", suite_name)
    table["train_s"] = round(train_s, 1)
    return table


def report(results: pd.DataFrame, args: argparse.Namespace) -> str:
    columns = ["train0", "test", "flip_id_only", "flip_factors_only", "flip_both", "env_accuracy"]
    lines = [
        "# ICIL's deficit: which part of the test shift moves each method's actions",
        "",
        f"N = {args.n_traj}, {args.runs} runs, {args.steps} updates, {args.episodes} episodes; mean ± s.e. over runs. "
        "train0 / test: normalized return. flip_*: fraction of expert states whose greedy action changes from the "
        "train0 observation when only the identifier (id_only), only the spurious factors (factors_only) or both "
        "take their test values. env_accuracy: ICIL's environment classifier at the end (0.5 = chance).",
        "",
        "| suite | variant | " + " | ".join(columns) + " |",
        "|---|---|" + "---|" * len(columns),
    ]
    for (suite, variant), part in results.groupby(["suite", "variant"], sort=False):
        cells = []
        for column in columns:
            values = part[column].dropna()
            sem = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else np.nan
            cells.append(f"{values.mean():.3f}±{sem:.3f}" if len(values) else "-")
        lines.append(f"| {suite} | {variant} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suites", default="acrobot,lunarlander,cartpole")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--n-traj", type=int, default=10)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("results/diagnosis"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    target = resolve_inside(args.out, "deficit.csv")
    done = pd.read_csv(target) if target.exists() else pd.DataFrame(columns=["suite", "variant"])
    for suite_name in args.suites.split(","):
        states = probe_states(suite_name)
        for variant in args.variants.split(","):
            if ((done["suite"] == suite_name) & (done["variant"] == variant)).any():
                continue  # resumed
            table = run_variant(suite_name, variant, args, states)
            done = pd.concat([done, table], ignore_index=True) if len(done) else table
            write_csv(done, target)
            test = table["test"].mean()
            print(f"{suite_name} {variant}: train0 {table['train0'].mean():.3f} test {test:.3f}", flush=True)
    atomic_write(resolve_inside(args.out, "deficit.md"), report(done, args).encode())
    print(f"wrote {target} and deficit.md")


if __name__ == "__main__":
    main()

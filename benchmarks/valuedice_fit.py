"""Does ValueDICE fit its own training data? (issue 10, item 2)

Trains ValueDICE on CartPole, N = 20 (the figure-3 demonstrations of runs 0, 1, 2, all of them), once per named
config below, and prints one JSON line per config: the actor's training accuracy (greedy action
against the expert's, on the whole training set), and the normalized return of each run in training
environment 0. BC is the yardstick (accuracy about 0.975, return 1.0). Only training data and the
training environment are used.

    python benchmarks/valuedice_fit.py [--configs paper,norm,...] [--episodes 30] [--runs 3]
    python benchmarks/valuedice_fit.py --diagnose norm     # where and why the actor's errors stay
    python benchmarks/valuedice_fit.py --curve "norm actor 1e-4 500k updates"   # how far it must train

``--diagnose`` trains the named ValueDICE config and BC on the same data and asks, on the training
states where ValueDICE's greedy action is not the expert's: how sure the actor is of its wrong
action, whether BC gets those states right (are they ambiguous?), and whether nu prefers the
expert's action there (nu(x, a_E) below nu at the other actions: nu points the actor the right
way and the actor does not follow) or not (nu does not discriminate).

``--curve`` trains each named config and records, after every 1000 updates, each run's training accuracy,
and at ``CHECKPOINTS`` its normalized return in train0; it writes
``<--out>/valuedice_budget.{csv,png}`` (default ``results/diagnosis``; one config's rows replaced per call, the others
kept), with BC's accuracy and return after its 10k updates as the yardstick.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

import icil  # noqa: F401  (before jax: sets the host's device count)
from icil.engine.training import fit
from icil.evaluation.control import evaluate_policy
from icil.experiments.run.suites import demonstrations
from icil.methods import build_method
from icil.methods.method import DataSpec
from icil.policy.trained import from_fit
from icil.runtime.backend import use_all_cores
from icil.suites.control import get_suite

use_all_cores()  # one XLA CPU device per core, before JAX starts

NORM = {"normalize_states": True}
CONFIGS: dict[str, tuple[str, dict]] = {
    "bc": ("bc", {}),
    "paper": ("valuedice", {}),
    "norm": ("valuedice", NORM),
    "norm actor 1e-4": ("valuedice", {**NORM, "actor_learning_rate": 1e-4}),
    "norm actor 1e-3": ("valuedice", {**NORM, "actor_learning_rate": 1e-3}),
    "norm actor 1e-4 30k updates": ("valuedice", {**NORM, "actor_learning_rate": 1e-4, "steps": 30_000}),
    "norm actor 1e-4 100k updates": ("valuedice", {**NORM, "actor_learning_rate": 1e-4, "steps": 100_000}),
    "norm 100k updates": ("valuedice", {**NORM, "steps": 100_000}),
    # the official online budget: about 5e5 updates (1e5 environment steps, 5 updates each)
    "norm 500k updates": ("valuedice", {**NORM, "steps": 500_000}),
    "norm actor 1e-4 500k updates": ("valuedice", {**NORM, "actor_learning_rate": 1e-4, "steps": 500_000}),
    "norm batch 256": ("valuedice", {**NORM, "batch_size": 256}),
    "norm actor 1e-4 batch 256": ("valuedice", {**NORM, "actor_learning_rate": 1e-4, "batch_size": 256}),
    "norm actor 1e-4 nu 1e-4": ("valuedice", {**NORM, "actor_learning_rate": 1e-4, "learning_rate": 1e-4}),
    "norm actor 1e-4 width 256": (
        "valuedice",
        {**NORM, "actor_learning_rate": 1e-4, "hidden_sizes": [256, 256]},
    ),
    "norm actor 1e-4 GP 1": ("valuedice", {**NORM, "actor_learning_rate": 1e-4, "gradient_penalty": 1.0}),
    "norm actor 1e-4 GP 0.1": ("valuedice", {**NORM, "actor_learning_rate": 1e-4, "gradient_penalty": 0.1}),
    "norm actor 1e-4 GP 0": ("valuedice", {**NORM, "actor_learning_rate": 1e-4, "gradient_penalty": 0.0}),
    "norm gamma 0.9": ("valuedice", {**NORM, "gamma": 0.9}),
    "norm gamma 0.5": ("valuedice", {**NORM, "gamma": 0.5}),
    "norm gamma 0": ("valuedice", {**NORM, "gamma": 0.0}),
    "norm orth 0": ("valuedice", {**NORM, "orthogonal_reg": 0.0}),
    "norm actor 1e-4 orth 0": ("valuedice", {**NORM, "actor_learning_rate": 1e-4, "orthogonal_reg": 0.0}),
    "norm tau 0.5": ("valuedice", {**NORM, "gumbel_temperature": 0.5}),
    "norm tau 2": ("valuedice", {**NORM, "gumbel_temperature": 2.0}),
}


def training_accuracy(policy, datasets) -> list[float]:
    """Per run, how often its greedy action is the expert's on its own training set."""
    return [
        float((policy.logits(data.obs)[run].argmax(-1) == data.actions).mean())
        for run, data in enumerate(datasets)
    ]


def measure(name: str, runs: int, episodes: int, suite_name: str) -> dict:
    method_name, config = CONFIGS[name]
    suite = get_suite(suite_name)
    datasets = [demonstrations(suite, 20, run) for run in range(runs)]
    started = time.perf_counter()
    method = build_method(method_name, DataSpec.of(datasets[0]), config)
    result = fit(method, datasets, seeds=list(range(runs)))
    policy = from_fit(method, result.state, tuple(range(runs)), {"suite": suite.to_json()})
    accuracy = training_accuracy(policy, datasets)
    rows = evaluate_policy(policy, suite, envs=("train0",), episodes=episodes)
    return {
        "config": name,
        "training_accuracy": np.round(accuracy, 3).tolist(),
        "train0_normalized_return": rows["normalized_return"].round(3).tolist(),
        "seconds": round(time.perf_counter() - started),
    }


def diagnose(name: str, runs: int, suite_name: str) -> dict:
    import jax
    import jax.numpy as jnp

    from icil.methods.valuedice import normalize

    method_name, config = CONFIGS[name]
    suite = get_suite(suite_name)
    datasets = [demonstrations(suite, 20, run) for run in range(runs)]
    method = build_method(method_name, DataSpec.of(datasets[0]), config)
    greedy_per_chunk = []  # (runs, states) of greedy actions after each chunk of 1000 updates

    def record(phase, step, states):
        chunk = from_fit(method, states, tuple(range(runs)), {})
        greedy_per_chunk.append(
            [np.asarray(chunk.logits(d.obs)[r].argmax(-1)) for r, d in enumerate(datasets)]
        )

    state = fit(method, datasets, seeds=list(range(runs)), on_state=record).state
    bc = build_method("bc", DataSpec.of(datasets[0]), {})
    bc_policy = from_fit(bc, fit(bc, datasets, seeds=list(range(runs))).state, tuple(range(runs)), {})
    policy = from_fit(method, state, tuple(range(runs)), {})
    per_run = []
    for run, data in enumerate(datasets):
        probs = np.asarray(jax.nn.softmax(policy.logits(data.obs)[run]))
        bc_probs = np.asarray(jax.nn.softmax(bc_policy.logits(data.obs)[run]))
        greedy, expert = probs.argmax(-1), np.asarray(data.actions)
        wrong = greedy != expert
        obs = jnp.asarray(data.obs)
        if state.obs_moments is not None:
            moments = jax.tree.map(lambda x, r=run: x[r], state.obs_moments)
            obs = normalize(obs, moments.mean, moments.scale())
        nu_params = jax.tree.map(lambda x, r=run: x[r], state.nu.params)
        eye = jnp.eye(method.spec.n_actions)
        nu = np.stack(
            [
                np.asarray(
                    method.nu_values(
                        nu_params, jnp.concatenate([obs, jnp.broadcast_to(eye[a], (len(obs), len(eye)))], 1)
                    )
                )
                for a in range(len(eye))
            ],
            1,
        )
        rows = np.arange(len(expert))
        # nu is low where the expert's pairs lie and high where the actor's do, and the actor moves
        # towards lower nu: nu points the actor to the expert's action where nu(x, a_E) < nu(x, a)
        other = nu.copy()
        other[rows, expert] = np.inf
        nu_gap = nu[rows, expert] - other.min(-1)  # < 0: nu points to the expert's action
        p_greedy = probs[rows, greedy]
        chunks = np.stack([c[run] for c in greedy_per_chunk])  # (chunks, states)
        errors_per_chunk = chunks != expert
        late = errors_per_chunk[len(chunks) // 2 :]  # the second half of training
        kept = [
            (a & b).sum() / max((a | b).sum(), 1) for a, b in itertools.pairwise(late)
        ]  # Jaccard overlap of the error sets of consecutive chunks
        vote = np.stack(
            [(chunks[len(chunks) // 2 :] == a).sum(0) for a in range(method.spec.n_actions)]
        ).argmax(0)
        per_run.append(
            {
                "accuracy": round(float(1 - wrong.mean()), 3),
                "accuracy_per_chunk": np.round(1 - errors_per_chunk.mean(1), 3).tolist(),
                "error_set_overlap_of_consecutive_late_chunks": round(float(np.mean(kept)), 3),
                "ever_wrong_in_late_chunks": round(float(late.any(0).mean()), 3),
                "accuracy_of_majority_vote_over_late_chunks": round(float((vote == expert).mean()), 3),
                "errors": int(wrong.sum()),
                "actor_p_wrong_median_on_errors": round(float(np.median(p_greedy[wrong])), 3),
                "errors_with_p_wrong_above_0.9": round(float((p_greedy[wrong] > 0.9).mean()), 3),
                "bc_right_on_those_errors": round(float((bc_probs.argmax(-1) == expert)[wrong].mean()), 3),
                "bc_p_expert_median_on_those_errors": round(
                    float(np.median(bc_probs[rows, expert][wrong])), 3
                ),
                "nu_points_to_expert_on_errors": round(float((nu_gap[wrong] < 0).mean()), 3),
                "nu_points_to_expert_where_right": round(float((nu_gap[~wrong] < 0).mean()), 3),
                "nu_gap_median_on_errors": round(float(np.median(nu_gap[wrong])), 4),
                "nu_gap_median_where_right": round(float(np.median(nu_gap[~wrong])), 4),
            }
        )
    return {"config": name, "runs": per_run}


CHECKPOINTS = (10_000, 30_000, 100_000, 200_000, 300_000, 500_000)
"""Updates after which ``--curve`` rolls the actor out in train0 (the grid's 10k-30k, then the
official online budget of about 5e5)."""
CURVE_FILE = "valuedice_budget.csv"


def curve(name: str, runs: int, episodes: int, suite_name: str) -> pd.DataFrame:
    """Training accuracy per 1000 updates and train0 return at ``CHECKPOINTS``, per run."""
    method_name, config = CONFIGS[name]
    suite = get_suite(suite_name)
    datasets = [demonstrations(suite, 20, run) for run in range(runs)]
    method = build_method(method_name, DataSpec.of(datasets[0]), config)
    rows: list[dict] = []
    started = time.perf_counter()

    def record(phase, step, states):
        policy = from_fit(method, states, tuple(range(runs)), {"suite": suite.to_json()})
        returns = [float("nan")] * runs
        if step in CHECKPOINTS or step == method.config.steps:
            returns = evaluate_policy(policy, suite, envs=("train0",), episodes=episodes)[
                "normalized_return"
            ].tolist()
        for run, accuracy in enumerate(training_accuracy(policy, datasets)):
            rows.append(
                {
                    "config": name,
                    "run": run,
                    "updates": step,
                    "training_accuracy": round(accuracy, 4),
                    "train0_normalized_return": returns[run],
                }
            )
        if not np.isnan(returns[0]):
            seconds = time.perf_counter() - started
            print(
                f"{name}: {step} updates, accuracy {[r['training_accuracy'] for r in rows[-runs:]]}, "
                f"train0 {np.round(returns, 3).tolist()} ({seconds:.0f} s)",
                flush=True,
            )

    fit(method, datasets, seeds=list(range(runs)), on_state=record)
    return pd.DataFrame(rows)


def write_curve(frame: pd.DataFrame, out: Path) -> Path:
    """Replace this config's rows in ``out / CURVE_FILE`` and redraw its figure beside it."""
    path = out / CURVE_FILE
    if path.exists():
        kept = pd.read_csv(path)
        frame = pd.concat([kept[~kept["config"].isin(frame["config"])], frame], ignore_index=True)
    out.mkdir(parents=True, exist_ok=True)
    frame.to_csv(path, index=False)
    draw_curve(frame, path.with_suffix(".png"))
    return path


def draw_curve(frame: pd.DataFrame, path: Path) -> None:
    """Accuracy and train0 return against updates (log scale): one colour per config, a line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8), sharex=True)
    configs = [c for c in dict.fromkeys(frame["config"]) if c != "bc"]
    for colour, config in zip(plt.rcParams["axes.prop_cycle"].by_key()["color"], configs, strict=False):
        for run, part in frame[frame["config"] == config].groupby("run"):
            label = config if run == 0 else None
            left.plot(part["updates"], part["training_accuracy"], color=colour, linewidth=0.8, label=label)
            rolled = part.dropna(subset=["train0_normalized_return"])
            right.plot(
                rolled["updates"],
                rolled["train0_normalized_return"],
                "o-",
                color=colour,
                alpha=0.7,
                label=label,
            )
    bc = frame[frame["config"] == "bc"]
    if not bc.empty:
        left.axhline(bc["training_accuracy"].mean(), color="black", linestyle="--", label="BC, 10k updates")
        right.axhline(bc["train0_normalized_return"].mean(), color="black", linestyle="--", label="BC")
    right.axhline(0.9, color="grey", linestyle=":", label="fits (0.9)")
    for axis in (left, right):
        axis.set_xscale("log")
        axis.set_xlabel("updates")
        axis.legend(fontsize=7)
    left.set_ylabel("training accuracy (greedy action = expert's)")
    right.set_ylabel("train0 normalized return (each run)")
    figure.suptitle("ValueDICE on CartPole, N = 20: how many updates it needs to fit", fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def bc_reference(runs: int, episodes: int, suite_name: str) -> pd.DataFrame:
    """BC's accuracy and train0 return after its 10k updates, on the same data."""
    result = measure("bc", runs, episodes, suite_name)
    return pd.DataFrame(
        {
            "config": "bc",
            "run": range(runs),
            "updates": 10_000,
            "training_accuracy": result["training_accuracy"],
            "train0_normalized_return": result["train0_normalized_return"],
        }
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated names from CONFIGS")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--suite", default="cartpole")
    parser.add_argument("--out", type=Path, default=Path("results/diagnosis"), help="--curve writes here")
    parser.add_argument("--diagnose", metavar="CONFIG", help="where and why a ValueDICE config's errors stay")
    parser.add_argument(
        "--curve",
        metavar="CONFIGS",
        help="comma-separated: accuracy and return against the number of updates",
    )
    args = parser.parse_args()
    if args.curve:
        names = args.curve.split(",")
        for name in names:
            if CONFIGS.get(name, ("",))[0] != "valuedice":
                parser.error(f"--curve takes ValueDICE configs from CONFIGS, got {name!r}")
        write_curve(bc_reference(args.runs, args.episodes, args.suite), args.out)
        for name in names:
            path = write_curve(curve(name, args.runs, args.episodes, args.suite), args.out)
        print(f"wrote {path} and {path.with_suffix('.png')}")
        return
    if args.diagnose:
        if CONFIGS.get(args.diagnose, ("",))[0] != "valuedice":
            parser.error(f"--diagnose takes a ValueDICE config from CONFIGS, got {args.diagnose!r}")
        print(json.dumps(diagnose(args.diagnose, args.runs, args.suite)), flush=True)
        return
    for name in args.configs.split(","):
        if name not in CONFIGS:
            parser.error(f"unknown config {name!r}; known: {', '.join(CONFIGS)}")
        print(json.dumps(measure(name, args.runs, args.episodes, args.suite)), flush=True)


if __name__ == "__main__":
    main()

"""Does ValueDICE fit its own training data? (issue 10, item 2)

Trains ValueDICE on CartPole, N = 20 (the figure-3 demonstrations of runs 0, 1, 2, all of them), once per named
config below, and prints one JSON line per config: the actor's training accuracy (greedy action
against the expert's, on the whole training set), and the normalized return of each run in training
environment 0. BC is the yardstick (accuracy about 0.975, return 1.0). Only training data and the
training environment are used.

    python benchmarks/valuedice_fit.py [--configs paper,norm,...] [--episodes 30] [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import icil  # noqa: F401  (before jax: sets the host's device count)
from icil.algorithms import build_method, fit
from icil.algorithms.base import DataSpec
from icil.evaluate import evaluate_policy
from icil.experiments.suites import demonstrations
from icil.policy import from_fit
from icil.suites import get_suite

NORM = {"normalize_states": True}
CONFIGS: dict[str, tuple[str, dict]] = {
    "bc": ("bc", {}),
    "paper": ("valuedice", {}),
    "norm": ("valuedice", NORM),
    "norm actor 1e-4": ("valuedice", {**NORM, "actor_learning_rate": 1e-4}),
    "norm actor 1e-3": ("valuedice", {**NORM, "actor_learning_rate": 1e-3}),
    "norm actor 1e-4 30k updates": ("valuedice", {**NORM, "actor_learning_rate": 1e-4, "steps": 30_000}),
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
}


def measure(name: str, runs: int, episodes: int, suite_name: str) -> dict:
    method_name, config = CONFIGS[name]
    suite = get_suite(suite_name)
    datasets = [demonstrations(suite, 20, run) for run in range(runs)]
    started = time.perf_counter()
    method = build_method(method_name, DataSpec.of(datasets[0]), config)
    result = fit(method, datasets, seeds=list(range(runs)))
    policy = from_fit(method, result.state, tuple(range(runs)), {"suite": suite.to_json()})
    accuracy = [
        float((policy.logits(data.obs)[run].argmax(-1) == data.actions).mean())
        for run, data in enumerate(datasets)
    ]
    rows = evaluate_policy(policy, suite, envs=("train0",), episodes=episodes)
    return {
        "config": name,
        "training_accuracy": np.round(accuracy, 3).tolist(),
        "train0_normalized_return": rows["normalized_return"].round(3).tolist(),
        "seconds": round(time.perf_counter() - started),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated names from CONFIGS")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--suite", default="cartpole")
    args = parser.parse_args()
    for name in args.configs.split(","):
        if name not in CONFIGS:
            parser.error(f"unknown config {name!r}; known: {', '.join(CONFIGS)}")
        print(json.dumps(measure(name, args.runs, args.episodes, args.suite)), flush=True)


if __name__ == "__main__":
    main()

"""Measure each suite's reference returns: R_random and R_expert over 1000 raw-task episodes
(BeamRider: whole games on the upright camera, 100 by default; they are long).

    python benchmarks/reference_returns.py [--tasks cartpole,acrobot,lunarlander,beamrider]
        [--episodes 1000] [--atari-episodes 100]

Prints one JSON line per task and writes benchmarks/reference_returns.json; the numbers are the
constants in src/icil/suites/control.py (TASKS) and src/icil/suites/pixels.py, which the normalized scores use.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from icil.envs.rollout import random_policy, run_episodes
from icil.errors import IcilError
from icil.experts import load_expert
from icil.experts.atari import ATARI_TASKS, load_atari_expert, run_atari_episodes
from icil.runtime.backend import use_all_cores
from icil.suites.control import TASKS

use_all_cores()  # one XLA CPU device per core, before JAX starts


def atari_references(task: str, episodes: int) -> dict:
    """Random play, and the shipped expert where there is one, over ``episodes`` whole games."""
    settings = ATARI_TASKS[task]
    rng = np.random.default_rng(0)
    random = run_atari_episodes(lambda stacks: rng.integers(0, 9, len(stacks)), settings, episodes, seed=0)
    result = {
        "game": settings.game,
        "episodes": episodes,
        "random_mean": round(float(random.returns.mean()), 2),
        "random_std": round(float(random.returns.std()), 2),
        "random_mean_length": round(float(random.lengths.mean()), 1),
    }
    try:
        expert = run_atari_episodes(load_atari_expert(task).act, settings, episodes, seed=0)
    except IcilError as error:  # not trained yet: say so in the record
        return {**result, "expert": str(error)}
    return {
        **result,
        "expert_mean": round(float(expert.returns.mean()), 2),
        "expert_std": round(float(expert.returns.std()), 2),
        "expert_mean_length": round(float(expert.lengths.mean()), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join([*TASKS, *ATARI_TASKS]))
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--atari-episodes", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path(__file__).with_suffix(".json"))
    args = parser.parse_args()
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    for task in args.tasks.split(","):
        started = time.perf_counter()
        if task in ATARI_TASKS:
            results[task] = {**atari_references(task, args.atari_episodes), "seconds": 0.0}
            results[task]["seconds"] = round(time.perf_counter() - started, 1)
            print(json.dumps({"task": task, **results[task]}))
            continue
        info = TASKS[task]
        random = run_episodes(info.gym_id, random_policy(info.n_actions, seed=0), args.episodes, seed=0)
        expert = run_episodes(info.gym_id, load_expert(task).act, args.episodes, seed=0)
        results[task] = {
            "gym_id": info.gym_id,
            "episodes": args.episodes,
            "random_mean": round(float(random.returns.mean()), 2),
            "random_std": round(float(random.returns.std()), 2),
            "expert_mean": round(float(expert.returns.mean()), 2),
            "expert_std": round(float(expert.returns.std()), 2),
            "seconds": round(time.perf_counter() - started, 1),
        }
        print(json.dumps({"task": task, **results[task]}))
    args.out.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()

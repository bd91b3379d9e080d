"""Time one figure-3 cell's evaluation on LunarLander: a 10-run BC policy (N = 10), 300 episodes in
train0 and in the test environment, with every core and with one (``ICIL_CORES``).

    python benchmarks/eval_speed.py [--cores 2,1] [--episodes 300]

Each measurement runs in a fresh process (the core count is read at import). Prints one JSON line
per core count: wall seconds, this process's CPU seconds (its environment workers' are not
counted), and a digest of the returns, which must be the same for every core count.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def _measure(policy_dir: Path, episodes: int) -> dict:
    from icil.evaluation.control import evaluate_policy
    from icil.policy.trained import Policy
    from icil.suites.control import get_suite

    policy = Policy.load(policy_dir)
    started, cpu = time.perf_counter(), time.process_time()
    rows = evaluate_policy(policy, get_suite("lunarlander"), episodes=episodes)
    wall = time.perf_counter() - started
    digest = hashlib.sha256(rows["return"].to_numpy().tobytes()).hexdigest()[:16]
    return {
        "wall_s": round(wall, 1),
        "cpu_s_this_process": round(time.process_time() - cpu, 1),
        "mean_test_return": round(float(rows.loc[rows["env"] == "test", "return"].mean()), 3),
        "returns_digest": digest,
    }


def _train_policy(directory: Path) -> None:
    from icil.engine.training import fit
    from icil.methods import build_method
    from icil.methods.method import DataSpec
    from icil.policy.trained import Policy
    from icil.suites.control import get_suite

    suite = get_suite("lunarlander")
    datasets = [suite.demonstrations(n_traj=10, seed=seed) for seed in range(10)]
    method = build_method("bc", DataSpec.of(datasets[0]), {})
    result = fit(method, datasets, seeds=list(range(10)))
    import jax

    Policy(
        method, jax.vmap(method.policy_params)(result.state), tuple(range(10)), {"suite": suite.to_json()}
    ).save(directory)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cores", default="2,1")
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--policy", type=Path, default=Path("runs/benchmarks/lunarlander-bc-n10"))
    parser.add_argument("--measure", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure:
        print(json.dumps(_measure(args.policy, args.episodes)))
        return
    if not (args.policy / "policy.json").exists():
        _train_policy(args.policy)
    for cores in args.cores.split(","):
        env = {**os.environ, "ICIL_CORES": cores}
        command = [
            sys.executable,
            __file__,
            "--measure",
            "--policy",
            str(args.policy),
            "--episodes",
            str(args.episodes),
        ]
        output = subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout
        print(json.dumps({"cores": int(cores), **json.loads(output.strip().splitlines()[-1])}))


if __name__ == "__main__":
    main()

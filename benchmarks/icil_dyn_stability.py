"""Why ICIL's dynamics loss blows up under its own search, measured on training data only.

In ``results/figure3-selected/cartpole`` some runs of ICIL's searched configs 2, 5 and 7 (learning
rates 3.6e-3 to 9e-3) end with L_dyn at 10 to 1e8 against about 0.001-0.02 for the rest. This
trains those configs (and the paper's, config 0) on CartPole's training demonstrations (N = 10,
runs 0..RUNS-1) with L_dyn on raw observations (the paper's), standardized per dimension
(``dyn_scale``), and with the update's global gradient norm clipped (``grad_clip_norm``), and
prints, per config and remedy, the chunk-mean L_dyn (median and worst over runs at the last
chunk, and the worst over all chunks) and the training-batch accuracy. No test environment is
built or read.

    python benchmarks/icil_dyn_stability.py [--runs 5] [--out results/checks/icil-dyn-stability]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REMEDIES = {
    "raw": {},
    "standardized": {"dyn_scale": "standardized"},
    "clip1": {"grad_clip_norm": 1.0},
    "standardized+clip1": {"dyn_scale": "standardized", "grad_clip_norm": 1.0},
}
CONFIGS = (0, 2, 5, 7)


def measure(config_id: int, remedy: str, runs: int, n_traj: int) -> dict:
    from icil.algorithms import DataSpec, build_method, fit
    from icil.experiments.grid import load_grid
    from icil.experiments.suites import demonstrations
    from icil.suites import get_suite

    searched = load_grid("figure3-selected").selection.configs("icil")[config_id]
    datasets = [demonstrations(get_suite("cartpole"), n_traj, run) for run in range(runs)]
    method = build_method("icil", DataSpec.of(datasets[0]), {**searched, **REMEDIES[remedy]})
    result = fit(method, datasets, seeds=list(range(runs)))
    policy = [h for h in result.history if h["phase"] == "policy"]
    dyn = np.array([h["loss_dyn"] for h in policy])  # (chunks, runs)
    return {
        "config_id": config_id,
        "remedy": remedy,
        "config": {**searched, **REMEDIES[remedy]},
        "final_dyn_median": float(np.median(dyn[-1])),
        "final_dyn_max": float(dyn[-1].max()),
        "worst_chunk_dyn": float(dyn.max()),
        "runs_above_1": int((dyn.max(axis=0) > 1.0).sum()),
        "final_accuracy_mean": float(np.mean(policy[-1]["accuracy"])),
        "train_s": round(sum(result.seconds.values()), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--n-traj", type=int, default=10)
    parser.add_argument("--out", type=Path, default=None, help="folder for results.json and report.md")
    args = parser.parse_args()
    rows = []
    for config_id in CONFIGS:
        for remedy in REMEDIES:
            rows.append(measure(config_id, remedy, args.runs, args.n_traj))
            print(json.dumps(rows[-1]), flush=True)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
        (args.out / "report.md").write_text("\n".join(report(rows, args)) + "\n")


def report(rows: list[dict], args: argparse.Namespace) -> list[str]:
    lines = [
        "# ICIL's dynamics loss under its own search (CartPole, training data only)",
        "",
        f"`python benchmarks/icil_dyn_stability.py --runs {args.runs} --n-traj {args.n_traj}`: searched configs "
        "of `figure3-selected` (0 is the paper's), each trained on the runs' training demonstrations. "
        "L_dyn is the chunk mean (1000 updates) of the training batches; `runs > 1` counts runs whose "
        "chunk-mean L_dyn exceeded 1 at some chunk.",
        "",
        "| config | remedy | final L_dyn median | final L_dyn max | worst chunk L_dyn | runs > 1 | accuracy | train s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['config_id']} | {r['remedy']} | {r['final_dyn_median']:.4g} | {r['final_dyn_max']:.4g} | "
            f"{r['worst_chunk_dyn']:.4g} | {r['runs_above_1']} | {r['final_accuracy_mean']:.3f} | {r['train_s']} |"
        )
    return lines


if __name__ == "__main__":
    main()

"""Does BC-IRM fit its own training data on LunarLander's calibrated variant? (issue 41)

In ``results/calibrated/lunarlander`` BC-IRM at the paper's config (IRMv1's official penalty weight
1e4 from update 100) scores -0.83 in training environment 0, where BC scores 1.0. This trains BC and
BC-IRM variants on the same demonstrations of that variant (N = 20 per training environment, the whole
state copied, k = 8, noise 0.03; 20% of each environment's trajectories held out) and reports, per
variant, the training and held-out accuracy after 10k updates and the normalized return in train0.
Only training data and the training environment are used: no test environment is built.

    python benchmarks/irm_fit.py [--runs 3] [--episodes 20] [--out results/checks/bc-irm-lunarlander-fit]

It writes ``report.md`` and ``fits.csv`` in ``--out`` (a new or empty directory).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

import icil
from icil.data.store import Dataset
from icil.io import atomic_write
from icil.runtime.backend import use_all_cores

use_all_cores()  # one XLA CPU device per core, before JAX starts

VARIANT = {"n_spurious": 8, "copied": list(range(8)), "noise_std": 0.03}
"""results/calibration/lunarlander/choice.json's variant."""

CONFIGS: dict[str, tuple[str, dict[str, Any]]] = {
    "BC": ("bc", {}),
    "BC-IRM, paper (1e4 from update 100)": ("bc-irm", {}),
    "BC-IRM, split estimator": ("bc-irm", {"irm_estimator": "split"}),
    "BC-IRM, batch 512": ("bc-irm", {"batch_size": 512}),
    "BC-IRM, 1e2 from update 500 (DomainBed's defaults)": (
        "bc-irm",
        {"irm_penalty_weight": 100.0, "irm_anneal_steps": 500},
    ),
    "BC-IRM, 1e4 from update 1000": ("bc-irm", {"irm_anneal_steps": 1000}),
    "BC-IRM, 1e4 from update 3000": ("bc-irm", {"irm_anneal_steps": 3000}),
}


def fit_row(
    data: Dataset, label: str, method: str, config: dict[str, Any], runs: int, episodes: int, scratch: Path
) -> dict:
    start = time.perf_counter()
    policy_dir = scratch / f"policy{len(list(scratch.iterdir()))}"
    policy = icil.train(data, method, seeds=list(range(runs)), config=config, holdout=0.2, out=policy_dir)
    last = last_chunk(pd.read_csv(policy_dir / "history.csv"))
    returns = icil.evaluate(policy, envs=("train0",), episodes=episodes).rows["normalized_return"].to_numpy()
    return {
        "config": label,
        "train_accuracy": last["train_accuracy"],
        "heldout_accuracy": last["heldout_accuracy"],
        "ce": last["ce"],
        "train0_mean": float(returns.mean()),
        "train0_se": float(returns.std(ddof=1) / np.sqrt(len(returns))),
        "train0_runs": " ".join(f"{value:.3f}" for value in returns),
        "seconds": time.perf_counter() - start,
    }


def last_chunk(history: pd.DataFrame) -> dict[str, float]:
    """The mean over runs of the last logged chunk of updates (BC logs its cross-entropy as ``loss``)."""
    last = history[history["step"] == history["step"].max()]
    ce = last["ce"] if "ce" in last else last["loss"]
    return {
        "train_accuracy": last["train_accuracy"].mean(),
        "heldout_accuracy": last["heldout_accuracy"].mean(),
        "ce": ce.mean(),
    }


def report(fits: pd.DataFrame, runs: int, episodes: int) -> str:
    lines = [
        "# BC-IRM's fit on LunarLander's calibrated variant",
        "",
        f"`python benchmarks/irm_fit.py --runs {runs} --episodes {episodes}`: N = 20 per training "
        "environment (the whole state copied, k = 8, noise 0.03), 10k updates, 20% of each environment's "
        f"trajectories held out; accuracy of the greedy action, mean over {runs} runs; train0: normalized "
        f"return, mean ± s.e. over runs of {episodes} episodes each. Training data and train0 only.",
        "",
        "| config | training accuracy | held-out accuracy | cross-entropy | train0 | train0 per run | s |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in fits.itertuples():
        lines.append(
            f"| {row.config} | {row.train_accuracy:.3f} | {row.heldout_accuracy:.3f} | {row.ce:.3f} | "
            f"{row.train0_mean:.3f} ± {row.train0_se:.3f} | {row.train0_runs} | {row.seconds:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("results/checks/bc-irm-lunarlander-fit"))
    args = parser.parse_args()
    if args.out.exists() and any(args.out.iterdir()):
        parser.error(f"--out {args.out} is not empty: name a new directory")
    data = icil.collect("lunarlander", 20, seed=0, **VARIANT)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory(dir=args.out) as scratch:  # the policies, removed at the end
        for label, (method, config) in CONFIGS.items():
            rows.append(fit_row(data, label, method, config, args.runs, args.episodes, Path(scratch)))
            print(rows[-1], flush=True)
    fits = pd.DataFrame(rows)
    atomic_write(args.out / "fits.csv", fits.to_csv(index=False).encode())
    atomic_write(args.out / "report.md", report(fits, args.runs, args.episodes).encode())
    print(f"wrote {args.out / 'report.md'}")


if __name__ == "__main__":
    main()

"""A control suite's demonstrations as a dataset: the transitions (``ControlSuite.demonstrations``)
with the manifest that records where they came from (suite, environments, expert, package versions).
"""

from __future__ import annotations

import importlib.metadata
from pathlib import Path
from typing import Any

from icil.data.store import save_dataset
from icil.data.transitions import Transitions
from icil.errors import IcilError
from icil.experts import load_expert
from icil.suites.control import ControlSuite


def collect_dataset(suite: ControlSuite, n_traj: int, seed: int) -> tuple[Transitions, dict[str, Any]]:
    """The suite's demonstrations with the manifest ``collect_to_dir`` saves beside them (suite,
    environments, expert, ``n_traj``, seed, package versions); refused where the suite's stride
    leaves an environment without transitions."""
    transitions = suite.demonstrations(n_traj, seed)
    empty = [
        name for name, count in zip(transitions.env_names, transitions.env_counts(), strict=True) if not count
    ]
    if empty:  # refused before anything is written (a dataset without rows does not load)
        raise IcilError(
            f"suite {suite.name}: stride {suite.stride} (--stride) leaves no transition in environment(s) "
            f"{', '.join(empty)}: each of its {n_traj} episode(s) is shorter than that; use a smaller --stride"
        )
    expert = load_expert(suite.name)
    manifest = {
        "suite": suite.to_json(),
        "environments": {env.name: env.to_json() for env in suite.train_envs()},
        "expert": {
            "task": suite.name,
            **{k: expert.metadata.get(k) for k in ("algo", "mean_return", "gym_id")},
        },
        "n_traj": n_traj,
        "seed": seed,
        "versions": package_versions(),
    }
    return transitions, manifest


def collect_to_dir(suite: ControlSuite, n_traj: int, seed: int, out: Path) -> Path:
    """Collect and save a dataset directory with its manifest."""
    return save_dataset(out, *collect_dataset(suite, n_traj, seed))


def package_versions() -> dict[str, str]:
    names = ("icil", "jax", "flax", "optax", "numpy", "gymnasium")
    return {name: importlib.metadata.version(name) for name in names}

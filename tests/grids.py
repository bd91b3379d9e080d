"""Tiny experiment grids for tests (a few updates and episodes of BC on CartPole), as TOML text, and
results tables written by hand."""

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from icil.experiments.results.results_schema import write_schema
from icil.experiments.results.results_table import ALL_COLUMNS, SELECTION_COLUMNS


def write_table(rows: pd.DataFrame | Sequence[dict[str, Any]], path: Path) -> Path:
    """``rows`` as a results table at ``path``, as a sweep writes one: every column (a row without
    the model-selection ones is a paper-default row), then a caller's own, and the folder's results
    schema."""
    records = rows.to_dict("records") if isinstance(rows, pd.DataFrame) else list(rows)
    own = [c for c in dict.fromkeys(k for r in records for k in r) if c not in ALL_COLUMNS]
    frame = pd.DataFrame([{**SELECTION_COLUMNS, **r} for r in records], columns=[*ALL_COLUMNS, *own])
    path.parent.mkdir(parents=True, exist_ok=True)
    frame.to_csv(path, index=False)
    write_schema(path.parent)
    return path


def tiny_grid_toml(
    experiment: str = "figure3",
    n_traj: Sequence[int] = (1,),
    runs: int = 1,
    episodes: int = 2,
    steps: int = 30,
    eval_envs: Sequence[str] = ("test",),
) -> str:
    return f"""
experiment = "{experiment}"
suites = ["cartpole"]
methods = ["bc"]
n_traj = {json.dumps(list(n_traj))}
n_spurious = [3]
ablations = ["full"]
runs = {runs}
episodes = {episodes}
steps = {steps}
eval_envs = {json.dumps(list(eval_envs))}
"""

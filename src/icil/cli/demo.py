"""``icil demo``: BC and ICIL on CartPole in one command."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from icil.cli.console import console
from icil.cli.values import check_runs


def demo(
    out: Annotated[Path, typer.Option(help="output directory")] = Path("runs/demo"),
    n_traj: int = 10,
    seeds: int = 3,
    episodes: int = 300,
    steps: Annotated[int | None, typer.Option(help="updates per method (default 10k)")] = None,
) -> None:
    """BC and ICIL on CartPole: 10 trajectories per training environment, 3 runs."""
    from icil.api.demo import run_demo

    check_runs(seeds, "--seeds")
    run_demo(out, n_traj=n_traj, seeds=seeds, episodes=episodes, steps=steps, console=console)

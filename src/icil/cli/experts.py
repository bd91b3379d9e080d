"""``icil experts train`` and ``icil experts evaluate``: the expert policies that collect demonstrations."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from icil.api.arguments import check_seed
from icil.cli.console import console
from icil.cli.help_texts import EXPERT_TASKS
from icil.cli.values import check_at_least
from icil.errors import IcilError

ATARI_EXPERTS = ("beamrider",)


def experts_train(
    task: Annotated[str, typer.Argument(help=EXPERT_TASKS)],
    algo: Annotated[str, typer.Option(help="ppo or dqn (rl-zoo3 hyperparameters; beamrider: ppo)")] = "ppo",
    seed: int = 0,
    timesteps: Annotated[
        int | None, typer.Option(help="override rl-zoo3's n_timesteps (beamrider: agent steps, 10M)")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="directory (default: the shipped expert's)")] = None,
    checkpoint: Annotated[
        Path, typer.Option(help="beamrider: the run's checkpoint and learning curve; resumed if there")
    ] = Path("results/experts/beamrider"),
    minutes: Annotated[
        float | None, typer.Option(help="beamrider: stop after this many minutes (checkpointed, resumable)")
    ] = None,
) -> None:
    """Train an expert (control tasks: the 'experts' extra; beamrider: the 'atari' extra), export it."""
    from icil.io import check_output_directory

    check_seed(seed)
    check_at_least(timesteps, "--timesteps")
    if out is not None:
        check_output_directory(out)
    if task in ATARI_EXPERTS:
        _train_atari_expert(task, algo, seed, timesteps, out, checkpoint, minutes)
        return
    from icil.experts import train_expert

    directory = train_expert(task, algo=algo, seed=seed, out=out, timesteps=timesteps)
    console.print(f"expert written to {directory}")


def _train_atari_expert(
    task: str,
    algo: str,
    seed: int,
    timesteps: int | None,
    out: Path | None,
    checkpoint: Path,
    minutes: float | None,
) -> None:
    from icil.engine.progress import progress_bar
    from icil.experts.atari import WEIGHTS_ROOT
    from icil.experts.ppo_atari import PPOSettings, train_atari_ppo

    if algo != "ppo":
        raise IcilError(f"the {task} expert is trained with ppo only, got --algo {algo}")
    if minutes is not None and minutes <= 0:
        raise IcilError(f"--minutes must be positive, got {minutes}")
    settings = PPOSettings(seed=seed, **({"total_steps": timesteps} if timesteps else {}))
    with progress_bar(f"{task} PPO", total=settings.total_steps) as advance:

        def on_update(row: dict) -> None:
            advance(row["env_steps"], f"score {row['score_mean100']} · {row['steps_per_s']:.0f} steps/s")

        row = train_atari_ppo(
            task,
            checkpoint,
            settings,
            budget_s=None if minutes is None else 60 * minutes,
            export_to=out or WEIGHTS_ROOT / task,
            on_update=on_update,
        )
    console.print(
        f"{task}: {row.get('env_steps', 0):,} of {settings.total_steps:,} steps, mean score of the last 100 games "
        f"{row.get('score_mean100')}; checkpoint in {checkpoint}, expert written to {out or WEIGHTS_ROOT / task}"
    )


def experts_evaluate(
    task: Annotated[str, typer.Argument(help=EXPERT_TASKS)],
    episodes: int = 100,
    seed: int = 0,
) -> None:
    """Mean return of the shipped expert on the raw task (beamrider: whole games, upright camera);
    the last line is the mean."""
    check_at_least(episodes, "--episodes")
    check_seed(seed)
    if task in ATARI_EXPERTS:
        from icil.experts.atari import evaluate_atari_expert

        result = evaluate_atari_expert(task, episodes=episodes, seed=seed)
    else:
        from icil.experts import evaluate_expert

        result = evaluate_expert(task, episodes=episodes, seed=seed)
    console.print(
        f"{task}: {episodes} episodes, return {result.returns.mean():.2f} ± {result.returns.std():.2f}"
    )
    print(f"{result.returns.mean():.4f}")

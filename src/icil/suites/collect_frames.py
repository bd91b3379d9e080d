"""Expert demonstrations on pixels: games played by the expert on the upright camera, recorded
through each training environment's rotated camera (paper section 5.1, BeamRider)."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from icil.data.frames import EpisodeFrames, FrameTransitions
from icil.envs.rotated import AtariGames, AtariSettings, FrameStack
from icil.errors import IcilError

StackActFn = Callable[[np.ndarray], np.ndarray]
"""Maps frame stacks ``(n, 4, 84, 84)`` uint8 to integer actions ``(n,)``."""


def record_games(
    act: StackActFn,
    settings: AtariSettings,
    degrees: float,
    seeds: np.ndarray,
    max_steps: int | None = None,
) -> list[dict[str, np.ndarray]]:
    """One game per seed, in lockstep: ``act`` sees the upright camera, the record keeps the
    camera rotated ``degrees``. A game stops at game over, the frame limit or ``max_steps``."""
    games = AtariGames(len(seeds), degrees, settings)
    seen, upright = games.reset(seeds)
    stacks = FrameStack(len(seeds))
    upright_stacks = stacks.reset(upright)
    records = [{"frames": [seen[i].copy()], "actions": [], "rewards": []} for i in range(len(seeds))]
    running = np.ones(len(seeds), dtype=bool)
    terminated_at = np.zeros(len(seeds), dtype=bool)
    actions = np.zeros(len(seeds), dtype=np.int64)
    steps = 0
    while running.any() and (max_steps is None or steps < max_steps):
        actions[running] = np.asarray(act(upright_stacks[running]))
        seen, upright, rewards, terminated, truncated = games.step(actions, running)
        for i in np.flatnonzero(running):
            records[i]["frames"].append(seen[i].copy())
            records[i]["actions"].append(int(actions[i]))
            records[i]["rewards"].append(float(rewards[i]))
        terminated_at |= running & terminated
        running &= ~(terminated | truncated)
        upright_stacks = stacks.push(upright, running)
        steps += 1
    return [
        {
            "frames": np.stack(r["frames"]),
            "actions": np.asarray(r["actions"], dtype=np.int64),
            "rewards": np.asarray(r["rewards"]),
            "terminated": bool(terminated_at[i]),
        }
        for i, r in enumerate(records)
    ]


def collect_frame_demonstrations(
    act: StackActFn,
    settings: AtariSettings,
    cameras: Mapping[str, float],
    n_traj: int,
    seed: int,
    n_actions: int,
    max_steps: int | None = None,
) -> FrameTransitions:
    """``n_traj`` expert games in each environment of ``cameras`` (name -> rotation in degrees).

    Game ``j`` of environment ``e`` is seeded from ``(seed, e, j)``, so a run's trajectories differ
    from another run's, and the first ``n`` games are the same whatever ``n_traj`` is.
    """
    if n_traj < 1:
        raise IcilError(f"n_traj must be at least 1, got {n_traj}")
    builders = []
    for env_id, degrees in enumerate(cameras.values()):
        seeds = np.array(
            [np.random.SeedSequence([seed, env_id, j]).generate_state(1)[0] for j in range(n_traj)]
        )
        builder = EpisodeFrames()
        for episode, game in enumerate(record_games(act, settings, degrees, seeds, max_steps)):
            builder.add_episode(
                game["frames"],
                game["actions"],
                game["rewards"],
                env_id,
                episode,
                terminated=game["terminated"],
                truncated=not game["terminated"],
            )
        builders.append(builder.build(tuple(cameras), n_actions))
    return FrameTransitions.concatenate(builders)

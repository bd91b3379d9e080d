"""Evaluation of policies on pixels: whole games through each environment's camera.

Run ``i`` (seed ``s_i``) plays ``episodes`` games in each named environment, seeded from ``s_i``
alone (the same offset as ``icil.evaluate``), while the shipped expert acts on the upright camera of
the same emulator states: the result's ``action_match`` is the fraction of steps where the policy
took the expert's action. Returns are normalized once the suite has its expert reference.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from icil.errors import IcilError
from icil.evaluate import EVAL_SEED_OFFSET
from icil.experts.atari import load_atari_expert, run_atari_episodes
from icil.pixel_suite import PixelSuite
from icil.policy import Policy


def evaluate_frame_policy(
    policy: Policy, suite: PixelSuite, envs: Sequence[str] = ("train0", "test"), episodes: int = 30
) -> pd.DataFrame:
    """Game scores of each run's policy in each environment, one row per (run, environment)."""
    if not policy.method.spec.is_frames:
        raise IcilError(f"{policy.source} acts on vectors; evaluate it with icil.evaluate.evaluate_policy")
    if episodes < 1:
        raise IcilError(f"episodes must be at least 1, got {episodes}")
    cameras = {env: suite.camera(env) for env in envs}  # an unknown environment fails before any game
    expert = load_atari_expert(suite.name)
    trained_steps = expert.metadata.get("env_steps")
    reference = suite.task.expert_reference(trained_steps)
    rows = []
    for run, seed in enumerate(policy.seeds):
        one = policy.run(run)
        first_game = int(
            np.random.SeedSequence([seed, EVAL_SEED_OFFSET]).generate_state(1)[0] % EVAL_SEED_OFFSET
        )
        for env, degrees in cameras.items():
            result = run_atari_episodes(
                lambda stacks, one=one: one.act(stacks)[0],
                suite.game_settings(expert.settings),
                episodes,
                first_game,
                degrees,
                expert.act,
            )
            mean = float(result.returns.mean())
            rows.append(
                {
                    "run": run,
                    "seed": seed,
                    "env": env,
                    "episodes": episodes,
                    "return": mean,
                    "return_std": float(result.returns.std()),
                    "normalized_return": float(suite.normalize(mean, trained_steps))
                    if reference is not None
                    else float("nan"),
                    "action_match": float(result.action_match.mean()),
                    "camera_degrees": degrees,
                }
            )
    return pd.DataFrame(rows)

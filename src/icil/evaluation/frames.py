"""Evaluation of policies on pixels: whole games through each environment's camera.

Run ``i`` (seed ``s_i``) plays ``episodes`` games in each named environment, seeded from ``s_i``
alone (the same offset as ``icil.evaluate``), while the shipped expert acts on the upright camera of
the same emulator states: the result's ``action_match`` is the fraction of steps where the policy
took the expert's action. Returns are normalized once the suite has its expert reference.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from icil.errors import IcilError
from icil.evaluation.control import EVAL_SEED_OFFSET
from icil.experts.atari import load_atari_expert, run_atari_episodes
from icil.io import atomic_write
from icil.policy.trained import Policy
from icil.suites.pixels import PixelSuite


def evaluate_frame_policy(
    policy: Policy,
    suite: PixelSuite,
    envs: Sequence[str] = ("train0", "test"),
    episodes: int = 30,
    saved: Path | None = None,
) -> pd.DataFrame:
    """Game scores of each run's policy in each environment, one row per (run, environment).

    With ``saved`` (a folder of this evaluation's alone), each row is kept there as its games end
    and a row found there for the same run's parameters, camera and games is read back instead of
    played: an evaluation stopped after some of its runs (up to an hour each here) resumes."""
    if not policy.method.spec.is_frames:
        raise IcilError(
            f"{policy.source} acts on vectors; evaluate it with icil.evaluation.control.evaluate_policy"
        )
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
        params = _params_digest(one)
        for env, degrees in cameras.items():
            key = _row_key(params, suite, episodes, first_game, degrees, trained_steps)
            kept = _kept_row(saved, run, env, key)
            if kept is not None:
                rows.append(kept)
                continue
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
            _keep_row(saved, run, env, key, rows[-1])
    return pd.DataFrame(rows)


def _params_digest(one: Policy) -> str:
    """SHA-256 of one run's parameters: a kept row is read back only for the policy that played it."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(one.params):
        digest.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return digest.hexdigest()


def _row_key(params: str, suite: PixelSuite, episodes: int, first_game: int, degrees: float, steps) -> str:
    """What a row's games depend on: the run's parameters, the suite, the games and the expert."""
    described = [suite.to_json(), episodes, first_game, degrees, steps, params]
    return hashlib.sha256(json.dumps(described, sort_keys=True, default=str).encode()).hexdigest()


def _row_file(saved: Path, run: int, env: str) -> Path:
    return saved / f"run{run}_{env}.json"


def _kept_row(saved: Path | None, run: int, env: str, key: str) -> dict | None:
    if saved is None:
        return None
    try:
        kept = json.loads(_row_file(saved, run, env).read_text())
        return dict(kept["row"]) if kept["key"] == key else None
    except (OSError, ValueError, KeyError, TypeError):
        return None  # none, unreadable or another evaluation's: played again, and saved over


def _keep_row(saved: Path | None, run: int, env: str, key: str, row: dict) -> None:
    if saved is not None:
        # Python's json writes and reads NaN (a return not normalized yet), so the row comes back as it was
        atomic_write(_row_file(saved, run, env), (json.dumps({"key": key, "row": row}) + "\n").encode())

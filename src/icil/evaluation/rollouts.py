"""A policy's returns in any suite that has them: one entry for the control and the pixel suites."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from icil.errors import IcilError
from icil.policy.trained import Policy
from icil.suites.suite import Suite


def evaluate_returns(
    policy: Policy, suite: Suite, envs: Sequence[str], episodes: int, saved: Path | None = None
) -> pd.DataFrame:
    """Each run's returns in each environment of ``envs``, one row per (run, environment): rollouts
    of a control suite (``icil.evaluation.control``) or whole games of a pixel suite
    (``icil.evaluation.frames``, which keeps finished rows in ``saved``). A control row's ``factors`` are the
    environment's spurious factors, a pixel row's ``camera_degrees`` its camera's rotation."""
    unknown = [name for name in envs if name not in suite.env_names]
    if unknown:
        raise IcilError(
            f"suite {suite.name} has no environment '{unknown[0]}'; choose {', '.join(suite.env_names)}"
        )
    if suite.family == "control":
        from icil.evaluation.control import evaluate_policy

        return evaluate_policy(policy, suite, envs=envs, episodes=episodes)
    if suite.family == "pixels":
        from icil.evaluation.frames import evaluate_frame_policy

        return evaluate_frame_policy(policy, suite, envs=envs, episodes=episodes, saved=saved)
    raise IcilError(
        f"suite {suite.name} has no returns: it is scored by action matching on its held-out hospital"
    )

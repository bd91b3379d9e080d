"""The pixel suite (paper section 5.1, appendix E): BeamRider seen through a turned camera.

Training environment 0 turns the camera 10 degrees to the left (counter-clockwise), training
environment 1 10 degrees to the right; the test environment is the upright camera, the same for
every run. The game, the expert and the preprocessing are the same everywhere
(``icil.envs.rotated``): only the camera changes, so a policy that keys on how the screen is turned
rather than on the game is what the suite catches.

Scores are normalized by ``(R - R_random) / (R_expert - R_random)`` with both references measured
here over whole games on the upright camera (``benchmarks/reference_returns.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from icil.envs.rotated import AtariSettings
from icil.errors import IcilError
from icil.frame_data import FRAME_SHAPE, STACK


@dataclass(frozen=True)
class PixelTask:
    settings: AtariSettings
    n_actions: int
    random_return: float
    expert_return: float | None
    """None until the shipped expert is trained and measured."""


# R_random: uniformly random actions, 100 whole games, seeds 0..99, measured by
# `python benchmarks/reference_returns.py --tasks beamrider` (benchmarks/reference_returns.json).
PIXEL_TASKS: dict[str, PixelTask] = {
    "beamrider": PixelTask(
        AtariSettings(game="beam_rider"), n_actions=9, random_return=371.36, expert_return=None
    ),
}

CAMERAS: dict[str, float] = {"train0": 10.0, "train1": -10.0, "test": 0.0}
"""Environment name -> camera rotation in degrees (counter-clockwise)."""


@dataclass(frozen=True)
class PixelSuite:
    """An Atari task whose environments differ only in the camera's rotation."""

    name: str = "beamrider"

    def __post_init__(self) -> None:
        if self.name not in PIXEL_TASKS:
            raise IcilError(f"unknown pixel suite '{self.name}'; choose one of: {', '.join(PIXEL_TASKS)}")

    @property
    def task(self) -> PixelTask:
        return PIXEL_TASKS[self.name]

    @property
    def n_actions(self) -> int:
        return self.task.n_actions

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return (STACK, *FRAME_SHAPE)

    @property
    def train_cameras(self) -> dict[str, float]:
        return {name: degrees for name, degrees in CAMERAS.items() if name != "test"}

    def camera(self, env: str) -> float:
        """The rotation of environment ``env`` (``train0``, ``train1`` or ``test``)."""
        if env not in CAMERAS:
            raise IcilError(f"suite {self.name} has no environment '{env}'; choose {', '.join(CAMERAS)}")
        return CAMERAS[env]

    def normalize(self, returns: np.ndarray | float) -> np.ndarray | float:
        """(R - R_random) / (R_expert - R_random)."""
        if self.task.expert_return is None:
            raise IcilError(
                f"suite {self.name}: the expert's reference return is not measured yet "
                f"(train the expert: icil experts train {self.name})"
            )
        return (np.asarray(returns) - self.task.random_return) / (
            self.task.expert_return - self.task.random_return
        )

    def to_json(self) -> dict:
        return {"name": self.name, "cameras": dict(CAMERAS)}

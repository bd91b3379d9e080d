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

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from icil.data.frames import FRAME_SHAPE, STACK, FrameTransitions
from icil.envs.rotated import AtariSettings
from icil.errors import IcilError
from icil.experts.atari import load_atari_expert
from icil.suites.collect_frames import collect_frame_demonstrations


@dataclass(frozen=True)
class PixelTask:
    settings: AtariSettings
    n_actions: int
    random_return: float
    expert_return: float | None
    """The shipped expert's mean score over 100 whole games on the upright camera (the demonstrator
    the suite's returns are normalized by); None until measured."""
    expert_env_steps: int | None = None
    """The agent steps the shipped weights had been trained for when ``expert_return`` was
    measured: weights trained further are another demonstrator, and are not normalized by it."""

    def expert_reference(self, weights_env_steps: int | None) -> float | None:
        """``expert_return`` if it was measured on weights trained for ``weights_env_steps``."""
        return self.expert_return if weights_env_steps == self.expert_env_steps else None


# R_random: uniformly random actions, 100 whole games, seeds 0..99, measured by
# `python benchmarks/reference_returns.py --tasks beamrider` (benchmarks/reference_returns.json).
# R_expert: `icil experts evaluate beamrider --episodes 100` on the shipped weights.
PIXEL_TASKS: dict[str, PixelTask] = {
    "beamrider": PixelTask(
        AtariSettings(game="beam_rider"),
        n_actions=9,
        random_return=371.36,
        expert_return=1631.64,  # 5.06M of the 10M steps; the paper's demonstrator: 1623.8
        expert_env_steps=5_064_704,
    ),
}

CAMERAS: dict[str, float] = {"train0": 10.0, "train1": -10.0, "test": 0.0}
"""Environment name -> camera rotation in degrees (counter-clockwise)."""


@dataclass(frozen=True)
class PixelSuite:
    """An Atari task whose environments differ only in the camera's rotation."""

    name: str = "beamrider"
    max_steps: int | None = None
    """Games end after this many agent steps (quick grids and tests); None: whole games."""
    family: ClassVar[str] = "pixels"

    def __post_init__(self) -> None:
        if self.name not in PIXEL_TASKS:
            raise IcilError(f"unknown pixel suite '{self.name}'; choose one of: {', '.join(PIXEL_TASKS)}")
        if self.max_steps is not None and (
            isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps < 1
        ):
            raise IcilError(
                f"suite {self.name}: max_steps must be a whole number of at least 1, got {self.max_steps!r}"
            )

    def game_settings(self, expert_settings: AtariSettings) -> AtariSettings:
        """The expert's preprocessing, with games cut at ``max_steps`` agent steps where set."""
        if self.max_steps is None:
            return expert_settings
        frames = min(expert_settings.max_frames, self.max_steps * expert_settings.frame_skip)
        return dataclasses.replace(expert_settings, max_frames=frames)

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

    @property
    def env_names(self) -> tuple[str, ...]:
        return tuple(CAMERAS)

    @property
    def train_env_names(self) -> tuple[str, ...]:
        return tuple(self.train_cameras)

    @property
    def test_env_names(self) -> tuple[str, ...]:
        return ("test",)

    def demonstrations(self, n_traj: int, seed: int) -> FrameTransitions:
        """``n_traj`` games of the shipped expert through each training camera (cut at
        ``max_steps`` where set); the same seed gives the same frames."""
        expert = load_atari_expert(self.name)
        return collect_frame_demonstrations(
            expert.act,
            self.game_settings(expert.settings),
            self.train_cameras,
            n_traj,
            seed=seed,
            n_actions=self.n_actions,
        )

    def camera(self, env: str) -> float:
        """The rotation of environment ``env`` (``train0``, ``train1`` or ``test``)."""
        if env not in CAMERAS:
            raise IcilError(f"suite {self.name} has no environment '{env}'; choose {', '.join(CAMERAS)}")
        return CAMERAS[env]

    def normalize(
        self, returns: np.ndarray | float, weights_env_steps: int | None = None
    ) -> np.ndarray | float:
        """(R - R_random) / (R_expert - R_random), with the reference of the expert whose weights
        were trained for ``weights_env_steps`` agent steps (None: the shipped weights' reference)."""
        steps = self.task.expert_env_steps if weights_env_steps is None else weights_env_steps
        expert = self.task.expert_reference(steps)
        if expert is None:
            raise IcilError(
                f"suite {self.name}: the expert trained {steps} steps has no "
                f"measured reference return; measure it with icil experts evaluate {self.name} "
                "--episodes 100 and record it in icil.suites.pixels.PIXEL_TASKS"
            )
        return (np.asarray(returns) - self.task.random_return) / (expert - self.task.random_return)

    def to_json(self) -> dict:
        return {"name": self.name, "cameras": dict(CAMERAS), "max_steps": self.max_steps}

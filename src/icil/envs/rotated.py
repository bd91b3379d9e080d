"""Atari on pixels with a rotated camera (paper section 5.1, appendix E: BeamRider).

Each game runs in its own ALE (ale-py's emulator and ROM) with the usual preprocessing:

- no sticky actions (``repeat_action_probability=0``, as in the paper's ``BeamRider-v4``), the
  minimal action set (9 actions for BeamRider);
- at every reset, ``1..noop_max`` raw NOOP frames drawn from the episode's seed, then one FIRE
  step (the game waits for FIRE);
- each action repeated for ``frame_skip`` = 4 frames; the observation is the pixel-wise maximum of
  the last two grayscale frames (which removes Atari flicker);
- the camera: that 210x160 frame is rotated by ``degrees`` about its centre (bilinear, black
  corners), and only then downsampled to 84x84 by area averaging (OpenCV's ``INTER_AREA``);
- a game ends when the emulator says game over (all lives lost) or after 108,000 frames.

Policies see a stack of the last 4 frames, zeros before the first (``FrameStack``). With
``degrees=0`` the frames are those of ale-py's own ``AtariVectorEnv`` to within one grey level
(tested), so an expert trained there acts on these.

Every environment also returns the unrotated frame of the same emulator state: the expert acts on
the upright camera while the demonstrations record the rotated one.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from icil.data.frames import FRAME_SHAPE, STACK
from icil.errors import IcilError

RAW_SHAPE = (210, 160)
FIRE = 1
NOOP = 0
ATARI_INSTALL = "pip install 'icil[atari]'"


def require_ale() -> None:
    """One clear error when ale-py (the Atari emulator) is not installed."""
    try:
        import ale_py  # noqa: F401
    except ImportError:
        raise IcilError(f"the Atari suites need ale-py (its ROMs ship with it): {ATARI_INSTALL}") from None


@dataclass(frozen=True)
class AtariSettings:
    """The preprocessing every icil Atari environment (and the expert's training) uses."""

    game: str = "beam_rider"
    frame_skip: int = 4
    noop_max: int = 30
    fire_reset: bool = True
    max_frames: int = 108_000
    repeat_action_probability: float = 0.0

    def __post_init__(self) -> None:
        if self.frame_skip < 2:
            raise IcilError(
                f"frame_skip must be at least 2 (the last two frames are max-pooled), got {self.frame_skip}"
            )
        if self.noop_max < 0:
            raise IcilError(f"noop_max must be non-negative, got {self.noop_max}")


@cache
def _area_bounds(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:  # cached: never written to
    """Where output pixel ``o``'s interval ``[o s, (o + 1) s)`` (``s = n_in / n_out``) starts and ends
    along one axis, as (whole input pixel, fraction of the next) pairs for the running sum."""
    edges = np.arange(n_out + 1) * (n_in / n_out)
    whole = np.minimum(np.floor(edges).astype(np.int64), n_in - 1)
    return whole, edges - whole


def _area_mean(values: np.ndarray, axis: int, n_out: int) -> np.ndarray:
    """Area averaging along ``axis``: the integral of the piecewise-constant image between each
    output pixel's edges, from a running sum (exact; no BLAS, so no thread contention)."""
    n_in = values.shape[axis]
    whole, fraction = _area_bounds(n_in, n_out)
    values = np.moveaxis(values, axis, 0)
    running = np.concatenate([np.zeros((1, *values.shape[1:])), np.cumsum(values, axis=0)])
    integral = running[whole] + fraction.reshape(-1, *[1] * (values.ndim - 1)) * values[whole]
    return np.moveaxis(np.diff(integral, axis=0) * (n_out / n_in), 0, axis)


def downsample(frame: np.ndarray, shape: tuple[int, int] = FRAME_SHAPE) -> np.ndarray:
    """Area-average a grayscale frame ``(H, W)`` uint8 to ``shape``, rounded to uint8 (OpenCV's
    ``INTER_AREA`` for this shrinking)."""
    rows = _area_mean(frame.astype(np.float64), 0, shape[0])
    return np.clip(np.rint(_area_mean(rows, 1, shape[1])), 0, 255).astype(np.uint8)


def rotate(frame: np.ndarray, degrees: float) -> np.ndarray:
    """``frame`` rotated ``degrees`` counter-clockwise about its centre, same size, black corners."""
    if degrees == 0:
        return frame
    from PIL import Image

    rotated = Image.fromarray(frame).rotate(degrees, resample=Image.Resampling.BILINEAR, fillcolor=0)
    return np.asarray(rotated)


def preprocess(pooled: np.ndarray, degrees: float) -> np.ndarray:
    """The 84x84 observation of a max-pooled raw frame seen by a camera rotated ``degrees``."""
    return downsample(rotate(pooled, degrees))


class AtariGames:
    """``count`` independent games of one Atari title, each episode seeded on reset.

    ``reset(seeds)`` and ``step(actions, running)`` return ``(frames, upright)``: the 84x84 frames
    seen through the rotated camera and through the unrotated one (the same arrays when
    ``degrees == 0``). Finished games are not stepped.
    """

    def __init__(self, count: int, degrees: float, settings: AtariSettings | None = None) -> None:
        require_ale()
        from ale_py import ALEInterface, LoggerMode, roms

        ALEInterface.setLoggerMode(LoggerMode.Error)
        self.settings = settings or AtariSettings()
        self.degrees = float(degrees)
        self.count = count
        self.ales = []
        for _ in range(count):
            ale = ALEInterface()
            ale.setInt("random_seed", 0)  # the emulator is deterministic without sticky actions
            ale.setFloat("repeat_action_probability", self.settings.repeat_action_probability)
            ale.setInt("frame_skip", 1)
            ale.setInt("max_num_frames_per_episode", self.settings.max_frames)
            ale.loadROM(roms.get_rom_path(self.settings.game))
            self.ales.append(ale)
        self.action_set = self.ales[0].getMinimalActionSet() if count else []
        self.frames = np.zeros((count, *FRAME_SHAPE), dtype=np.uint8)
        self.upright = self.frames if self.degrees == 0 else np.zeros_like(self.frames)
        self.lives = np.zeros(count, dtype=np.int64)

    @property
    def n_actions(self) -> int:
        return len(self.action_set)

    def reset(self, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Start every game: ``1..noop_max`` NOOP frames drawn from its seed, then FIRE."""
        for i, seed in enumerate(np.asarray(seeds).tolist()):
            ale = self.ales[i]
            ale.reset_game()
            noop_max = self.settings.noop_max
            noops = int(np.random.default_rng(seed).integers(1, noop_max + 1)) if noop_max else 0
            for _ in range(noops):
                ale.act(self.action_set[NOOP])
            if self.settings.fire_reset:
                self._skip(i, FIRE)
            else:
                self._observe(i, ale.getScreenGrayscale())
        return self.frames, self.upright

    def step(self, actions: np.ndarray, running: np.ndarray) -> tuple[np.ndarray, ...]:
        """Frames, upright frames, rewards, terminated (game over) and truncated (frame limit)."""
        rewards = np.zeros(self.count)
        terminated = np.zeros(self.count, dtype=bool)
        truncated = np.zeros(self.count, dtype=bool)
        actions = np.asarray(actions)
        if ((actions < 0) | (actions >= self.n_actions)).any():
            wrong = actions[(actions < 0) | (actions >= self.n_actions)][0]
            raise IcilError(f"actions must be in 0..{self.n_actions - 1}, got {wrong}")
        for i in np.flatnonzero(running):
            rewards[i] = self._skip(i, int(actions[i]))
            ale = self.ales[i]
            if ale.game_over(with_truncation=False):
                terminated[i] = True
            elif ale.game_truncated():
                truncated[i] = True
        return self.frames, self.upright, rewards, terminated, truncated

    def _skip(self, i: int, action: int) -> float:
        """Repeat ``action`` for ``frame_skip`` frames; store the max of the last two, preprocessed."""
        ale, reward = self.ales[i], 0.0
        skip = self.settings.frame_skip
        screens = np.zeros((2, *RAW_SHAPE), dtype=np.uint8)
        captured = 0
        for k in range(skip):
            reward += ale.act(self.action_set[action])
            over = ale.game_over()
            if k >= skip - 2 or over:
                ale.getScreenGrayscale(screens[captured])
                captured += 1
            if over:
                break
        self._observe(i, screens.max(axis=0) if captured == 2 else screens[0])
        return reward

    def _observe(self, i: int, pooled: np.ndarray) -> None:
        self.frames[i] = preprocess(pooled, self.degrees)
        if self.degrees != 0:
            self.upright[i] = downsample(pooled)
        self.lives[i] = self.ales[i].lives()


class FrameStack:
    """The last ``STACK`` frames of each game ``(n, STACK, 84, 84)``, zeros before the first."""

    def __init__(self, count: int) -> None:
        self.stack = np.zeros((count, STACK, *FRAME_SHAPE), dtype=np.uint8)

    def reset(self, frames: np.ndarray) -> np.ndarray:
        self.stack[:] = 0
        self.stack[:, -1] = frames
        return self.stack

    def push(self, frames: np.ndarray, running: np.ndarray) -> np.ndarray:
        """Add the newest frames of running games (finished games keep their stack)."""
        self.stack[running, :-1] = self.stack[running, 1:]
        self.stack[running, -1] = frames[running]
        return self.stack

"""Atari experts: a CNN actor-critic over stacked 84x84 frames, its weights file and its evaluation.

The weights are plain float32 arrays in ``weights.npz`` (``allow_pickle=False``), keyed by the
Flax parameter path (``Conv_0/kernel``, ...); ``expert.json`` holds the network's shape, the
preprocessing, the training budget and the measured score. Acting is greedy (argmax of the
policy logits) and needs JAX only.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from icil.envs.rollout import RolloutResult
from icil.envs.rotated import FRAME_SHAPE, STACK, AtariGames, AtariSettings, FrameStack
from icil.errors import IcilError
from icil.io import atomic_write

SCHEMA_VERSION = 1
WEIGHTS_FILE = "weights.npz"
METADATA_FILE = "expert.json"
WEIGHTS_ROOT = Path(__file__).parent / "weights"

ATARI_TASKS: dict[str, AtariSettings] = {"beamrider": AtariSettings(game="beam_rider")}
"""Atari task name -> its game and preprocessing."""


@dataclass(frozen=True)
class CNNShape:
    """Three convolutions (8x8 stride 4, 4x4 stride 2, 3x3 stride 1), one dense layer, ReLU.

    The layout of the DQN/PPO Atari network; the default filters (16, 32, 32) and 256 units are
    half its width, which halves the cost of a PPO update on a CPU (measured in docs/beamrider.md).
    """

    filters: tuple[int, int, int] = (16, 32, 32)
    hidden: int = 256
    n_actions: int = 9

    def __post_init__(self) -> None:
        object.__setattr__(self, "filters", tuple(int(f) for f in self.filters))
        if len(self.filters) != 3 or min(self.filters) < 1 or self.hidden < 1 or self.n_actions < 2:
            raise IcilError(f"a CNN needs 3 positive filter counts, hidden >= 1 and >= 2 actions, got {self}")


class ActorCritic(nn.Module):
    """Policy logits and state value of frame stacks ``(n, 4, 84, 84)`` uint8."""

    shape: CNNShape

    @nn.compact
    def __call__(self, frames: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = jnp.transpose(frames.astype(jnp.float32) / 255.0, (0, 2, 3, 1))
        for filters, kernel, stride in zip(self.shape.filters, (8, 4, 3), (4, 2, 1), strict=True):
            conv = nn.Conv(
                filters, (kernel, kernel), (stride, stride), padding="VALID", kernel_init=HIDDEN_INIT
            )
            x = nn.relu(conv(x))
        x = nn.relu(nn.Dense(self.shape.hidden, kernel_init=HIDDEN_INIT)(x.reshape(len(x), -1)))
        logits = nn.Dense(self.shape.n_actions, kernel_init=nn.initializers.orthogonal(0.01))(x)
        value = nn.Dense(1, kernel_init=nn.initializers.orthogonal(1.0))(x)[:, 0]
        return logits, value


HIDDEN_INIT = nn.initializers.orthogonal(math.sqrt(2))
"""PPO's orthogonal initialisation (CleanRL, SB3): gain sqrt(2) hidden, 0.01 policy head, 1 value head."""


def init_params(shape: CNNShape, key: jax.Array) -> dict:
    return ActorCritic(shape).init(key, jnp.zeros((1, STACK, *FRAME_SHAPE), jnp.uint8))["params"]


@dataclass(frozen=True, eq=False)
class AtariExpert:
    """A greedy CNN expert for one Atari task."""

    task: str
    shape: CNNShape
    params: dict
    settings: AtariSettings
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "_logits", jax.jit(lambda p, x: ActorCritic(self.shape).apply({"params": p}, x)[0])
        )

    def logits(self, stacks: np.ndarray) -> np.ndarray:
        stacks = np.asarray(stacks)
        if stacks.ndim != 4 or stacks.shape[1:] != (STACK, *FRAME_SHAPE) or stacks.dtype != np.uint8:
            raise IcilError(
                f"expert {self.task!r} expects uint8 frame stacks (n, {STACK}, 84, 84), got {stacks.dtype} {stacks.shape}"
            )
        return np.asarray(self._logits(self.params, stacks))

    def act(self, stacks: np.ndarray) -> np.ndarray:
        """Greedy int64 actions ``(n,)`` for frame stacks ``(n, 4, 84, 84)``."""
        return np.argmax(self.logits(stacks), axis=1).astype(np.int64)


def save_atari_expert(directory: Path, task: str, shape: CNNShape, params: dict, metadata: dict) -> Path:
    """Write ``weights.npz`` and ``expert.json`` (atomically each) into ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    arrays = {key: np.asarray(value, dtype=np.float32) for key, value in flatten_params(params).items()}
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write(directory / WEIGHTS_FILE, buffer.getvalue())
    record = {
        "schema_version": SCHEMA_VERSION,
        "task": task,
        "kind": "atari-cnn",
        "network": asdict(shape),
        "preprocessing": asdict(ATARI_TASKS[task]),
        **metadata,
    }
    atomic_write(directory / METADATA_FILE, (json.dumps(record, indent=2) + "\n").encode())
    return directory


def flatten_params(params: dict) -> dict[str, np.ndarray]:
    return {"/".join(path): np.asarray(value) for path, value in traverse_util.flatten_dict(params).items()}


def weights_digest(task: str) -> str:
    """A short SHA-256 of the shipped expert's weights file: which demonstrator a result came from."""
    path = WEIGHTS_ROOT / task / WEIGHTS_FILE
    if not path.is_file():
        raise IcilError(f"{path}: no trained {task} expert shipped (train one: icil experts train {task})")
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


def load_atari_expert(task: str, directory: Path | None = None) -> AtariExpert:
    """Load and validate an Atari expert (the shipped one unless ``directory`` is given)."""
    if task not in ATARI_TASKS:
        raise IcilError(f"unknown Atari task {task!r}; known: {', '.join(ATARI_TASKS)}")
    directory = Path(directory) if directory is not None else WEIGHTS_ROOT / task
    meta_path, weights_path = directory / METADATA_FILE, directory / WEIGHTS_FILE
    if not meta_path.is_file() or not weights_path.is_file():
        raise IcilError(
            f"{directory}: no trained {task} expert here (expected {METADATA_FILE} and {WEIGHTS_FILE}); "
            f"train one with: icil experts train {task}"
        )
    try:
        metadata = json.loads(meta_path.read_text(encoding="utf-8"))
        shape = CNNShape(**{k: v for k, v in metadata["network"].items()})
    except (json.JSONDecodeError, KeyError, TypeError) as error:
        raise IcilError(f"{meta_path}: not a valid Atari expert description ({error})") from None
    if metadata.get("schema_version") != SCHEMA_VERSION or metadata.get("task") != task:
        raise IcilError(
            f"{meta_path}: expected schema_version {SCHEMA_VERSION} and task {task!r}, "
            f"got {metadata.get('schema_version')!r} and {metadata.get('task')!r}"
        )
    params = read_params(weights_path, shape)
    return AtariExpert(task, shape, params, ATARI_TASKS[task], metadata)


def read_params(path: Path, shape: CNNShape) -> dict:
    """The parameters in ``path``, checked against the network ``shape`` names and sizes."""
    template = jax.eval_shape(lambda: init_params(shape, jax.random.key(0)))
    expected = {"/".join(path): value for path, value in traverse_util.flatten_dict(template).items()}
    try:
        with np.load(path, allow_pickle=False) as stored:
            arrays = {key: stored[key] for key in stored.files}
    except (OSError, ValueError) as error:
        raise IcilError(f"{path}: cannot read the weights ({error})") from None
    if set(arrays) != set(expected):
        raise IcilError(f"{path}: parameters {sorted(arrays)} do not match the network's {sorted(expected)}")
    for key, template in expected.items():
        if arrays[key].shape != template.shape or not np.isfinite(arrays[key]).all():
            raise IcilError(
                f"{path}: {key} has shape {arrays[key].shape} (expected {template.shape}) or is not finite"
            )
    return traverse_util.unflatten_dict({tuple(k.split("/")): jnp.asarray(v) for k, v in arrays.items()})


def evaluate_atari_expert(
    task: str, episodes: int = 100, seed: int = 0, directory: Path | None = None, degrees: float = 0.0
) -> RolloutResult:
    """Game scores of the greedy expert over ``episodes`` full games (all lives), episode ``i`` seeded ``seed + i``."""
    expert = load_atari_expert(task, directory)
    return run_atari_episodes(expert.act, expert.settings, episodes, seed, degrees)


def run_atari_episodes(
    act, settings: AtariSettings, episodes: int, seed: int, degrees: float = 0.0, reference_act=None
) -> RolloutResult:
    """``episodes`` games of ``act`` on frame stacks of a camera rotated ``degrees``, all in lockstep.

    ``reference_act`` (the expert) acts on the upright camera's stacks; the result's
    ``action_match`` is the fraction of steps where the two agree.
    """
    games = AtariGames(episodes, degrees, settings)
    frames, upright = games.reset(np.arange(seed, seed + episodes))
    seen, straight = FrameStack(episodes), FrameStack(episodes)
    stacks, upright_stacks = seen.reset(frames), straight.reset(upright)
    returns = np.zeros(episodes)
    lengths = np.zeros(episodes, dtype=np.int64)
    matched = np.zeros(episodes, dtype=np.int64)
    running = np.ones(episodes, dtype=bool)
    actions = np.zeros(episodes, dtype=np.int64)
    while running.any():
        actions[running] = np.asarray(act(stacks[running]))  # finished games cost nothing
        if reference_act is not None:
            matched[running] += np.asarray(reference_act(upright_stacks[running])) == actions[running]
        frames, upright, rewards, terminated, truncated = games.step(actions, running)
        returns += np.where(running, rewards, 0.0)
        lengths += running
        running &= ~(terminated | truncated)
        stacks, upright_stacks = seen.push(frames, running), straight.push(upright, running)
    match = matched / np.maximum(lengths, 1) if reference_act is not None else None
    return RolloutResult(returns, lengths, match)

"""Expert policies as plain numpy arrays: loading, validation and greedy acting.

An expert directory holds ``expert.json`` (metadata) and ``weights.npz`` (float32 arrays). The
arrays are the linear layers of the deterministic action path of a stable-baselines3 MlpPolicy,
in torch layout (``weight`` is ``(out, in)``), optionally preceded by VecNormalize observation
statistics. Acting needs numpy only.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icil.envs.rollout import RolloutResult, run_episodes
from icil.errors import IcilError

SCHEMA_VERSION = 1
"""Version of the ``expert.json`` / ``weights.npz`` layout written and read by this module."""

WEIGHTS_FILE = "weights.npz"
METADATA_FILE = "expert.json"
WEIGHTS_ROOT = Path(__file__).parent / "weights"
"""Directory of the shipped experts, one sub-directory per task."""

TASKS: dict[str, str] = {
    "cartpole": "CartPole-v1",
    "acrobot": "Acrobot-v1",
    "lunarlander": "LunarLander-v3",
}
"""Task name -> gymnasium id."""

SPACES: dict[str, tuple[int, int]] = {
    "cartpole": (4, 2),
    "acrobot": (6, 3),
    "lunarlander": (8, 4),
}
"""Task name -> (observation dimension, number of discrete actions)."""

ACTIVATIONS = {
    "tanh": np.tanh,
    "relu": lambda x: np.maximum(x, 0.0),
}
"""Hidden-layer activations an expert may use, by the name stored in ``expert.json``."""

OBS_MEAN = "obs_mean"
OBS_VAR = "obs_var"

_MISSING = object()


@dataclass(frozen=True)
class ObsNormalization:
    """VecNormalize observation statistics: ``clip((x - mean) / sqrt(var + epsilon), ±clip)``."""

    mean: np.ndarray
    var: np.ndarray
    epsilon: float
    clip_obs: float

    def __call__(self, raw_obs: np.ndarray) -> np.ndarray:
        """Normalize a batch of raw observations exactly as VecNormalize does (in float64)."""
        mean = self.mean.astype(np.float64)
        scale = np.sqrt(self.var.astype(np.float64) + self.epsilon)
        return np.clip((raw_obs - mean) / scale, -self.clip_obs, self.clip_obs)


@dataclass(frozen=True, eq=False)
class Expert:
    """A greedy expert policy: an MLP over (optionally normalized) raw observations."""

    task: str
    gym_id: str
    algo: str
    activation: str
    layer_names: tuple[str, ...]
    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    obs_normalization: ObsNormalization | None
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def obs_dim(self) -> int:
        """Dimension of the raw observations the expert acts on."""
        return int(self.weights[0].shape[1])

    @property
    def n_actions(self) -> int:
        """Number of discrete actions."""
        return int(self.weights[-1].shape[0])

    def logits(self, raw_obs: np.ndarray) -> np.ndarray:
        """Action logits (PPO) or Q-values (DQN) for a batch ``(n, d)`` of raw observations."""
        obs = np.asarray(raw_obs)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise IcilError(
                f"expert {self.task!r} expects observations of shape (n, {self.obs_dim}), got {obs.shape}"
            )
        x = obs.astype(np.float64)
        if self.obs_normalization is not None:
            x = self.obs_normalization(x)
        # Like stable-baselines3: normalize in float64, run the network in float32.
        x = x.astype(np.float32)
        activation = ACTIVATIONS[self.activation]
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = x @ weight.T + bias
            if i < last:
                x = activation(x)
        return x

    def act(self, raw_obs: np.ndarray) -> np.ndarray:
        """Greedy int64 actions ``(n,)`` for a batch ``(n, d)`` of raw observations."""
        return np.argmax(self.logits(raw_obs), axis=1).astype(np.int64)


def task_gym_id(task: str) -> str:
    """The gymnasium id of ``task``; an IcilError naming the known tasks otherwise."""
    try:
        return TASKS[task]
    except KeyError:
        raise IcilError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}") from None


def load_expert(task: str, directory: Path | None = None) -> Expert:
    """Load and validate the expert for ``task`` (the shipped one unless ``directory`` is given)."""
    gym_id = task_gym_id(task)
    directory = Path(directory) if directory is not None else WEIGHTS_ROOT / task
    metadata = _read_metadata(directory / METADATA_FILE, task, gym_id)
    arrays = _read_arrays(directory / WEIGHTS_FILE)
    return _build_expert(task, metadata, arrays, directory / WEIGHTS_FILE)


def evaluate_expert(
    task: str, episodes: int = 100, seed: int = 0, directory: Path | None = None
) -> RolloutResult:
    """Greedy returns of the expert for ``task`` over ``episodes`` episodes seeded from ``seed``."""
    expert = load_expert(task, directory)
    return run_episodes(expert.gym_id, expert.act, episodes, seed)


def _read_metadata(path: Path, task: str, gym_id: str) -> dict[str, Any]:
    if not path.is_file():
        raise IcilError(f"{path}: expert metadata file is missing")
    try:
        metadata = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise IcilError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(metadata, dict):
        raise IcilError(f"{path}: expected a JSON object at the top level")
    version = _field(metadata, "schema_version", int, path)
    if version != SCHEMA_VERSION:
        raise IcilError(
            f"{path}: field 'schema_version' is {version}, this version of icil reads {SCHEMA_VERSION}"
        )
    for name, expected in (("task", task), ("gym_id", gym_id)):
        value = _field(metadata, name, str, path)
        if value != expected:
            raise IcilError(f"{path}: field {name!r} is {value!r}, expected {expected!r}")
    _field(metadata, "algo", str, path)
    activation = _field(metadata, "activation", str, path)
    if activation not in ACTIVATIONS:
        raise IcilError(
            f"{path}: field 'activation' is {activation!r}, expected one of {', '.join(ACTIVATIONS)}"
        )
    layers = _field(metadata, "layers", list, path)
    if not layers or not all(isinstance(name, str) and name for name in layers):
        raise IcilError(f"{path}: field 'layers' must be a non-empty list of layer names")
    if len(set(layers)) != len(layers):
        raise IcilError(f"{path}: field 'layers' has duplicate names")
    norm = metadata.get("obs_normalization", _MISSING)
    if norm is _MISSING:
        raise IcilError(f"{path}: field 'obs_normalization' is missing")
    if norm is not None:
        if not isinstance(norm, dict):
            raise IcilError(f"{path}: field 'obs_normalization' must be an object or null")
        for key in ("epsilon", "clip_obs"):
            value = norm.get(key)
            if isinstance(value, bool) or not isinstance(value, int | float) or value <= 0:
                raise IcilError(
                    f"{path}: field 'obs_normalization.{key}' must be a positive number, got {value!r}"
                )
    return metadata


def _field(metadata: dict[str, Any], name: str, kind: type, path: Path) -> Any:
    if name not in metadata:
        raise IcilError(f"{path}: field {name!r} is missing")
    value = metadata[name]
    if not isinstance(value, kind) or isinstance(value, bool):
        raise IcilError(f"{path}: field {name!r} must be of type {kind.__name__}, got {type(value).__name__}")
    return value


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise IcilError(f"{path}: expert weights file is missing")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise IcilError(f"{path}: not a readable numpy .npz file of plain arrays ({exc})") from None


def _build_expert(task: str, metadata: dict[str, Any], arrays: dict[str, np.ndarray], path: Path) -> Expert:
    obs_dim, n_actions = SPACES[task]
    layers: list[str] = metadata["layers"]
    norm = metadata["obs_normalization"]
    expected = [f"{name}.{part}" for name in layers for part in ("weight", "bias")]
    if norm is not None:
        expected += [OBS_MEAN, OBS_VAR]
    missing = [key for key in expected if key not in arrays]
    if missing:
        raise IcilError(f"{path}: missing array(s) {', '.join(missing)}")
    extra = sorted(set(arrays) - set(expected))
    if extra:
        raise IcilError(f"{path}: unexpected array(s) {', '.join(extra)} not listed in 'layers'")
    for key in expected:
        array = arrays[key]
        if array.dtype != np.float32:
            raise IcilError(f"{path}: array {key!r} has dtype {array.dtype}, expected float32")
        if not np.all(np.isfinite(array)):
            raise IcilError(f"{path}: array {key!r} has non-finite values")

    weights, biases = [], []
    in_dim = obs_dim
    for i, name in enumerate(layers):
        is_last = i == len(layers) - 1
        weight, bias = arrays[f"{name}.weight"], arrays[f"{name}.bias"]
        if weight.ndim != 2 or weight.shape[1] != in_dim or (is_last and weight.shape[0] != n_actions):
            shape = f"({n_actions if is_last else 'any'}, {in_dim})"
            raise IcilError(f"{path}: array '{name}.weight' has shape {weight.shape}, expected {shape}")
        if bias.shape != (weight.shape[0],):
            raise IcilError(
                f"{path}: array '{name}.bias' has shape {bias.shape}, expected ({weight.shape[0]},)"
            )
        weights.append(weight)
        biases.append(bias)
        in_dim = weight.shape[0]

    obs_normalization = None
    if norm is not None:
        for key in (OBS_MEAN, OBS_VAR):
            if arrays[key].shape != (obs_dim,):
                raise IcilError(f"{path}: array {key!r} has shape {arrays[key].shape}, expected ({obs_dim},)")
        if np.any(arrays[OBS_VAR] < 0):
            raise IcilError(f"{path}: array {OBS_VAR!r} has negative variances")
        obs_normalization = ObsNormalization(
            mean=arrays[OBS_MEAN],
            var=arrays[OBS_VAR],
            epsilon=float(norm["epsilon"]),
            clip_obs=float(norm["clip_obs"]),
        )
    return Expert(
        task=task,
        gym_id=metadata["gym_id"],
        algo=metadata["algo"],
        activation=metadata["activation"],
        layer_names=tuple(layers),
        weights=tuple(weights),
        biases=tuple(biases),
        obs_normalization=obs_normalization,
        metadata=metadata,
    )

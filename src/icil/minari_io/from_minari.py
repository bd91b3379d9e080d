"""``import_minari``: Minari datasets read back as the environments of one ``Transitions`` (or
``FrameTransitions``), with the suite and the run their metadata or ``env_spec`` record."""

from __future__ import annotations

import importlib.metadata
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from icil.data.frames import FRAME_SHAPE, STACK, EpisodeFrames, FrameTransitions, save_frame_dataset
from icil.data.store import save_dataset
from icil.data.transitions import Transitions
from icil.errors import IcilError, one_line
from icil.io import SAFE_NAME
from icil.minari_io.environments import from_env_spec
from icil.minari_io.store import FILLED, absolute_root, check_dataset_id, minari_package, minari_root


@dataclass(frozen=True)
class MinariImport:
    """Minari datasets as icil transitions (one environment each) and the manifest to save with them."""

    transitions: Transitions | FrameTransitions
    manifest: dict[str, Any]


def import_minari(ids: Sequence[str], root: Path | None = None) -> MinariImport:
    """Read the Minari datasets ``ids`` under ``root`` as the environments of one ``Transitions``.

    Environments are named by the icil environment an id was exported from (where every id records
    a distinct one) or else by the id itself, '/' read as '_'. Episode ids are Minari's. The suite,
    the run and the collection come from the ``icil`` metadata of icil's exports, or else from an
    ``env_spec`` that is one of icil's environments. Observations are flat ``Box``es or icil's
    uint8 ``(4, 84, 84)`` frame stacks (``FrameTransitions``).
    """
    minari = minari_package()
    root = absolute_root(root)
    if not ids:
        raise IcilError("--from-minari names no dataset id")
    if len(set(ids)) != len(ids):
        raise IcilError(f"--from-minari names a dataset twice: {', '.join(ids)}")
    for dataset_id in ids:
        if not check_dataset_id(dataset_id, root).joinpath("data").is_dir():
            raise IcilError(
                f"Minari dataset {dataset_id} not found under {root} (no {dataset_id}/data there); "
                "give --minari-root or download it with 'minari download'"
            )
    with minari_root(root):
        datasets = [_load(minari, dataset_id) for dataset_id in ids]
    spaces = [_spaces(dataset, dataset_id) for dataset, dataset_id in zip(datasets, ids, strict=True)]
    for space, dataset_id in zip(spaces, ids, strict=True):
        if space != spaces[0]:
            raise IcilError(
                f"Minari dataset {dataset_id}: {_describe(space)}, {ids[0]} has {_describe(spaces[0])}; "
                "the environments of one dataset must match"
            )
    metadata = [_recorded(dataset, dataset_id) for dataset, dataset_id in zip(datasets, ids, strict=True)]
    names = _env_names(ids, metadata)
    # a field one source lacks (filled in by the export) is left out of every environment
    dropped = {field for entry in metadata for field in (entry.get("filled") or {}) if field in FILLED}
    kind, _, n_actions = spaces[0]
    read = _frame_transitions if kind == "frames" else _transitions
    parts = [
        read(dataset, dataset_id, index, names, n_actions, dropped)
        for index, (dataset, dataset_id) in enumerate(zip(datasets, ids, strict=True))
    ]
    pooled = (FrameTransitions if kind == "frames" else Transitions).concatenate(parts)
    return MinariImport(pooled, _manifest(ids, root, names, metadata))


def import_minari_to_dir(ids: Sequence[str], out: Path, root: Path | None = None) -> Path:
    """``import_minari`` saved as an icil dataset directory ``out``."""
    imported = import_minari(ids, root)
    if isinstance(imported.transitions, FrameTransitions):
        return save_frame_dataset(out, imported.transitions, imported.manifest)
    return save_dataset(out, imported.transitions, imported.manifest)


def _load(minari: ModuleType, dataset_id: str) -> Any:
    try:
        return minari.load_dataset(dataset_id)
    except Exception as error:  # minari and h5py raise many types for an unreadable dataset
        raise IcilError(
            f"Minari dataset {dataset_id}: cannot be read ({type(error).__name__}: {one_line(error)})"
        ) from None


def _spaces(dataset: Any, dataset_id: str) -> tuple[str, tuple[int, ...], int]:
    """The kind of observation (``vector`` or ``frames``), its shape and the action count;
    anything but a flat Box or icil's frame stacks, and Discrete(n), is refused."""
    import gymnasium as gym

    obs_space, action_space = dataset.observation_space, dataset.action_space
    if not isinstance(action_space, gym.spaces.Discrete) or int(action_space.start) != 0:
        raise IcilError(
            f"Minari dataset {dataset_id}: action space {action_space} is not discrete from 0; "
            "icil imitates discrete actions only (Discrete(n))"
        )
    frames = (
        isinstance(obs_space, gym.spaces.Box)
        and obs_space.dtype == np.uint8
        and obs_space.shape == (STACK, *FRAME_SHAPE)
    )
    if not frames and (not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1):
        raise IcilError(
            f"Minari dataset {dataset_id}: observation space {obs_space} is not a flat Box; "
            f"icil needs vector observations (or uint8 {STACK}x{FRAME_SHAPE[0]}x{FRAME_SHAPE[1]} frame stacks)"
        )
    if dataset.total_episodes == 0:
        raise IcilError(f"Minari dataset {dataset_id}: holds no episodes")
    return ("frames" if frames else "vector", tuple(obs_space.shape), int(action_space.n))


def _describe(space: tuple[str, tuple[int, ...], int]) -> str:
    kind, shape, n_actions = space
    seen = "frame stacks" if kind == "frames" else f"{shape[0]} observation dimensions"
    return f"{seen} and {n_actions} actions"


def _recorded(dataset: Any, dataset_id: str) -> dict[str, Any]:
    """What an icil export recorded under ``icil``; else what an icil ``env_spec`` says."""
    entry = dataset.storage.metadata.get("icil")
    if isinstance(entry, dict):
        return dict(entry)
    return from_env_spec(dataset.env_spec)


def _env_names(ids: Sequence[str], metadata: Sequence[Mapping[str, Any]]) -> tuple[str, ...]:
    recorded = [entry.get("env_name") for entry in metadata]
    safe = all(isinstance(name, str) and SAFE_NAME.fullmatch(name) for name in recorded)
    if safe and len(set(recorded)) == len(recorded):
        return tuple(recorded)
    names = tuple(dataset_id.replace("/", "_") for dataset_id in ids)
    if len(set(names)) != len(names):
        raise IcilError(f"--from-minari ids {', '.join(ids)} give the same environment name twice")
    return names


def _transitions(
    dataset: Any,
    dataset_id: str,
    index: int,
    names: tuple[str, ...],
    n_actions: int,
    dropped: set[str] = frozenset(),
) -> Transitions:
    columns: dict[str, list[np.ndarray]] = {
        k: [] for k in ("obs", "actions", "next_obs", "terminated", "truncated", "rewards", "episode", "t")
    }
    for episode in dataset.iterate_episodes():
        observations = _observations(episode, dataset_id, np.float64)  # an integer Box too
        steps = len(episode.rewards)
        columns["obs"].append(observations[:-1])
        columns["next_obs"].append(observations[1:])
        columns["actions"].append(np.asarray(episode.actions))
        columns["rewards"].append(np.asarray(episode.rewards))
        columns["terminated"].append(np.asarray(episode.terminations))
        columns["truncated"].append(np.asarray(episode.truncations))
        columns["episode"].append(np.full(steps, episode.id))
        columns["t"].append(np.arange(steps))
    arrays = {k: np.concatenate(v) for k, v in columns.items()}
    try:
        return Transitions(
            obs=arrays["obs"],
            actions=arrays["actions"],
            next_obs=arrays["next_obs"],
            terminated=arrays["terminated"],
            truncated=None if "truncated" in dropped else arrays["truncated"],
            rewards=None if "rewards" in dropped else arrays["rewards"],
            env_ids=np.full(len(arrays["obs"]), index),
            episode_ids=arrays["episode"],
            timesteps=arrays["t"],
            env_names=names,
            n_actions=n_actions,
            source=f"Minari dataset {dataset_id}",
        )
    except IcilError as error:
        raise IcilError(f"{error} (rows of the dataset's steps, episode after episode)") from None


def _observations(episode: Any, dataset_id: str, dtype: Any = None) -> np.ndarray:
    """An episode's observations: one more than its steps (the last one after the last step)."""
    observations = np.asarray(episode.observations, dtype=dtype)
    steps = len(episode.rewards)
    if len(observations) != steps + 1:
        raise IcilError(
            f"Minari dataset {dataset_id}, episode {episode.id}: {len(observations)} observations for "
            f"{steps} steps (expected {steps + 1})"
        )
    return observations


def _frame_transitions(
    dataset: Any,
    dataset_id: str,
    index: int,
    names: tuple[str, ...],
    n_actions: int,
    dropped: set[str] = frozenset(),
) -> FrameTransitions:
    """Episodes of frame stacks as ``FrameTransitions``: each frame stored once (the newest of each stack)."""
    builder = EpisodeFrames()
    for episode in dataset.iterate_episodes():
        where = f"Minari dataset {dataset_id}, episode {episode.id}"
        stacks = _observations(episode, dataset_id)
        frames = stacks[:, -1]
        padded = np.concatenate([np.zeros((STACK - 1, *FRAME_SHAPE), np.uint8), frames])
        rebuilt = np.moveaxis(np.lib.stride_tricks.sliding_window_view(padded, STACK, axis=0), -1, 1)
        if not np.array_equal(rebuilt, stacks):
            raise IcilError(
                f"{where}: the observations are not one episode's {STACK}-frame stacks (the last "
                f"{STACK} frames, zeros before the first); icil reads the frame stacks it writes"
            )
        terminations, truncations = np.asarray(episode.terminations), np.asarray(episode.truncations)
        if terminations[:-1].any() or truncations[:-1].any():
            raise IcilError(f"{where}: terminates or is truncated before its last step")
        builder.add_episode(
            frames,
            np.asarray(episode.actions),
            np.asarray(episode.rewards),
            index,
            int(episode.id),
            terminated=bool(terminations[-1]),
            truncated=bool(truncations[-1]),
        )
    built = builder.build(names, n_actions, source=f"Minari dataset {dataset_id}")
    if not dropped:
        return built
    rows = {name: value for name, value in built.row_arrays().items() if name not in dropped}
    return FrameTransitions(built.frames, **rows, env_names=names, n_actions=n_actions, source=built.source)


def _manifest(
    ids: Sequence[str], root: Path, names: tuple[str, ...], metadata: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """The source ids; the icil suite, the run and the collection too where every id shares them."""
    from icil.suites.collect import package_versions

    manifest: dict[str, Any] = {
        "source": "minari",
        "minari": {"root": str(root), "ids": dict(zip(names, ids, strict=True))},
        "versions": {**package_versions(), "minari": importlib.metadata.version("minari")},
    }
    suites = [entry.get("suite") for entry in metadata]
    if isinstance(suites[0], dict) and all(suite == suites[0] for suite in suites):
        manifest["suite"] = suites[0]
        manifest["environments"] = {
            name: entry.get("environment") for name, entry in zip(names, metadata, strict=True)
        }
    for key in ("run_seed", "expert", "table", "seed", "n_traj"):
        values = [entry.get(key) for entry in metadata]
        if values[0] is not None and all(value == values[0] for value in values):
            manifest[key] = values[0]
    return manifest

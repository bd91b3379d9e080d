"""icil datasets to and from Minari, the standard format of offline reinforcement-learning datasets.

``export_minari`` writes one Minari dataset per environment of an icil dataset, with id
``{name}-{env}/expert-v0`` (``icil/cartpole-train0/expert-v0``), a flat float32 ``Box``
observation space, a ``Discrete`` action space and, under the metadata key ``icil``, what the
episodes were observed through: the task's gymnasium id, the suite and the environment's spurious
factors. ``import_minari`` reads Minari datasets back as the environments of one ``Transitions``
(each dataset one environment). Only discrete actions and flat observations fit icil's methods.

Minari keeps its datasets under one root: ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``.
Every function here takes that root (None: Minari's default) and writes nothing outside it.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import os
import re
import shutil
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from icil.data import Dataset, Transitions, load_dataset, one_line, save_dataset
from icil.errors import IcilError
from icil.io import SAFE_NAME, check_output_directory, resolve_inside
from icil.suites import TASKS

ROOT_VARIABLE = "MINARI_DATASETS_PATH"
DATASET_NAME = "expert"
VERSION = 0
# Minari's own id grammar, (namespace/)name(-vN): no '.', so no id climbs out of the root.
_ID = re.compile(r"(?:[-_\w][-_\w/]*[-_\w]+/)?[-_\w]+?(?:-v\d+)?")
_NONE_WARNINGS = r"`(code_permalink|author|author_email|eval_env)` is set to None|env_spec is None"


def _minari() -> ModuleType:
    """The minari package, imported only when a Minari dataset is read or written."""
    try:
        import minari
    except ImportError:
        raise IcilError(
            "Minari datasets need the minari package: install the 'minari' extra (pip install 'icil[minari]')"
        ) from None
    return minari


def default_root() -> Path:
    """Where Minari keeps datasets when no root is given: $MINARI_DATASETS_PATH, else ~/.minari/datasets."""
    value = os.environ.get(ROOT_VARIABLE)
    return Path(value) if value else Path.home() / ".minari" / "datasets"


def _absolute_root(root: Path | None) -> Path:
    """``root`` (None: Minari's default) as an absolute path: minari joins a relative one twice."""
    return (Path(root) if root is not None else default_root()).expanduser().absolute()


@contextlib.contextmanager
def _minari_root(root: Path) -> Iterator[None]:
    """Point minari at ``root`` while inside (it reads the variable at every call)."""
    previous = os.environ.get(ROOT_VARIABLE)
    os.environ[ROOT_VARIABLE] = str(root)
    try:
        yield
    finally:
        if previous is None:
            del os.environ[ROOT_VARIABLE]
        else:
            os.environ[ROOT_VARIABLE] = previous


def check_dataset_id(dataset_id: str, root: Path) -> Path:
    """The directory of ``dataset_id`` under ``root``; an id Minari would not accept is an IcilError."""
    if not _is_id(dataset_id):
        raise IcilError(
            f"Minari dataset id {dataset_id!r} is malformed: use (namespace/)name-vN with letters, digits, "
            "'-' and '_' (e.g. icil/cartpole-train0/expert-v0)"
        )
    return resolve_inside(root, dataset_id)


def _is_id(dataset_id: object) -> bool:
    return isinstance(dataset_id, str) and bool(_ID.fullmatch(dataset_id)) and "//" not in dataset_id


def minari_ids(name: str, env_names: Sequence[str]) -> dict[str, str]:
    """The Minari id of each environment: ``{name}-{env}/expert-v0``."""
    ids = {env: f"{name}-{env}/{DATASET_NAME}-v{VERSION}" for env in env_names}
    for env, dataset_id in ids.items():
        if not _is_id(dataset_id):
            raise IcilError(
                f"Minari name {name!r} with environment {env!r} gives the id {dataset_id!r}, which Minari "
                "does not accept: use letters, digits, '-', '_' and '/' (e.g. icil/cartpole)"
            )
    return ids


# --------------------------------------------------------------------------- export


def export_minari(dataset: Dataset | Path, name: str, root: Path | None = None) -> list[str]:
    """Write each environment of ``dataset`` (a ``Dataset`` or its directory) as a Minari dataset.

    Returns the new ids. Every environment is checked before anything is written, an existing id
    is refused, and a failed export removes what it had written.
    """
    minari = _minari()
    loaded = dataset if isinstance(dataset, Dataset) else load_dataset(Path(dataset))
    transitions = loaded.transitions
    root = _absolute_root(root)
    check_output_directory(root, "--minari-root")
    missing = [field for field in ("rewards", "truncated") if getattr(transitions, field) is None]
    if missing:
        raise IcilError(
            f"{loaded.path}: the dataset has no {' or '.join(missing)} (collected before icil kept them, "
            "or a table); Minari episodes need both: collect it again with 'icil collect'"
        )
    ids = minari_ids(name, transitions.env_names)
    targets = {env: check_dataset_id(dataset_id, root) for env, dataset_id in ids.items()}
    taken = [ids[env] for env, target in targets.items() if target.exists()]
    if taken:
        raise IcilError(
            f"Minari dataset(s) {', '.join(taken)} already exist under {root}; "
            "choose another name or remove them with 'minari delete'"
        )
    buffers = {
        env: _episode_buffers(transitions.for_env(index), f"{loaded.path}: environment '{env}'")
        for index, env in enumerate(transitions.env_names)
    }
    fresh = {_first_missing(root, target) for target in targets.values()}  # removed if the export fails
    try:
        with _minari_root(root), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_NONE_WARNINGS, category=UserWarning)
            for env, dataset_id in ids.items():
                _write_one(minari, dataset_id, buffers[env], transitions, _icil_metadata(loaded, env))
    except BaseException:
        for path in fresh | set(targets.values()):
            shutil.rmtree(path, ignore_errors=True)
        raise
    return list(ids.values())


def _first_missing(root: Path, target: Path) -> Path:
    """The highest directory from ``root`` down to ``target`` (both included) that does not exist yet."""
    path = root.resolve()
    for part in ("", *target.relative_to(path).parts):
        path = path / part
        if not path.exists():
            return path
    return target


def _write_one(
    minari: ModuleType, dataset_id: str, buffers: list, transitions: Transitions, icil: dict
) -> None:
    import gymnasium as gym

    created = minari.create_dataset_from_buffers(
        dataset_id,
        buffers,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (transitions.obs_dim,), np.float32),
        action_space=gym.spaces.Discrete(transitions.n_actions),
        algorithm_name=f"icil expert ({_entry(icil['expert'], 'algo') or 'unknown'})",
        description=_description(icil),
    )
    created.storage.update_metadata({"icil": icil})


def _description(icil: Mapping[str, Any]) -> str:
    environment = icil["environment"]
    seen = (
        f"the raw state, then spurious features (factors {_entry(environment, 'factors')}, "
        f"environment id {_entry(environment, 'id_value')})"
        if isinstance(environment, dict)
        else "recorded by icil"
    )
    return (
        f"Demonstrations of {icil['gym_id'] or 'a task'} in icil environment '{icil['env_name']}' "
        f"(from {icil['source']}); observations: {seen}. The metadata key 'icil' has the details."
    )


def _entry(value: Any, key: str) -> Any:
    """``value[key]`` of a manifest entry that may be anything (the manifest is the user's file)."""
    return value.get(key) if isinstance(value, dict) else None


def _icil_metadata(dataset: Dataset, env: str) -> dict[str, Any]:
    """What the episodes of ``env`` were observed through, from the icil manifest."""
    manifest = dataset.manifest
    task = _entry(manifest.get("suite"), "name")
    return {
        "env_name": env,
        "source": str(dataset.path),
        "gym_id": TASKS[task].gym_id if isinstance(task, str) and task in TASKS else None,
        "suite": manifest.get("suite"),
        "environment": _entry(manifest.get("environments"), env),
        "expert": manifest.get("expert"),
        "table": manifest.get("table"),
        "icil_version": importlib.metadata.version("icil"),
    }


def _episode_buffers(part: Transitions, where: str) -> list:
    """One Minari episode per icil episode; each must hold every step, in order (stride 1)."""
    from minari.data_collector import EpisodeBuffer

    if len(part) == 0:
        raise IcilError(f"{where}: has no rows; a Minari dataset needs at least one episode")
    buffers = []
    order = np.lexsort((part.timesteps, part.episode_ids))
    episode_ids = part.episode_ids[order]
    starts = np.flatnonzero(np.r_[True, episode_ids[1:] != episode_ids[:-1]])
    for rows in np.split(order, starts[1:]):
        episode = int(part.episode_ids[rows[0]])
        if not np.array_equal(part.timesteps[rows], np.arange(len(rows))):
            raise IcilError(
                f"{where}, episode {episode}: timesteps are not 0, 1, ..., {len(rows) - 1}; a Minari episode "
                "needs every step (collect with --protocol paper and --stride 1)"
            )
        if not np.array_equal(part.next_obs[rows[:-1]], part.obs[rows[1:]]):
            raise IcilError(
                f"{where}, episode {episode}: next_obs is not the next step's obs (a stride above 1?); "
                "a Minari episode needs consecutive steps"
            )
        buffers.append(
            EpisodeBuffer(
                observations=np.concatenate([part.obs[rows], part.next_obs[rows[-1:]]]),
                actions=part.actions[rows].astype(np.int64),
                rewards=part.rewards[rows],
                terminations=part.terminated[rows],
                truncations=part.truncated[rows],
            )
        )
    return buffers


# --------------------------------------------------------------------------- import


@dataclass(frozen=True)
class MinariImport:
    """Minari datasets as icil transitions (one environment each) and the manifest to save with them."""

    transitions: Transitions
    manifest: dict[str, Any]


def import_minari(ids: Sequence[str], root: Path | None = None) -> MinariImport:
    """Read the Minari datasets ``ids`` under ``root`` as the environments of one ``Transitions``.

    Environments are named by the icil environment an id was exported from (where every id records
    a distinct one) or else by the id itself, '/' read as '_'. Episode ids are Minari's.
    """
    minari = _minari()
    root = _absolute_root(root)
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
    with _minari_root(root):
        datasets = [_load(minari, dataset_id) for dataset_id in ids]
    spaces = [_spaces(dataset, dataset_id) for dataset, dataset_id in zip(datasets, ids, strict=True)]
    for (obs_dim, n_actions), dataset_id in zip(spaces, ids, strict=True):
        if (obs_dim, n_actions) != spaces[0]:
            raise IcilError(
                f"Minari dataset {dataset_id}: {obs_dim} observation dimensions and {n_actions} actions, "
                f"{ids[0]} has {spaces[0][0]} and {spaces[0][1]}; the environments of one dataset must match"
            )
    metadata = [dataset.storage.metadata.get("icil") for dataset in datasets]
    metadata = [dict(entry) if isinstance(entry, dict) else {} for entry in metadata]
    names = _env_names(ids, metadata)
    parts = [
        _transitions(dataset, dataset_id, index, names, spaces[0][1])
        for index, (dataset, dataset_id) in enumerate(zip(datasets, ids, strict=True))
    ]
    return MinariImport(Transitions.concatenate(parts), _manifest(ids, root, names, metadata))


def import_minari_to_dir(ids: Sequence[str], out: Path, root: Path | None = None) -> Path:
    """``import_minari`` saved as an icil dataset directory ``out``."""
    imported = import_minari(ids, root)
    return save_dataset(out, imported.transitions, imported.manifest)


def _load(minari: ModuleType, dataset_id: str) -> Any:
    try:
        return minari.load_dataset(dataset_id)
    except Exception as error:  # minari and h5py raise many types for an unreadable dataset
        raise IcilError(
            f"Minari dataset {dataset_id}: cannot be read ({type(error).__name__}: {one_line(error)})"
        ) from None


def _spaces(dataset: Any, dataset_id: str) -> tuple[int, int]:
    """Observation dimensions and action count; anything but flat Box / Discrete(n) is refused."""
    import gymnasium as gym

    obs_space, action_space = dataset.observation_space, dataset.action_space
    if not isinstance(action_space, gym.spaces.Discrete) or int(action_space.start) != 0:
        raise IcilError(
            f"Minari dataset {dataset_id}: action space {action_space} is not discrete from 0; "
            "icil imitates discrete actions only (Discrete(n))"
        )
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise IcilError(
            f"Minari dataset {dataset_id}: observation space {obs_space} is not a flat Box; "
            "icil needs vector observations"
        )
    if dataset.total_episodes == 0:
        raise IcilError(f"Minari dataset {dataset_id}: holds no episodes")
    return int(obs_space.shape[0]), int(action_space.n)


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
    dataset: Any, dataset_id: str, index: int, names: tuple[str, ...], n_actions: int
) -> Transitions:
    columns: dict[str, list[np.ndarray]] = {
        k: [] for k in ("obs", "actions", "next_obs", "terminated", "truncated", "rewards", "episode", "t")
    }
    for episode in dataset.iterate_episodes():
        observations = np.asarray(episode.observations, dtype=np.float64)  # an integer Box too
        steps = len(episode.rewards)
        if len(observations) != steps + 1:
            raise IcilError(
                f"Minari dataset {dataset_id}, episode {episode.id}: {len(observations)} observations for "
                f"{steps} steps (expected {steps + 1})"
            )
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
            truncated=arrays["truncated"],
            rewards=arrays["rewards"],
            env_ids=np.full(len(arrays["obs"]), index),
            episode_ids=arrays["episode"],
            timesteps=arrays["t"],
            env_names=names,
            n_actions=n_actions,
            source=f"Minari dataset {dataset_id}",
        )
    except IcilError as error:
        raise IcilError(f"{error} (rows of the dataset's steps, episode after episode)") from None


def _manifest(
    ids: Sequence[str], root: Path, names: tuple[str, ...], metadata: Sequence[Mapping[str, Any]]
) -> dict[str, Any]:
    """The source ids; the icil suite too where every id was exported from the same one."""
    from icil.collect import package_versions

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
    return manifest

"""``export_minari``: each environment of an icil dataset written as one Minari dataset, its
episodes checked to hold every step, with the gymnasium environments and the ``icil`` metadata."""

from __future__ import annotations

import importlib.metadata
import shutil
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from icil.data.frames import FRAME_SHAPE, STACK, FrameTransitions, load_any_dataset
from icil.data.store import Dataset
from icil.data.transitions import Transitions
from icil.errors import IcilError
from icil.io import check_output_directory
from icil.minari_io.environments import GymEnvironments
from icil.minari_io.store import (
    FILLED,
    absolute_root,
    check_dataset_id,
    manifest_entry,
    minari_ids,
    minari_package,
    minari_root,
)
from icil.suites.clinical import SUITE_NAME as CLINICAL_SUITE
from icil.suites.control import TASKS

_NONE_WARNINGS = r"`(code_permalink|author|author_email|eval_env)` is set to None|env_spec is None"


@dataclass(frozen=True)
class MinariExport:
    """What ``export_to_minari`` wrote: the new ids, and one line on their gymnasium environments
    (which ones ``recover_environment`` gives, or why there are none)."""

    ids: list[str]
    note: str


def export_minari(
    dataset: Dataset | Path, name: str, root: Path | None = None, run_seed: int = 0
) -> list[str]:
    """Write each environment of ``dataset`` (a ``Dataset`` or its directory) as a Minari dataset.

    Returns the new ids (``export_to_minari`` also says which environments they record). Every
    environment is checked before anything is written, an existing id is refused, and a failed
    export removes what it had written.
    """
    return export_to_minari(dataset, name, root, run_seed).ids


def export_to_minari(
    dataset: Dataset | Path, name: str, root: Path | None = None, run_seed: int = 0
) -> MinariExport:
    """``export_minari``, with the line that says which gymnasium environments the datasets record.

    ``run_seed`` is the training run (``icil train``'s seed) whose test environment becomes each
    dataset's ``eval_env_spec``; the training environments depend on it only through the seed of
    their observation noise.
    """
    minari = minari_package()
    if not isinstance(run_seed, int) or isinstance(run_seed, bool) or run_seed < 0:
        raise IcilError(f"run_seed must be a non-negative integer, got {run_seed!r}")
    loaded = dataset if isinstance(dataset, Dataset) else load_any_dataset(Path(dataset))
    transitions = loaded.transitions
    root = absolute_root(root)
    check_output_directory(root, "--minari-root")
    filled = _filled_fields(loaded)
    ids = minari_ids(name, transitions.env_names)
    targets = {env: check_dataset_id(dataset_id, root) for env, dataset_id in ids.items()}
    taken = [ids[env] for env, target in targets.items() if target.exists()]
    if taken:
        raise IcilError(
            f"Minari dataset(s) {', '.join(taken)} already exist under {root}; "
            "choose another name or remove them with 'minari delete'"
        )
    environments = GymEnvironments.of(loaded, run_seed)
    buffers = {
        env: _episode_buffers(transitions.for_env(index), f"{loaded.path}: environment '{env}'", filled)
        for index, env in enumerate(transitions.env_names)
    }
    fresh = {_first_missing(root, target) for target in targets.values()}  # removed if the export fails
    try:
        with minari_root(root), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_NONE_WARNINGS, category=UserWarning)
            for env, dataset_id in ids.items():
                icil = _icil_metadata(loaded, env, environments, filled)
                _write_one(minari, dataset_id, buffers[env], transitions, environments.specs(env), icil)
    except BaseException:
        for path in fresh | set(targets.values()):
            shutil.rmtree(path, ignore_errors=True)
        raise
    return MinariExport(list(ids.values()), environments.note(filled))


def _first_missing(root: Path, target: Path) -> Path:
    """The highest directory from ``root`` down to ``target`` (both included) that does not exist yet."""
    path = root.resolve()
    for part in ("", *target.relative_to(path).parts):
        path = path / part
        if not path.exists():
            return path
    return target


def _filled_fields(dataset: Dataset) -> tuple[str, ...]:
    """The fields Minari needs that ``dataset`` lacks: refused, except for tables of logged stays."""
    transitions = dataset.transitions
    missing = tuple(field for field in FILLED if getattr(transitions, field) is None)
    if missing and not _is_logged_stays(dataset.manifest):
        raise IcilError(
            f"{dataset.path}: the dataset has no {' or '.join(missing)} (collected before icil kept "
            "them); Minari episodes need both: collect it again with 'icil collect'"
        )
    return missing


def _is_logged_stays(manifest: Mapping[str, Any]) -> bool:
    """A table read by ``icil collect --from-table`` or the icu-hospitals suite's cohorts."""
    return (
        isinstance(manifest.get("table"), dict)
        or manifest_entry(manifest.get("suite"), "name") == CLINICAL_SUITE
    )


def _write_one(
    minari: ModuleType,
    dataset_id: str,
    buffers: list,
    transitions: Transitions | FrameTransitions,
    specs: tuple[Any, Any],
    icil: dict,
) -> None:
    import gymnasium as gym

    env_spec, eval_env_spec = specs
    observation_space = (
        gym.spaces.Box(0, 255, (STACK, *FRAME_SHAPE), np.uint8)
        if isinstance(transitions, FrameTransitions)
        else gym.spaces.Box(-np.inf, np.inf, (transitions.obs_dim,), np.float32)
    )
    created = minari.create_dataset_from_buffers(
        dataset_id,
        buffers,
        env=env_spec,
        eval_env=eval_env_spec,
        observation_space=observation_space,
        action_space=gym.spaces.Discrete(transitions.n_actions),
        algorithm_name=f"icil expert ({manifest_entry(icil['expert'], 'algo') or 'unknown'})",
        description=_description(icil),
        requirements=[f"icil>={icil['icil_version']}"],
    )
    created.storage.update_metadata({"icil": icil})


def _description(icil: Mapping[str, Any]) -> str:
    environment = icil["environment"]
    seen = (
        "4-frame stacks of 84x84 grey frames"
        if icil["observation"] == "frames"
        else f"the raw state, then spurious features (factors {manifest_entry(environment, 'factors')}, "
        f"environment id {manifest_entry(environment, 'id_value')})"
        if isinstance(environment, dict) and "factors" in environment
        else "recorded by icil"
    )
    gymnasium = icil["gymnasium"]
    recover = (
        f"After 'import icil', recover_environment() is {gymnasium['id']} env={gymnasium['env']!r} and "
        f"recover_environment(eval_env=True) the test environment of run {gymnasium['run_seed']}."
        if gymnasium
        else f"No gymnasium environment: {icil['no_gymnasium']}."
    )
    return (
        f"Demonstrations of {icil['gym_id'] or 'a task'} in icil environment '{icil['env_name']}' "
        f"(from {icil['source']}); observations: {seen}. {recover} The metadata key 'icil' has the details."
    )


def _icil_metadata(
    dataset: Dataset, env: str, environments: GymEnvironments, filled: Sequence[str]
) -> dict[str, Any]:
    """What the episodes of ``env`` were observed through, from the icil manifest, and their environments."""
    manifest = dataset.manifest
    task = manifest_entry(manifest.get("suite"), "name")
    frames = isinstance(dataset.transitions, FrameTransitions)
    return {
        "env_name": env,
        "source": str(dataset.path),
        "gym_id": TASKS[task].gym_id if isinstance(task, str) and task in TASKS else None,
        "suite": manifest.get("suite"),
        "environment": manifest_entry(manifest.get("environments"), env),
        "run_seed": environments.run_seed if environments.suite is not None else None,
        "gymnasium": environments.metadata(env),
        **({"no_gymnasium": environments.reason} if environments.suite is None else {}),
        "observation": "frames" if frames else "vector",
        "filled": {field: FILLED[field] for field in filled},
        "expert": manifest.get("expert"),
        "table": manifest.get("table"),
        "seed": manifest.get("seed"),
        "n_traj": manifest.get("n_traj"),
        "icil_version": importlib.metadata.version("icil"),
    }


def _episode_buffers(part: Transitions | FrameTransitions, where: str, filled: Sequence[str] = ()) -> list:
    """One Minari episode per icil episode; each must hold every step, in order (stride 1)."""
    from minari.data_collector import EpisodeBuffer

    if len(part) == 0:
        raise IcilError(f"{where}: has no rows; a Minari dataset needs at least one episode")
    frames = isinstance(part, FrameTransitions)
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
        if frames:
            stacks = np.concatenate([part.obs_frames[rows], part.next_frames[rows[-1:]]])
            consecutive = np.array_equal(part.next_frames[rows[:-1]], part.obs_frames[rows[1:]]) or (
                np.array_equal(
                    part.frames[part.next_frames[rows[:-1]]], part.frames[part.obs_frames[rows[1:]]]
                )
            )
            observations = part.frames[stacks]
        else:
            consecutive = np.array_equal(part.next_obs[rows[:-1]], part.obs[rows[1:]])
            observations = np.concatenate([part.obs[rows], part.next_obs[rows[-1:]]])
        if not consecutive:
            raise IcilError(
                f"{where}, episode {episode}: next_obs is not the next step's obs (a stride above 1?); "
                "a Minari episode needs consecutive steps"
            )
        terminated = part.terminated[rows]
        if "truncated" in filled:
            truncated = np.zeros(len(rows), dtype=bool)
            truncated[-1] = not terminated[-1]
        else:
            truncated = part.truncated[rows]
        buffers.append(
            EpisodeBuffer(
                observations=observations,
                actions=part.actions[rows].astype(np.int64),
                rewards=np.zeros(len(rows), np.float32) if "rewards" in filled else part.rewards[rows],
                terminations=terminated,
                truncations=truncated,
            )
        )
    return buffers

"""icil datasets to and from Minari, the standard format of offline reinforcement-learning datasets.

``export_minari`` writes one Minari dataset per environment of an icil dataset, with id
``{name}-{env}/expert-v0`` (``icil/cartpole-train0/expert-v0``), a ``Discrete`` action space and
the observations icil's learners see: a flat float32 ``Box`` (control suites, tables), or the
uint8 ``(4, 84, 84)`` frame stacks of the pixel suite. A control suite's datasets record their
gymnasium environments: ``env_spec`` is icil's registered id (``icil/CartPole-spurious-v0``) with the
kwargs that rebuild the environment the episodes come from (the suite's options, ``env``,
``run_seed``) and ``eval_env_spec`` the same run's test environment (``env="test"``), so
``minari.load_dataset(id).recover_environment(eval_env=True)`` is the run's test environment.
BeamRider through a turned camera, the icu-hospitals simulation and tables of logged stays have no
gymnasium environment: their datasets record none and say why. Under the metadata key ``icil``:
the suite and its options, the run, every evaluation environment's kwargs, the environment's
spurious factors and what the episodes were collected by.

``import_minari`` reads Minari datasets back as the environments of one ``Transitions`` (or
``FrameTransitions``), each dataset one environment, with the suite and the run of their metadata,
or else of their ``env_spec`` when it is one of icil's environments. Only discrete actions fit
icil's methods.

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
from dataclasses import dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from icil.data import Dataset, Transitions, one_line, save_dataset
from icil.envs.clinical import SUITE_NAME as CLINICAL_SUITE
from icil.envs.registration import ENV_IDS, register_envs
from icil.errors import IcilError
from icil.frame_data import (
    FRAME_SHAPE,
    STACK,
    EpisodeFrames,
    FrameTransitions,
    load_any_dataset,
    save_frame_dataset,
)
from icil.io import SAFE_NAME, check_output_directory, resolve_inside
from icil.suites import TASKS, ControlSuite, get_suite, suite_from_json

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
    minari = _minari()
    if not isinstance(run_seed, int) or isinstance(run_seed, bool) or run_seed < 0:
        raise IcilError(f"run_seed must be a non-negative integer, got {run_seed!r}")
    loaded = dataset if isinstance(dataset, Dataset) else load_any_dataset(Path(dataset))
    transitions = loaded.transitions
    root = _absolute_root(root)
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
    environments = _Environments.of(loaded, run_seed)
    buffers = {
        env: _episode_buffers(transitions.for_env(index), f"{loaded.path}: environment '{env}'", filled)
        for index, env in enumerate(transitions.env_names)
    }
    fresh = {_first_missing(root, target) for target in targets.values()}  # removed if the export fails
    try:
        with _minari_root(root), warnings.catch_warnings():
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


_FILLED = {
    "rewards": "0.0 at every step: the source records no rewards",
    "truncated": "true at the last step of a stay that does not end in a termination",
}
"""What a Minari episode holds for a field a table of logged stays does not record."""


def _filled_fields(dataset: Dataset) -> tuple[str, ...]:
    """The fields Minari needs that ``dataset`` lacks: refused, except for tables of logged stays."""
    transitions = dataset.transitions
    missing = tuple(field for field in _FILLED if getattr(transitions, field) is None)
    if missing and not _is_logged_stays(dataset.manifest):
        raise IcilError(
            f"{dataset.path}: the dataset has no {' or '.join(missing)} (collected before icil kept "
            "them); Minari episodes need both: collect it again with 'icil collect'"
        )
    return missing


def _is_logged_stays(manifest: Mapping[str, Any]) -> bool:
    """A table read by ``icil collect --from-table`` or the icu-hospitals suite's cohorts."""
    return isinstance(manifest.get("table"), dict) or _entry(manifest.get("suite"), "name") == CLINICAL_SUITE


@dataclass(frozen=True)
class _Environments:
    """The gymnasium environments of one export: a control suite's, or why there are none."""

    suite: ControlSuite | None
    run_seed: int
    reason: str | None
    """Why the datasets record no gymnasium environment (None: they do)."""

    @classmethod
    def of(cls, dataset: Dataset, run_seed: int) -> _Environments:
        manifest, transitions = dataset.manifest, dataset.transitions
        stored = manifest.get("suite")
        name = _entry(stored, "name")
        if isinstance(transitions, FrameTransitions):
            return cls(None, run_seed, _NO_ENVIRONMENT["frames"].format(suite=name or "of frames"))
        if isinstance(name, str) and name in ENV_IDS:
            try:
                suite = suite_from_json(dict(stored))
            except IcilError as error:
                raise IcilError(f"{dataset.path}: the manifest's suite: {error}") from None
            if (suite.obs_dim, suite.n_actions) != (transitions.obs_dim, transitions.n_actions):
                raise IcilError(
                    f"{dataset.path}: the manifest's suite {name} sees {suite.obs_dim} observation dimensions "
                    f"and {suite.n_actions} actions, the dataset holds {transitions.obs_dim} and "
                    f"{transitions.n_actions}; the manifest does not describe these arrays"
                )
            unknown = [env for env in transitions.env_names if env not in suite.env_names]
            if unknown:
                reason = (
                    f"environment(s) {', '.join(unknown)} are not suite {name}'s "
                    f"({', '.join(suite.env_names)})"
                )
                return cls(None, run_seed, reason)
            return cls(suite, run_seed, None)
        if name == CLINICAL_SUITE:
            return cls(None, run_seed, _NO_ENVIRONMENT["clinical"])
        if isinstance(manifest.get("table"), dict):
            return cls(None, run_seed, _NO_ENVIRONMENT["table"].format(source=manifest.get("source")))
        if name is not None:
            return cls(None, run_seed, f"suite {name!r} is none of icil's gymnasium environments")
        return cls(None, run_seed, "the dataset's manifest names no suite to build its environments from")

    def kwargs(self, env: str) -> dict[str, Any]:
        """``gymnasium.make(ENV_IDS[suite], **kwargs)`` is environment ``env`` of the run."""
        assert self.suite is not None
        options = {key: value for key, value in self.suite.to_json().items() if key != "name"}
        return {"suite": self.suite.name, **options, "env": env, "run_seed": self.run_seed}

    def specs(self, env: str) -> tuple[Any, Any]:
        """The ``EnvSpec`` of environment ``env`` and of the run's test environment (None, None: none)."""
        if self.suite is None:
            return None, None
        import gymnasium as gym

        register_envs()
        registered = gym.spec(ENV_IDS[self.suite.name])
        return (
            replace(registered, kwargs=self.kwargs(env)),
            replace(registered, kwargs=self.kwargs("test")),
        )

    def metadata(self, env: str) -> dict[str, Any] | None:
        """The environments, under the ``icil`` key's ``gymnasium``."""
        if self.suite is None:
            return None
        from icil.evaluate import evaluation_seeds

        return {
            "id": ENV_IDS[self.suite.name],
            "env": env,
            "eval_env": "test",
            "run_seed": self.run_seed,
            "envs": {name: self.kwargs(name) for name in self.suite.env_names},
            "first_evaluation_seed": evaluation_seeds(self.run_seed, 1)[0],
        }

    def note(self, filled: Sequence[str]) -> str:
        """The one console line: the environments recorded, or why none (and what was filled in)."""
        if self.suite is None:
            line = f"no gymnasium environment recorded (env_spec is None): {self.reason}"
        else:
            line = (
                f"each records its environment ({ENV_IDS[self.suite.name]}) and run {self.run_seed}'s "
                "test environment: recover_environment(eval_env=True) after 'import icil'"
            )
        if filled:
            line += (
                f"; {' and '.join(filled)} are not in the source ({'; '.join(_FILLED[f] for f in filled)})"
            )
        return line


_NO_ENVIRONMENT = {
    "frames": (
        "suite {suite} (frames through a turned camera) has no gymnasium environment: icil plays it "
        "in its own Atari emulators (icil.envs.rotated); score a policy with 'icil evaluate'"
    ),
    "clinical": (
        f"suite {CLINICAL_SUITE} has no gymnasium environment: its hospitals are icil's simulation of "
        "ICU-Sepsis stays (icil.envs.clinical), with the spurious features of the clinicians' actions"
    ),
    "table": "a table of logged stays ({source}) has no gymnasium environment",
}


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
        algorithm_name=f"icil expert ({_entry(icil['expert'], 'algo') or 'unknown'})",
        description=_description(icil),
        requirements=[f"icil>={icil['icil_version']}"],
    )
    created.storage.update_metadata({"icil": icil})


def _description(icil: Mapping[str, Any]) -> str:
    environment = icil["environment"]
    seen = (
        "4-frame stacks of 84x84 grey frames"
        if icil["observation"] == "frames"
        else f"the raw state, then spurious features (factors {_entry(environment, 'factors')}, "
        f"environment id {_entry(environment, 'id_value')})"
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


def _entry(value: Any, key: str) -> Any:
    """``value[key]`` of a manifest entry that may be anything (the manifest is the user's file)."""
    return value.get(key) if isinstance(value, dict) else None


def _icil_metadata(
    dataset: Dataset, env: str, environments: _Environments, filled: Sequence[str]
) -> dict[str, Any]:
    """What the episodes of ``env`` were observed through, from the icil manifest, and their environments."""
    manifest = dataset.manifest
    task = _entry(manifest.get("suite"), "name")
    frames = isinstance(dataset.transitions, FrameTransitions)
    return {
        "env_name": env,
        "source": str(dataset.path),
        "gym_id": TASKS[task].gym_id if isinstance(task, str) and task in TASKS else None,
        "suite": manifest.get("suite"),
        "environment": _entry(manifest.get("environments"), env),
        "run_seed": environments.run_seed if environments.suite is not None else None,
        "gymnasium": environments.metadata(env),
        **({"no_gymnasium": environments.reason} if environments.suite is None else {}),
        "observation": "frames" if frames else "vector",
        "filled": {field: _FILLED[field] for field in filled},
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


# --------------------------------------------------------------------------- import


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
    for space, dataset_id in zip(spaces, ids, strict=True):
        if space != spaces[0]:
            raise IcilError(
                f"Minari dataset {dataset_id}: {_describe(space)}, {ids[0]} has {_describe(spaces[0])}; "
                "the environments of one dataset must match"
            )
    metadata = [_recorded(dataset, dataset_id) for dataset, dataset_id in zip(datasets, ids, strict=True)]
    names = _env_names(ids, metadata)
    # a field one source lacks (filled in by the export) is left out of every environment
    dropped = {field for entry in metadata for field in (entry.get("filled") or {}) if field in _FILLED}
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
    return _from_env_spec(dataset.env_spec)


def _from_env_spec(spec: Any) -> dict[str, Any]:
    """The suite, environment and run of an ``env_spec`` of icil's environments ({} for any other)."""
    if spec is None or spec.id not in ENV_IDS.values() or not isinstance(spec.kwargs, dict):
        return {}
    options = dict(spec.kwargs)
    name, env = options.pop("suite", None), options.pop("env", "train0")
    run_seed = options.pop("run_seed", 0)
    options.pop("render_mode", None)
    try:
        suite = get_suite(name, **options)
        environment = suite.env(env, run_seed).to_json()
    except (IcilError, TypeError, ValueError):
        return {}
    return {
        "env_name": env,
        "gym_id": suite.gym_id,
        "suite": suite.to_json(),
        "environment": environment,
        "run_seed": run_seed,
    }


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
    for key in ("run_seed", "expert", "table", "seed", "n_traj"):
        values = [entry.get(key) for entry in metadata]
        if values[0] is not None and all(value == values[0] for value in values):
            manifest[key] = values[0]
    return manifest
